"""Malformed and oversized messages sent straight to each gRPC tier (issue #13, the hostile corpus).

Every tier (embedder, shard, router) runs for real on an ephemeral port, with max_message_bytes set low
(64 KiB) so the size limit is reached cheaply. Requests are sent as raw bytes through a generic
`channel.unary_unary` with identity serializers, so a test can send what no generated stub would: bytes that
are no protobuf at all, shapes that disagree with their data, NaN, zero and huge numbers.

Each hostile request must get a refusal with a deliberate code (INVALID_ARGUMENT naming the problem, or
RESOURCE_EXHAUSTED for the size limit), never UNKNOWN or INTERNAL (a crash inside the handler), and the
tier must answer a valid request right after it.
"""

from __future__ import annotations

import io
import json
import struct
import zlib

import grpc
import numpy as np
import pytest
from PIL import Image

from services.embedder.config import EmbedderSettings
from services.embedder.server import create_server as create_embedder
from services.router.config import RouterSettings
from services.settings import load_settings
from services.shard.config import ShardSettings
from tests.support.cluster import DIM, MODEL_ID, publish, random_city
from tests.support.factories import textured_image
from vpr.gallery.store import GalleryStore
from vpr.v1 import common_pb2, embedder_pb2, router_pb2, shard_pb2

MAX_MESSAGE_BYTES = 64 * 1024
MAX_IMAGES = 4
SHARD_SEARCH = "/vpr.v1.Shard/Search"
SHARD_RELOAD = "/vpr.v1.Shard/Reload"
ROUTER_SEARCH = "/vpr.v1.Router/Search"
EMBED = "/vpr.v1.Embedder/Embed"
REFUSED = grpc.StatusCode.INVALID_ARGUMENT
TOO_LARGE = grpc.StatusCode.RESOURCE_EXHAUSTED


@pytest.fixture(scope="module")
def tiers(loop, tmp_path_factory):
    """A private embedder, a turin shard (a milan gallery beside it in the store), and a router over the shard."""
    root = tmp_path_factory.mktemp("malformed-store")
    store = GalleryStore(root)
    rng = np.random.default_rng(13)
    for city in ("turin", "milan"):
        publish(store, city, *random_city(rng, city, 40))
    shard, shard_addr = loop.start_shard(
        ShardSettings(
            verify_model=False,
            store_root=root,
            city="turin",
            watch_interval_s=0,
            grace_s=0,
            max_message_bytes=MAX_MESSAGE_BYTES,
        )
    )
    shards_file = root / "shards.json"
    shards_file.write_text(json.dumps({"shards": [{"city": "turin", "addresses": [shard_addr]}]}))
    router, router_addr = loop.start_router(
        RouterSettings(shards_file=shards_file, grace_s=0, cache_memory_entries=0, max_message_bytes=MAX_MESSAGE_BYTES)
    )
    embedder_settings = load_settings(
        EmbedderSettings,
        engine="torch",
        input_long_side=64,
        long_sides=(),
        threads=1,
        decode_workers=1,
        grace_s=0,
        onnx_cache_dir=root / "onnx",
        max_message_bytes=MAX_MESSAGE_BYTES,
        max_images_per_request=MAX_IMAGES,
        max_pixels=1_000_000,
    )

    async def start_embedder():
        server = create_embedder(embedder_settings)
        await server.start()
        return server

    embedder = loop.run(start_embedder(), timeout=180)
    yield {"shard": shard_addr, "router": router_addr, "embedder": f"127.0.0.1:{embedder.port}", "shard_server": shard}
    for server in (router, shard, embedder):
        loop.run(server.stop(0))


def call(address: str, method: str, payload: bytes, timeout_s: float = 20.0) -> tuple[grpc.StatusCode, str]:
    """One unary call with identity serializers: the bytes go on the wire exactly as given."""
    with grpc.insecure_channel(address) as channel:
        rpc = channel.unary_unary(method, request_serializer=None, response_deserializer=None)
        try:
            rpc(payload, timeout=timeout_s)
        except grpc.RpcError as error:
            return error.code(), error.details() or ""
        return grpc.StatusCode.OK, ""


# -- valid requests, to show the tier still answers after each hostile one -----------------------------------
def descriptors(rows: np.ndarray, model_id: str = MODEL_ID, **fields) -> common_pb2.DescriptorBatch:
    matrix = np.ascontiguousarray(rows, dtype="<f4")
    shape = {"count": matrix.shape[0], "dim": matrix.shape[1], **fields}
    return common_pb2.DescriptorBatch(data=matrix.tobytes(), model_id=model_id, **shape)


def unit_query(count: int = 1) -> np.ndarray:
    rows = np.random.default_rng(7).standard_normal((count, DIM)).astype(np.float32)
    return rows / np.linalg.norm(rows, axis=1, keepdims=True)


def jpeg(seed: int = 1) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(textured_image(seed, 48, 64)).save(buffer, "JPEG", quality=90)
    return buffer.getvalue()


VALID = {
    "shard": (SHARD_SEARCH, shard_pb2.ShardSearchRequest(queries=descriptors(unit_query()), k=3)),
    "router": (ROUTER_SEARCH, router_pb2.RouterSearchRequest(queries=descriptors(unit_query()), k=3)),
    "embedder": (EMBED, embedder_pb2.EmbedRequest(images=[embedder_pb2.ImageInput(encoded=jpeg(), name="ok.jpg")])),
}


def assert_still_serving(tiers, tier: str) -> None:
    method, request = VALID[tier]
    code, details = call(tiers[tier], method, request.SerializeToString())
    assert code == grpc.StatusCode.OK, f"{tier} no longer answers a valid request: {code} {details}"


# -- hostile payloads -------------------------------------------------------------------------------------------
NOT_PROTOBUF = {
    "truncated varint": b"\xff\xff\xff\xff",
    "length past the end": b"\x0a\xff\xff\xff\xff\x0f",  # field 1, length-delimited, length ~4 GB
    "end-group tag": b"\x0c",
    "reserved wire type 6": b"\x0e\x00",
    "text": b"../../etc/passwd' OR 1=1 -- <script>",
}


def png_header_declaring(width: int, height: int) -> bytes:
    """A PNG signature and IHDR declaring width×height, with one tiny IDAT: decoders read the size first."""

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\x00" * 16)) + chunk(b"IEND", b"")
    )


def nan_rows() -> np.ndarray:
    rows = unit_query(2)
    rows[1, 3] = np.nan
    return rows


def inf_rows() -> np.ndarray:
    rows = unit_query(1)
    rows[0, 0] = np.inf
    return rows


# The DescriptorBatch cases the shard and the router read alike: (name, batch, k, the words the refusal says).
DESCRIPTOR_CASES = [
    ("bytes shorter than count×dim", descriptors(unit_query(), count=2), 3, "needs"),
    ("bytes longer than count×dim", descriptors(unit_query(2), count=1), 3, "needs"),
    ("count×dim overflowing 32 bits", descriptors(unit_query(), count=2**32 - 1, dim=2**32 - 1), 3, "needs"),
    ("dim 0", common_pb2.DescriptorBatch(data=b"", count=1, dim=0, model_id=MODEL_ID), 3, "needs"),
    ("no queries", common_pb2.DescriptorBatch(data=b"", count=0, dim=DIM, model_id=MODEL_ID), 3, "query"),
    ("NaN in a descriptor", descriptors(nan_rows()), 3, "finite"),
    ("inf in a descriptor", descriptors(inf_rows()), 3, "finite"),
    ("no model id", descriptors(unit_query(), model_id=""), 3, "model id"),
    ("another model", descriptors(unit_query(), model_id="other-model"), 3, "model"),
    ("another dimension", descriptors(unit_query()[:, :8]), 3, "dim"),
    ("k = 0", descriptors(unit_query()), 0, "k is 1 to"),
    ("k = 2**32 - 1", descriptors(unit_query()), 2**32 - 1, "k is 1 to"),
]


@pytest.mark.parametrize("tier", ["shard", "router", "embedder"])
@pytest.mark.parametrize("name", list(NOT_PROTOBUF))
def test_bytes_that_are_no_protobuf_are_refused_as_invalid_argument(tiers, tier, name):
    method = VALID[tier][0]
    code, details = call(tiers[tier], method, NOT_PROTOBUF[name])
    assert code == REFUSED, (code, details)
    assert "not a valid" in details and "protobuf" in details
    assert_still_serving(tiers, tier)


@pytest.mark.parametrize("tier", ["shard", "router", "embedder"])
def test_a_message_over_the_size_limit_is_resource_exhausted(tiers, tier):
    method, request = VALID[tier]
    oversized = request.SerializeToString() + b"\x9a\x05" + b"\x80\x80\x04" + b"\x00" * 65536  # field 83, 64 KiB
    assert len(oversized) > MAX_MESSAGE_BYTES
    code, details = call(tiers[tier], method, oversized)
    assert code == TOO_LARGE, (code, details)
    assert_still_serving(tiers, tier)


@pytest.mark.parametrize("tier", ["shard", "router"])
@pytest.mark.parametrize("name, batch, k, words", DESCRIPTOR_CASES, ids=[case[0] for case in DESCRIPTOR_CASES])
def test_bad_descriptor_batches_are_refused_naming_the_problem(tiers, tier, name, batch, k, words):
    message = shard_pb2.ShardSearchRequest if tier == "shard" else router_pb2.RouterSearchRequest
    method = SHARD_SEARCH if tier == "shard" else ROUTER_SEARCH
    code, details = call(tiers[tier], method, message(queries=batch, k=k).SerializeToString())
    assert code == REFUSED, (code, details)
    assert words in details, details
    assert_still_serving(tiers, tier)


CIRCLES = [
    ("NaN latitude", common_pb2.GeoCircle(lat=float("nan"), lng=7.68, radius_m=500), "lat"),
    ("latitude 91", common_pb2.GeoCircle(lat=91, lng=7.68, radius_m=500), "lat"),
    ("infinite longitude", common_pb2.GeoCircle(lat=45, lng=float("inf"), radius_m=500), "lng"),
    ("negative radius", common_pb2.GeoCircle(lat=45.07, lng=7.68, radius_m=-1), "radius"),
    ("NaN radius", common_pb2.GeoCircle(lat=45.07, lng=7.68, radius_m=float("nan")), "radius"),
    ("zero radius", common_pb2.GeoCircle(lat=45.07, lng=7.68, radius_m=0), "radius"),
]


@pytest.mark.parametrize("tier", ["shard", "router"])
@pytest.mark.parametrize("name, circle, words", CIRCLES, ids=[case[0] for case in CIRCLES])
def test_bad_search_circles_are_refused(tiers, tier, name, circle, words):
    message = shard_pb2.ShardSearchRequest if tier == "shard" else router_pb2.RouterSearchRequest
    method = SHARD_SEARCH if tier == "shard" else ROUTER_SEARCH
    request = message(queries=descriptors(unit_query()), k=3, circle=circle)
    code, details = call(tiers[tier], method, request.SerializeToString())
    assert code == REFUSED, (code, details)
    assert words in details, details
    assert_still_serving(tiers, tier)


@pytest.mark.parametrize("tier", ["shard", "router"])
def test_precision_past_five_and_unreadable_local_features_are_refused(tiers, tier):
    message = shard_pb2.ShardSearchRequest if tier == "shard" else router_pb2.RouterSearchRequest
    method = SHARD_SEARCH if tier == "shard" else ROUTER_SEARCH
    code, details = call(
        tiers[tier], method, message(queries=descriptors(unit_query()), k=3, precision=99).SerializeToString()
    )
    assert code == REFUSED and "precision" in details, (code, details)
    rerank = common_pb2.RerankRequest(
        queries=common_pb2.LocalFeatureBatch(features=[b"PK\x03\x04 not a zip"], settings_id="some-settings"), k=5
    )
    request = message(queries=descriptors(unit_query()), k=3, rerank=rerank)
    code, details = call(tiers[tier], method, request.SerializeToString())
    # The client's bytes are bad input (INVALID_ARGUMENT), not a corrupt file of ours (DATA_LOSS).
    assert code == REFUSED and "local features" in details, (code, details)
    assert_still_serving(tiers, tier)


@pytest.mark.parametrize(
    "cities, vote_groups, words",
    [
        (["../../etc/passwd"], 0, "unknown city"),
        (["turin\n"], 0, "unknown city"),
        (["' OR 1=1 --"], 0, "unknown city"),
        (["x" * 10_000], 0, "unknown city"),
        ([], 2, "vote_groups"),  # 1 query cannot form 2 groups
    ],
)
def test_router_refuses_unknown_cities_and_uneven_vote_groups(tiers, cities, vote_groups, words):
    request = router_pb2.RouterSearchRequest(
        queries=descriptors(unit_query()), k=3, cities=cities, vote_groups=vote_groups
    )
    code, details = call(tiers["router"], ROUTER_SEARCH, request.SerializeToString())
    assert code == REFUSED and words in details, (code, details)
    assert_still_serving(tiers, "router")


@pytest.mark.parametrize(
    "version", ["../../milan/versions/v000001", "v000001/../../../milan/versions/v000001", "v000001\n", "..", "/etc"]
)
def test_shard_reload_refuses_version_names_that_leave_its_city(tiers, version):
    """A version name walking out of versions/ would make the turin shard serve another city's gallery."""
    code, details = call(tiers["shard"], SHARD_RELOAD, shard_pb2.ReloadRequest(version=version).SerializeToString())
    assert code == REFUSED and "version" in details, (code, details)
    info = tiers["shard_server"].servicer
    assert info.gallery.city == "turin" and info.gallery.folder.parent.parent.name == "turin"
    assert_still_serving(tiers, "shard")


def _image(**source) -> embedder_pb2.ImageInput:
    return embedder_pb2.ImageInput(name="hostile.jpg", **source)


EMBED_CASES = [
    ("no images", embedder_pb2.EmbedRequest(), "at least one image"),
    ("too many images", embedder_pb2.EmbedRequest(images=[_image(encoded=jpeg(i)) for i in range(5)]), "limit"),
    ("neither bytes nor pixels", embedder_pb2.EmbedRequest(images=[_image()]), "neither"),
    ("empty file", embedder_pb2.EmbedRequest(images=[_image(encoded=b"")]), "empty"),
    ("text named .jpg", embedder_pb2.EmbedRequest(images=[_image(encoded=b"hello, I am text")]), "not a readable"),
    ("truncated JPEG", embedder_pb2.EmbedRequest(images=[_image(encoded=jpeg()[:300])]), "hostile.jpg"),
    (
        "PNG declaring 30000×30000",
        embedder_pb2.EmbedRequest(images=[_image(encoded=png_header_declaring(30_000, 30_000))]),
        "exceeds the limit",
    ),
    (
        "pixels 0×0",
        embedder_pb2.EmbedRequest(images=[_image(pixels=embedder_pb2.PixelTensor(data=b"", height=0, width=0))]),
        "positive",
    ),
    (
        "pixels declaring 30000×30000",
        embedder_pb2.EmbedRequest(
            images=[_image(pixels=embedder_pb2.PixelTensor(data=b"\x00" * 12, height=30_000, width=30_000))]
        ),
        "exceeds the limit",
    ),
    (
        "pixels whose bytes disagree with the shape",
        embedder_pb2.EmbedRequest(
            images=[_image(pixels=embedder_pb2.PixelTensor(data=b"\x00" * 10, height=2, width=2))]
        ),
        "needs 12",
    ),
]


@pytest.mark.parametrize("name, request_, words", EMBED_CASES, ids=[case[0] for case in EMBED_CASES])
def test_embedder_refuses_bad_images_naming_the_problem(tiers, name, request_, words):
    code, details = call(tiers["embedder"], EMBED, request_.SerializeToString())
    assert code == REFUSED, (code, details)
    assert words in details, details
    assert_still_serving(tiers, "embedder")
