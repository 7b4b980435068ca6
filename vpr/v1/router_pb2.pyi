from vpr.v1 import common_pb2 as _common_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class SequenceFrameRequest(_message.Message):
    __slots__ = ("sequence_id", "frame", "search")
    SEQUENCE_ID_FIELD_NUMBER: _ClassVar[int]
    FRAME_FIELD_NUMBER: _ClassVar[int]
    SEARCH_FIELD_NUMBER: _ClassVar[int]
    sequence_id: str
    frame: int
    search: RouterSearchRequest
    def __init__(self, sequence_id: _Optional[str] = ..., frame: _Optional[int] = ..., search: _Optional[_Union[RouterSearchRequest, _Mapping]] = ...) -> None: ...

class SequenceFrameResponse(_message.Message):
    __slots__ = ("hits", "frame", "frames_used", "coverage", "gallery_versions", "model_id")
    class GalleryVersionsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: str
        def __init__(self, key: _Optional[str] = ..., value: _Optional[str] = ...) -> None: ...
    HITS_FIELD_NUMBER: _ClassVar[int]
    FRAME_FIELD_NUMBER: _ClassVar[int]
    FRAMES_USED_FIELD_NUMBER: _ClassVar[int]
    COVERAGE_FIELD_NUMBER: _ClassVar[int]
    GALLERY_VERSIONS_FIELD_NUMBER: _ClassVar[int]
    MODEL_ID_FIELD_NUMBER: _ClassVar[int]
    hits: _common_pb2.HitList
    frame: int
    frames_used: int
    coverage: Coverage
    gallery_versions: _containers.ScalarMap[str, str]
    model_id: str
    def __init__(self, hits: _Optional[_Union[_common_pb2.HitList, _Mapping]] = ..., frame: _Optional[int] = ..., frames_used: _Optional[int] = ..., coverage: _Optional[_Union[Coverage, _Mapping]] = ..., gallery_versions: _Optional[_Mapping[str, str]] = ..., model_id: _Optional[str] = ...) -> None: ...

class RouterSearchRequest(_message.Message):
    __slots__ = ("queries", "k", "circle", "cities", "precision", "bypass_cache", "vote_groups", "rerank", "sequence")
    QUERIES_FIELD_NUMBER: _ClassVar[int]
    K_FIELD_NUMBER: _ClassVar[int]
    CIRCLE_FIELD_NUMBER: _ClassVar[int]
    CITIES_FIELD_NUMBER: _ClassVar[int]
    PRECISION_FIELD_NUMBER: _ClassVar[int]
    BYPASS_CACHE_FIELD_NUMBER: _ClassVar[int]
    VOTE_GROUPS_FIELD_NUMBER: _ClassVar[int]
    RERANK_FIELD_NUMBER: _ClassVar[int]
    SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    queries: _common_pb2.DescriptorBatch
    k: int
    circle: _common_pb2.GeoCircle
    cities: _containers.RepeatedScalarFieldContainer[str]
    precision: int
    bypass_cache: bool
    vote_groups: int
    rerank: _common_pb2.RerankRequest
    sequence: _common_pb2.SequenceRequest
    def __init__(self, queries: _Optional[_Union[_common_pb2.DescriptorBatch, _Mapping]] = ..., k: _Optional[int] = ..., circle: _Optional[_Union[_common_pb2.GeoCircle, _Mapping]] = ..., cities: _Optional[_Iterable[str]] = ..., precision: _Optional[int] = ..., bypass_cache: _Optional[bool] = ..., vote_groups: _Optional[int] = ..., rerank: _Optional[_Union[_common_pb2.RerankRequest, _Mapping]] = ..., sequence: _Optional[_Union[_common_pb2.SequenceRequest, _Mapping]] = ...) -> None: ...

class ShardFailure(_message.Message):
    __slots__ = ("city", "address", "reason")
    CITY_FIELD_NUMBER: _ClassVar[int]
    ADDRESS_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    city: str
    address: str
    reason: str
    def __init__(self, city: _Optional[str] = ..., address: _Optional[str] = ..., reason: _Optional[str] = ...) -> None: ...

class Coverage(_message.Message):
    __slots__ = ("asked", "answered", "failed", "hedged")
    ASKED_FIELD_NUMBER: _ClassVar[int]
    ANSWERED_FIELD_NUMBER: _ClassVar[int]
    FAILED_FIELD_NUMBER: _ClassVar[int]
    HEDGED_FIELD_NUMBER: _ClassVar[int]
    asked: _containers.RepeatedScalarFieldContainer[str]
    answered: _containers.RepeatedScalarFieldContainer[str]
    failed: _containers.RepeatedCompositeFieldContainer[ShardFailure]
    hedged: int
    def __init__(self, asked: _Optional[_Iterable[str]] = ..., answered: _Optional[_Iterable[str]] = ..., failed: _Optional[_Iterable[_Union[ShardFailure, _Mapping]]] = ..., hedged: _Optional[int] = ...) -> None: ...

class RouterSearchResponse(_message.Message):
    __slots__ = ("results", "coverage", "gallery_versions", "model_id", "cached")
    class GalleryVersionsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: str
        def __init__(self, key: _Optional[str] = ..., value: _Optional[str] = ...) -> None: ...
    RESULTS_FIELD_NUMBER: _ClassVar[int]
    COVERAGE_FIELD_NUMBER: _ClassVar[int]
    GALLERY_VERSIONS_FIELD_NUMBER: _ClassVar[int]
    MODEL_ID_FIELD_NUMBER: _ClassVar[int]
    CACHED_FIELD_NUMBER: _ClassVar[int]
    results: _containers.RepeatedCompositeFieldContainer[_common_pb2.HitList]
    coverage: Coverage
    gallery_versions: _containers.ScalarMap[str, str]
    model_id: str
    cached: bool
    def __init__(self, results: _Optional[_Iterable[_Union[_common_pb2.HitList, _Mapping]]] = ..., coverage: _Optional[_Union[Coverage, _Mapping]] = ..., gallery_versions: _Optional[_Mapping[str, str]] = ..., model_id: _Optional[str] = ..., cached: _Optional[bool] = ...) -> None: ...

class ListShardsRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class ShardStatus(_message.Message):
    __slots__ = ("city", "address", "healthy", "gallery_version", "model_id", "bbox", "count", "local_features_preparing", "local_features_ready", "partition", "partitions")
    CITY_FIELD_NUMBER: _ClassVar[int]
    ADDRESS_FIELD_NUMBER: _ClassVar[int]
    HEALTHY_FIELD_NUMBER: _ClassVar[int]
    GALLERY_VERSION_FIELD_NUMBER: _ClassVar[int]
    MODEL_ID_FIELD_NUMBER: _ClassVar[int]
    BBOX_FIELD_NUMBER: _ClassVar[int]
    COUNT_FIELD_NUMBER: _ClassVar[int]
    LOCAL_FEATURES_PREPARING_FIELD_NUMBER: _ClassVar[int]
    LOCAL_FEATURES_READY_FIELD_NUMBER: _ClassVar[int]
    PARTITION_FIELD_NUMBER: _ClassVar[int]
    PARTITIONS_FIELD_NUMBER: _ClassVar[int]
    city: str
    address: str
    healthy: bool
    gallery_version: str
    model_id: str
    bbox: _common_pb2.BoundingBox
    count: int
    local_features_preparing: bool
    local_features_ready: int
    partition: int
    partitions: int
    def __init__(self, city: _Optional[str] = ..., address: _Optional[str] = ..., healthy: _Optional[bool] = ..., gallery_version: _Optional[str] = ..., model_id: _Optional[str] = ..., bbox: _Optional[_Union[_common_pb2.BoundingBox, _Mapping]] = ..., count: _Optional[int] = ..., local_features_preparing: _Optional[bool] = ..., local_features_ready: _Optional[int] = ..., partition: _Optional[int] = ..., partitions: _Optional[int] = ...) -> None: ...

class ListShardsResponse(_message.Message):
    __slots__ = ("shards",)
    SHARDS_FIELD_NUMBER: _ClassVar[int]
    shards: _containers.RepeatedCompositeFieldContainer[ShardStatus]
    def __init__(self, shards: _Optional[_Iterable[_Union[ShardStatus, _Mapping]]] = ...) -> None: ...
