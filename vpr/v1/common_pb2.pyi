from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class DescriptorBatch(_message.Message):
    __slots__ = ("data", "count", "dim", "model_id")
    DATA_FIELD_NUMBER: _ClassVar[int]
    COUNT_FIELD_NUMBER: _ClassVar[int]
    DIM_FIELD_NUMBER: _ClassVar[int]
    MODEL_ID_FIELD_NUMBER: _ClassVar[int]
    data: bytes
    count: int
    dim: int
    model_id: str
    def __init__(self, data: _Optional[bytes] = ..., count: _Optional[int] = ..., dim: _Optional[int] = ..., model_id: _Optional[str] = ...) -> None: ...

class GeoCircle(_message.Message):
    __slots__ = ("lat", "lng", "radius_m")
    LAT_FIELD_NUMBER: _ClassVar[int]
    LNG_FIELD_NUMBER: _ClassVar[int]
    RADIUS_M_FIELD_NUMBER: _ClassVar[int]
    lat: float
    lng: float
    radius_m: float
    def __init__(self, lat: _Optional[float] = ..., lng: _Optional[float] = ..., radius_m: _Optional[float] = ...) -> None: ...

class BoundingBox(_message.Message):
    __slots__ = ("min_lat", "min_lng", "max_lat", "max_lng")
    MIN_LAT_FIELD_NUMBER: _ClassVar[int]
    MIN_LNG_FIELD_NUMBER: _ClassVar[int]
    MAX_LAT_FIELD_NUMBER: _ClassVar[int]
    MAX_LNG_FIELD_NUMBER: _ClassVar[int]
    min_lat: float
    min_lng: float
    max_lat: float
    max_lng: float
    def __init__(self, min_lat: _Optional[float] = ..., min_lng: _Optional[float] = ..., max_lat: _Optional[float] = ..., max_lng: _Optional[float] = ...) -> None: ...

class GalleryItem(_message.Message):
    __slots__ = ("key", "city", "pano_id", "crop_index", "heading", "lat", "lng", "date", "image_path", "pano_path", "poi_name", "poi_distance_m", "poi_kind")
    KEY_FIELD_NUMBER: _ClassVar[int]
    CITY_FIELD_NUMBER: _ClassVar[int]
    PANO_ID_FIELD_NUMBER: _ClassVar[int]
    CROP_INDEX_FIELD_NUMBER: _ClassVar[int]
    HEADING_FIELD_NUMBER: _ClassVar[int]
    LAT_FIELD_NUMBER: _ClassVar[int]
    LNG_FIELD_NUMBER: _ClassVar[int]
    DATE_FIELD_NUMBER: _ClassVar[int]
    IMAGE_PATH_FIELD_NUMBER: _ClassVar[int]
    PANO_PATH_FIELD_NUMBER: _ClassVar[int]
    POI_NAME_FIELD_NUMBER: _ClassVar[int]
    POI_DISTANCE_M_FIELD_NUMBER: _ClassVar[int]
    POI_KIND_FIELD_NUMBER: _ClassVar[int]
    key: str
    city: str
    pano_id: str
    crop_index: int
    heading: float
    lat: float
    lng: float
    date: str
    image_path: str
    pano_path: str
    poi_name: str
    poi_distance_m: float
    poi_kind: str
    def __init__(self, key: _Optional[str] = ..., city: _Optional[str] = ..., pano_id: _Optional[str] = ..., crop_index: _Optional[int] = ..., heading: _Optional[float] = ..., lat: _Optional[float] = ..., lng: _Optional[float] = ..., date: _Optional[str] = ..., image_path: _Optional[str] = ..., pano_path: _Optional[str] = ..., poi_name: _Optional[str] = ..., poi_distance_m: _Optional[float] = ..., poi_kind: _Optional[str] = ...) -> None: ...

class Hit(_message.Message):
    __slots__ = ("distance", "item", "gallery_version", "reranked", "score", "inliers", "sequenced", "sequence_score")
    DISTANCE_FIELD_NUMBER: _ClassVar[int]
    ITEM_FIELD_NUMBER: _ClassVar[int]
    GALLERY_VERSION_FIELD_NUMBER: _ClassVar[int]
    RERANKED_FIELD_NUMBER: _ClassVar[int]
    SCORE_FIELD_NUMBER: _ClassVar[int]
    INLIERS_FIELD_NUMBER: _ClassVar[int]
    SEQUENCED_FIELD_NUMBER: _ClassVar[int]
    SEQUENCE_SCORE_FIELD_NUMBER: _ClassVar[int]
    distance: float
    item: GalleryItem
    gallery_version: str
    reranked: bool
    score: float
    inliers: int
    sequenced: bool
    sequence_score: float
    def __init__(self, distance: _Optional[float] = ..., item: _Optional[_Union[GalleryItem, _Mapping]] = ..., gallery_version: _Optional[str] = ..., reranked: _Optional[bool] = ..., score: _Optional[float] = ..., inliers: _Optional[int] = ..., sequenced: _Optional[bool] = ..., sequence_score: _Optional[float] = ...) -> None: ...

class HitList(_message.Message):
    __slots__ = ("hits",)
    HITS_FIELD_NUMBER: _ClassVar[int]
    hits: _containers.RepeatedCompositeFieldContainer[Hit]
    def __init__(self, hits: _Optional[_Iterable[_Union[Hit, _Mapping]]] = ...) -> None: ...

class LocalFeatureBatch(_message.Message):
    __slots__ = ("features", "settings_id")
    FEATURES_FIELD_NUMBER: _ClassVar[int]
    SETTINGS_ID_FIELD_NUMBER: _ClassVar[int]
    features: _containers.RepeatedScalarFieldContainer[bytes]
    settings_id: str
    def __init__(self, features: _Optional[_Iterable[bytes]] = ..., settings_id: _Optional[str] = ...) -> None: ...

class RerankRequest(_message.Message):
    __slots__ = ("queries", "k")
    QUERIES_FIELD_NUMBER: _ClassVar[int]
    K_FIELD_NUMBER: _ClassVar[int]
    queries: LocalFeatureBatch
    k: int
    def __init__(self, queries: _Optional[_Union[LocalFeatureBatch, _Mapping]] = ..., k: _Optional[int] = ...) -> None: ...

class SequenceRequest(_message.Message):
    __slots__ = ("length", "min_speed", "max_speed", "pixels", "pixel_weight", "thumbnails")
    LENGTH_FIELD_NUMBER: _ClassVar[int]
    MIN_SPEED_FIELD_NUMBER: _ClassVar[int]
    MAX_SPEED_FIELD_NUMBER: _ClassVar[int]
    PIXELS_FIELD_NUMBER: _ClassVar[int]
    PIXEL_WEIGHT_FIELD_NUMBER: _ClassVar[int]
    THUMBNAILS_FIELD_NUMBER: _ClassVar[int]
    length: int
    min_speed: float
    max_speed: float
    pixels: str
    pixel_weight: float
    thumbnails: bytes
    def __init__(self, length: _Optional[int] = ..., min_speed: _Optional[float] = ..., max_speed: _Optional[float] = ..., pixels: _Optional[str] = ..., pixel_weight: _Optional[float] = ..., thumbnails: _Optional[bytes] = ...) -> None: ...
