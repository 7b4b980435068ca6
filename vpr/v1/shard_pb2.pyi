from vpr.v1 import common_pb2 as _common_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class ShardSearchRequest(_message.Message):
    __slots__ = ("queries", "k", "circle", "precision", "rerank", "sequence", "gallery_version")
    QUERIES_FIELD_NUMBER: _ClassVar[int]
    K_FIELD_NUMBER: _ClassVar[int]
    CIRCLE_FIELD_NUMBER: _ClassVar[int]
    PRECISION_FIELD_NUMBER: _ClassVar[int]
    RERANK_FIELD_NUMBER: _ClassVar[int]
    SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    GALLERY_VERSION_FIELD_NUMBER: _ClassVar[int]
    queries: _common_pb2.DescriptorBatch
    k: int
    circle: _common_pb2.GeoCircle
    precision: int
    rerank: _common_pb2.RerankRequest
    sequence: _common_pb2.SequenceRequest
    gallery_version: str
    def __init__(self, queries: _Optional[_Union[_common_pb2.DescriptorBatch, _Mapping]] = ..., k: _Optional[int] = ..., circle: _Optional[_Union[_common_pb2.GeoCircle, _Mapping]] = ..., precision: _Optional[int] = ..., rerank: _Optional[_Union[_common_pb2.RerankRequest, _Mapping]] = ..., sequence: _Optional[_Union[_common_pb2.SequenceRequest, _Mapping]] = ..., gallery_version: _Optional[str] = ...) -> None: ...

class ShardSearchResponse(_message.Message):
    __slots__ = ("results", "city", "gallery_version", "model_id")
    RESULTS_FIELD_NUMBER: _ClassVar[int]
    CITY_FIELD_NUMBER: _ClassVar[int]
    GALLERY_VERSION_FIELD_NUMBER: _ClassVar[int]
    MODEL_ID_FIELD_NUMBER: _ClassVar[int]
    results: _containers.RepeatedCompositeFieldContainer[_common_pb2.HitList]
    city: str
    gallery_version: str
    model_id: str
    def __init__(self, results: _Optional[_Iterable[_Union[_common_pb2.HitList, _Mapping]]] = ..., city: _Optional[str] = ..., gallery_version: _Optional[str] = ..., model_id: _Optional[str] = ...) -> None: ...

class ShardInfoRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class ShardInfo(_message.Message):
    __slots__ = ("city", "gallery_version", "model_id", "count", "bbox", "memory_bytes", "loaded", "descriptor_dim", "index_type", "local_features_preparing", "local_features_ready", "partition", "partitions", "held_versions")
    CITY_FIELD_NUMBER: _ClassVar[int]
    GALLERY_VERSION_FIELD_NUMBER: _ClassVar[int]
    MODEL_ID_FIELD_NUMBER: _ClassVar[int]
    COUNT_FIELD_NUMBER: _ClassVar[int]
    BBOX_FIELD_NUMBER: _ClassVar[int]
    MEMORY_BYTES_FIELD_NUMBER: _ClassVar[int]
    LOADED_FIELD_NUMBER: _ClassVar[int]
    DESCRIPTOR_DIM_FIELD_NUMBER: _ClassVar[int]
    INDEX_TYPE_FIELD_NUMBER: _ClassVar[int]
    LOCAL_FEATURES_PREPARING_FIELD_NUMBER: _ClassVar[int]
    LOCAL_FEATURES_READY_FIELD_NUMBER: _ClassVar[int]
    PARTITION_FIELD_NUMBER: _ClassVar[int]
    PARTITIONS_FIELD_NUMBER: _ClassVar[int]
    HELD_VERSIONS_FIELD_NUMBER: _ClassVar[int]
    city: str
    gallery_version: str
    model_id: str
    count: int
    bbox: _common_pb2.BoundingBox
    memory_bytes: int
    loaded: bool
    descriptor_dim: int
    index_type: str
    local_features_preparing: bool
    local_features_ready: int
    partition: int
    partitions: int
    held_versions: _containers.RepeatedScalarFieldContainer[str]
    def __init__(self, city: _Optional[str] = ..., gallery_version: _Optional[str] = ..., model_id: _Optional[str] = ..., count: _Optional[int] = ..., bbox: _Optional[_Union[_common_pb2.BoundingBox, _Mapping]] = ..., memory_bytes: _Optional[int] = ..., loaded: _Optional[bool] = ..., descriptor_dim: _Optional[int] = ..., index_type: _Optional[str] = ..., local_features_preparing: _Optional[bool] = ..., local_features_ready: _Optional[int] = ..., partition: _Optional[int] = ..., partitions: _Optional[int] = ..., held_versions: _Optional[_Iterable[str]] = ...) -> None: ...

class ReloadRequest(_message.Message):
    __slots__ = ("version",)
    VERSION_FIELD_NUMBER: _ClassVar[int]
    version: str
    def __init__(self, version: _Optional[str] = ...) -> None: ...
