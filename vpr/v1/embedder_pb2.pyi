from vpr.v1 import common_pb2 as _common_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class PixelTensor(_message.Message):
    __slots__ = ("data", "height", "width")
    DATA_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    data: bytes
    height: int
    width: int
    def __init__(self, data: _Optional[bytes] = ..., height: _Optional[int] = ..., width: _Optional[int] = ...) -> None: ...

class ImageInput(_message.Message):
    __slots__ = ("encoded", "pixels", "name")
    ENCODED_FIELD_NUMBER: _ClassVar[int]
    PIXELS_FIELD_NUMBER: _ClassVar[int]
    NAME_FIELD_NUMBER: _ClassVar[int]
    encoded: bytes
    pixels: PixelTensor
    name: str
    def __init__(self, encoded: _Optional[bytes] = ..., pixels: _Optional[_Union[PixelTensor, _Mapping]] = ..., name: _Optional[str] = ...) -> None: ...

class EmbedRequest(_message.Message):
    __slots__ = ("images", "expected_model_id", "local_features")
    IMAGES_FIELD_NUMBER: _ClassVar[int]
    EXPECTED_MODEL_ID_FIELD_NUMBER: _ClassVar[int]
    LOCAL_FEATURES_FIELD_NUMBER: _ClassVar[int]
    images: _containers.RepeatedCompositeFieldContainer[ImageInput]
    expected_model_id: str
    local_features: bool
    def __init__(self, images: _Optional[_Iterable[_Union[ImageInput, _Mapping]]] = ..., expected_model_id: _Optional[str] = ..., local_features: _Optional[bool] = ...) -> None: ...

class ExifGps(_message.Message):
    __slots__ = ("present", "lat", "lng")
    PRESENT_FIELD_NUMBER: _ClassVar[int]
    LAT_FIELD_NUMBER: _ClassVar[int]
    LNG_FIELD_NUMBER: _ClassVar[int]
    present: bool
    lat: float
    lng: float
    def __init__(self, present: _Optional[bool] = ..., lat: _Optional[float] = ..., lng: _Optional[float] = ...) -> None: ...

class EmbedResponse(_message.Message):
    __slots__ = ("descriptors", "exif_gps", "local_features")
    DESCRIPTORS_FIELD_NUMBER: _ClassVar[int]
    EXIF_GPS_FIELD_NUMBER: _ClassVar[int]
    LOCAL_FEATURES_FIELD_NUMBER: _ClassVar[int]
    descriptors: _common_pb2.DescriptorBatch
    exif_gps: _containers.RepeatedCompositeFieldContainer[ExifGps]
    local_features: _common_pb2.LocalFeatureBatch
    def __init__(self, descriptors: _Optional[_Union[_common_pb2.DescriptorBatch, _Mapping]] = ..., exif_gps: _Optional[_Iterable[_Union[ExifGps, _Mapping]]] = ..., local_features: _Optional[_Union[_common_pb2.LocalFeatureBatch, _Mapping]] = ...) -> None: ...

class EmbedderInfoRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class EmbedderInfo(_message.Message):
    __slots__ = ("model_id", "descriptor_dim", "input_long_side", "backend", "max_batch", "long_sides")
    MODEL_ID_FIELD_NUMBER: _ClassVar[int]
    DESCRIPTOR_DIM_FIELD_NUMBER: _ClassVar[int]
    INPUT_LONG_SIDE_FIELD_NUMBER: _ClassVar[int]
    BACKEND_FIELD_NUMBER: _ClassVar[int]
    MAX_BATCH_FIELD_NUMBER: _ClassVar[int]
    LONG_SIDES_FIELD_NUMBER: _ClassVar[int]
    model_id: str
    descriptor_dim: int
    input_long_side: int
    backend: str
    max_batch: int
    long_sides: _containers.RepeatedScalarFieldContainer[int]
    def __init__(self, model_id: _Optional[str] = ..., descriptor_dim: _Optional[int] = ..., input_long_side: _Optional[int] = ..., backend: _Optional[str] = ..., max_batch: _Optional[int] = ..., long_sides: _Optional[_Iterable[int]] = ...) -> None: ...
