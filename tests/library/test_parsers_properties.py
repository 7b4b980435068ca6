"""Every parser of outside input, fed arbitrary input by hypothesis (issue #13, the hostile corpus).

The property is the same for each: a valid result, or the product's own error (vpr.errors.VPRError, or the
gateway's ApiError with a 4xx status naming a field), never another exception. A KeyError, TypeError or
OverflowError escaping a parser becomes a 500 in the gateway, UNKNOWN over gRPC, or a traceback from the
CLI instead of the one line naming the file, line and field.

Examples are bounded (max_examples) and deadline-free, so the file runs in seconds on a shared 2-core
machine; the strategies lean towards the inputs that broke parsers before (NaN, inf, huge numbers, NUL
bytes, wrong JSON types, trailing newlines) rather than uniform noise.
"""

from __future__ import annotations

import io
import json
import math
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from PIL import Image

from services.gateway.config import GatewaySettings
from services.gateway.errors import ApiError
from services.gateway.querystring import parse_lenient
from services.gateway.searching import MAX_RADIUS_M, parse_search_params
from services.settings import load_settings
from vpr.datasets import ImageRecord, read_manifest, read_panorama_metadata, vpr_name_record
from vpr.errors import VPRError
from vpr.gallery.store import check_city
from vpr.gallery.store import read_manifest as read_gallery_manifest
from vpr.images import decode_image
from vpr.panorama import PanoramaConfig, to_equirectangular
from vpr.poi import read_pois

FEW = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
MANY = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# Strings that broke or nearly broke parsers: numbers Python's float() accepts but no range check should,
# separators, NUL, a trailing newline (which `re.match(...$)` lets through).
TRICKY_TEXT = st.sampled_from(
    [
        "",
        " ",
        "nan",
        "NaN",
        "-nan",
        "inf",
        "-inf",
        "Infinity",
        "1e309",
        "-1e309",
        "1e-320",
        "0",
        "-0",
        "00",
        "1_000",
        "0x10",
        "٣",  # an Arabic-Indic digit: int() and float() accept it
        "90.0000001",
        "-90",
        "180",
        "181",
        "9" * 400,
        "1.5",
        "-1",
        "true",
        "on",
        "\x00",
        "a\x00b",
        "turin\n",
        "../../etc/passwd",
        "' OR 1=1 --",
        "<script>alert(1)</script>",
        ",",
        ",,turin,,",
        "?",
        "&",
        "=",
    ]
)
TEXT = st.one_of(TRICKY_TEXT, st.text(max_size=20))


@pytest.fixture(scope="module")
def gateway_settings():
    return load_settings(GatewaySettings, redis_url=None, max_k=50, default_k=10, max_saved_predictions=5)


@pytest.fixture(scope="module")
def scratch():
    """One folder for the whole module: hypothesis runs many examples per test, function fixtures once."""
    with tempfile.TemporaryDirectory(prefix="vpr-parsers-") as folder:
        yield Path(folder)


def _write(folder: Path, name: str, data: bytes | str) -> Path:
    path = folder / name
    path.write_bytes(data.encode("utf-8", "surrogatepass") if isinstance(data, str) else data)
    return path


# -- the gateway's search parameters ------------------------------------------------------------------------
PARAMETER_NAMES = [
    "num_preds_per_query",
    "num_predictions",
    "num_preds_to_save",
    "precision",
    "center_lat",
    "center_lng",
    "radius",
    "cities",
    "cities[]",
    "rerank",
    "unknown",
]


@MANY
@given(st.dictionaries(st.sampled_from(PARAMETER_NAMES), st.lists(TEXT, min_size=1, max_size=3), max_size=8))
@example({"radius": ["nan"], "center_lat": ["45"], "center_lng": ["7"]})
@example({"radius": ["inf"]})
@example({"center_lat": ["inf"]})
@example({"center_lat": ["90.5"], "center_lng": [""]})
@example({"num_preds_per_query": ["9" * 400]})
@example({"precision": ["-1e309"]})
@example({"cities": ["turin\n"]})
def test_search_parameters_are_parsed_or_refused_with_a_4xx_naming_the_field(gateway_settings, values):
    try:
        params = parse_search_params(values, gateway_settings)
    except ApiError as error:
        assert 400 <= error.status < 500 and error.field, (error.status, error.field, error.message)
        assert error.message
        return
    assert 1 <= params.k <= gateway_settings.max_k
    assert 0 <= params.save <= min(params.k, gateway_settings.max_saved_predictions)
    assert 0 <= params.precision <= 5
    if params.radius_m is not None:
        assert math.isfinite(params.radius_m) and 0 < params.radius_m <= MAX_RADIUS_M
    if params.center is not None:
        lat, lng = params.center
        assert math.isfinite(lat) and math.isfinite(lng) and abs(lat) <= 90 and abs(lng) <= 180
    for city in params.cities:
        assert check_city(city) == city and "\n" not in city


# -- the thesis's lenient query string ----------------------------------------------------------------------
@MANY
@given(st.text(alphabet=st.sampled_from("ab=&?%;+ 0x\x00é\n#"), max_size=40) | st.text(max_size=40))
@example("center_lat=&radius=50000&num_predictions=10?apiKey=KEY")
@example("%zz=%%&=%00&a=%E9")
def test_the_lenient_query_string_always_reads_into_lists_of_strings(raw):
    values = parse_lenient(raw)
    assert isinstance(values, dict)
    for name, found in values.items():
        assert isinstance(name, str) and isinstance(found, list) and found
        assert all(isinstance(value, str) and "?" not in value for value in found)
    # What is read is what the thesis's glued-on key needs: a '?' never hides a parameter in a value.
    if "?apiKey=KEY" in raw and "%" not in raw.split("?apiKey=KEY")[0]:
        assert "KEY" in values.get("apiKey", [])


# -- manifests, panorama metadata, POIs -----------------------------------------------------------------------
CSV_CELL = st.one_of(TRICKY_TEXT, st.text(max_size=8), st.just('"quoted, comma"'), st.just('"unterminated'))
CSV_HEADERS = st.lists(
    st.sampled_from(
        ["path", "lat", "lng", "lon", "latitude", "city", "date", "heading", "crop_index", "pano_id", "x", "PATH"]
    ),
    min_size=0,
    max_size=6,
)


@st.composite
def csv_text(draw):
    header = draw(CSV_HEADERS)
    rows = draw(st.lists(st.lists(CSV_CELL, max_size=len(header) + 1), max_size=4))
    lines = [",".join(header)] + [",".join(row) for row in rows]
    return draw(st.sampled_from(["\n", "\r\n"])).join(lines) + draw(st.sampled_from(["", "\n"]))


def _records_are_sane(records: list) -> None:
    for record in records:
        assert isinstance(record, ImageRecord)
        assert math.isfinite(record.lat) and abs(record.lat) <= 90
        assert math.isfinite(record.lng) and abs(record.lng) <= 180
        assert record.heading is None or (math.isfinite(record.heading) and abs(record.heading) <= 360)
        assert record.crop_index is None or isinstance(record.crop_index, int)


@MANY
@given(csv_text() | st.binary(max_size=200).map(bytes) | st.text(max_size=100))
@example("path,lat,lng,crop_index\na.jpg,45,7,nan\n")
@example("path,lat,lng,crop_index\na.jpg,45,7,inf\n")
@example("path,lat,lng\na\x00b.jpg,45,7\n")
@example("path,lat,lng\n" + "a" * 200_000 + ",45,7\n")  # past the csv module's field size limit
@example(b"path,lat,lng\n\xff\xfe.jpg,45,7\n")
def test_image_manifests_are_read_or_refused_with_a_vpr_error(scratch, content):
    path = _write(scratch, "manifest.csv", content)
    try:
        records = read_manifest(path, city="turin")
    except VPRError as error:
        assert error.source == str(path)
        return
    _records_are_sane(records)


JSON_SCALARS = st.one_of(
    st.none(), st.booleans(), st.integers(), st.floats(), TRICKY_TEXT, st.text(max_size=6), st.just(10**400)
)
JSON_VALUES = st.recursive(
    JSON_SCALARS,
    lambda children: st.lists(children, max_size=3) | st.dictionaries(st.text(max_size=4), children, max_size=3),
    max_leaves=8,
)
PANORAMA_ROW = st.dictionaries(
    st.sampled_from(["pano_id", "lat", "lng", "date", "city", "heading", "path", "crop_index", "Lat", "longitude"]),
    JSON_VALUES,
    max_size=7,
)


@MANY
@given(
    st.one_of(
        st.lists(PANORAMA_ROW, max_size=3),
        st.fixed_dictionaries({"panoramas": st.lists(PANORAMA_ROW, max_size=3)}),
        JSON_VALUES,
    )
)
@example([{"pano_id": "p", "lat": 45, "lng": 7, "heading": [1]}])
@example([{"pano_id": "p", "lat": 45, "lng": 7, "crop_index": 1e308 * 10}])
@example([{"pano_id": "p", "lat": 45, "lng": 7, "path": {"a": 1}}])
@example([{"pano_id": "p\x00", "lat": 45, "lng": 7}])
@example([{"pano_id": ["p"], "lat": 45, "lng": 7}])
def test_panorama_metadata_json_is_read_or_refused_with_a_vpr_error(scratch, data):
    # allow_nan: Python's json writes NaN/Infinity and reads them back, so the reader must meet them too.
    path = _write(scratch, "panoramas.json", json.dumps(data, allow_nan=True))
    try:
        records = read_panorama_metadata(path, city="turin")
    except VPRError as error:
        assert error.source == str(path)
        return
    _records_are_sane(records)
    assert all(record.pano_id for record in records)


@FEW
@given(csv_text() | st.binary(max_size=120).map(bytes))
@example("pano_id,lat,lng\np1,45,7\np1,45,7\n")
@example("pano_id,lat,lng,heading\np1,45,7,1e999\n")
def test_panorama_metadata_csv_is_read_or_refused_with_a_vpr_error(scratch, content):
    header_fixed = content if isinstance(content, bytes) else content.replace("path", "pano_id", 1)
    path = _write(scratch, "panoramas.csv", header_fixed)
    try:
        records = read_panorama_metadata(path)
    except VPRError:
        return
    _records_are_sane(records)


@FEW
@given(
    st.lists(st.lists(CSV_CELL, min_size=0, max_size=5), max_size=4).map(
        lambda rows: "name,lat,lng,kind\n" + "\n".join(",".join(row) for row in rows)
    )
    | st.binary(max_size=100).map(bytes)
)
@example(b"name,lat,lng\n\xff,45,7\n")
@example("name,lat,lng\n" + "x" * 200_000 + ",45,7\n")
def test_poi_tables_are_read_or_refused_with_a_vpr_error(scratch, content):
    path = _write(scratch, "pois.csv", content)
    try:
        table = read_pois(path)
    except VPRError:
        return
    assert len(table.names) == len(table.lat) == len(table.lng)


# -- the gallery's manifest.json -------------------------------------------------------------------------------
MANIFEST_KEYS = ["city", "version", "model_id", "descriptor_dim", "count", "files", "index_type", "bbox"]


@MANY
@given(st.one_of(st.dictionaries(st.sampled_from(MANIFEST_KEYS), JSON_VALUES, max_size=8), JSON_VALUES))
@example(5)
@example("city")
@example(["city", "version", "model_id", "descriptor_dim", "count", "files"])
@example(None)
def test_the_gallery_manifest_is_read_or_refused_with_a_vpr_error(scratch, data):
    folder = scratch / "version"
    folder.mkdir(exist_ok=True)
    _write(folder, "manifest.json", json.dumps(data, allow_nan=True))
    try:
        manifest = read_gallery_manifest(folder)
    except VPRError as error:
        assert error.source == str(folder / "manifest.json")
        return
    assert isinstance(manifest, dict)
    assert {"city", "version", "model_id", "descriptor_dim", "count", "files"} <= manifest.keys()


@FEW
@given(st.binary(max_size=64).map(bytes))
@example(b"\xff\xfe{}")
def test_an_undecodable_gallery_manifest_is_a_corrupt_file(scratch, data):
    folder = scratch / "version-bytes"
    folder.mkdir(exist_ok=True)
    _write(folder, "manifest.json", data)
    try:
        manifest = read_gallery_manifest(folder)
    except VPRError:
        return
    assert isinstance(manifest, dict)


# -- VPR file names ----------------------------------------------------------------------------------------------
VPR_FIELD = st.one_of(
    TRICKY_TEXT.filter(lambda text: "@" not in text), st.floats(allow_nan=True).map(str), st.text(max_size=6)
)


@MANY
@given(st.lists(VPR_FIELD, max_size=10).map(lambda fields: "@" + "@".join(fields) + "@.jpg") | st.text(max_size=40))
@example("@0543256.96@4178906.92@10@S@37.7549@-122.4194@pano123@@@@@@@.jpg")
@example("@1@2@10@S@nan@7@p@.jpg")
@example("@1@2@10@S@45@inf@p@.jpg")
@example("@1@2@10@S@45@7@.jpg")
@example("@@@@@@@.jpg")
def test_vpr_file_names_are_parsed_or_refused_with_a_vpr_error(name):
    try:
        record = vpr_name_record(name, f"/data/queries/{name}")
    except VPRError as error:
        assert error.field in ("filename", "lat", "lng") and error.source == f"/data/queries/{name}"
        return
    _records_are_sane([record])
    assert record.path == f"/data/queries/{name}"


# -- panorama settings and shapes ----------------------------------------------------------------------------------
@MANY
@given(
    st.integers(-10, 10_000) | st.just(0),
    st.integers(-10, 6000),
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(-3, 400),
    st.floats(allow_nan=True, allow_infinity=True),
)
@example(3584, 512, math.nan, 7, 0.0)
@example(3584, 512, 0.0, 7, math.nan)
@example(0, 0, 0.0, 7, 0.0)
def test_panorama_settings_are_accepted_only_when_they_describe_a_band(width, band_height, centre, count, overlap):
    try:
        config = PanoramaConfig(
            width=width, band_height=band_height, band_center_deg=centre, crop_count=count, overlap=overlap
        )
    except VPRError as error:
        assert error.field in ("width", "band_height", "band_center_deg", "crop_count", "overlap")
        return
    assert math.isfinite(config.band_center_deg) and abs(config.band_center_deg) + config.band_fov_deg / 2 <= 90
    assert 0 <= config.overlap < 1 and config.crop_count >= 1
    height, crop_width = config.crop_size
    assert height == config.band_height and crop_width >= 1


@FEW
@given(st.integers(0, 40), st.integers(0, 80), st.sampled_from([1, 3, 4]))
def test_a_panorama_that_is_not_two_to_one_is_refused_naming_its_shape(height, width, channels):
    pixels = np.zeros((height, width, channels) if channels > 1 else (height, width), np.uint8)
    config = PanoramaConfig(width=64, band_height=16)
    try:
        equirect = to_equirectangular(pixels, config, source="pano.jpg")
    except VPRError as error:
        assert error.source == "pano.jpg" and f"{width}×{height}" in error.message
        return
    assert equirect.shape[:2] == (32, 64)


# -- image decoding -------------------------------------------------------------------------------------------------
def _encoded(format_name: str, mode: str, size: tuple[int, int], **options) -> bytes:
    rng = np.random.default_rng(size[0] * 31 + size[1])
    image = Image.fromarray(rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)).convert(mode)
    buffer = io.BytesIO()
    image.save(buffer, format_name, **options)
    return buffer.getvalue()


SEEDS = [
    _encoded("JPEG", "RGB", (24, 16)),
    _encoded("JPEG", "CMYK", (24, 16)),
    _encoded("PNG", "P", (24, 16)),
    _encoded("PNG", "RGBA", (24, 16)),
    _encoded("PNG", "I;16", (24, 16)),
    _encoded("WEBP", "RGB", (24, 16)),
    _encoded("GIF", "P", (24, 16)),
    _encoded("BMP", "RGB", (24, 16)),
    _encoded("TIFF", "RGB", (24, 16)),
    _encoded("TIFF", "RGB", (24, 16), compression="tiff_lzw"),
]


@st.composite
def damaged_images(draw):
    """A valid small image of each format, then truncated, bit-flipped or spliced: the decoders' edge cases."""
    data = bytearray(draw(st.sampled_from(SEEDS)))
    for _ in range(draw(st.integers(0, 4))):
        position = draw(st.integers(0, len(data) - 1))
        data[position] = draw(st.integers(0, 255))
    cut = draw(st.integers(0, len(data)))
    return bytes(data[:cut] if draw(st.booleans()) else data)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(damaged_images() | st.binary(max_size=64).map(bytes))
@example(b"")
@example(b"GIF89a")
@example(b"\x89PNG\r\n\x1a\n")
@example(b"\xff\xd8\xff")
@example(b"BM" + b"\x00" * 60)
@example(b"II*\x00")
def test_decoding_arbitrary_bytes_gives_rgb_pixels_or_an_input_error(data):
    try:
        decoded = decode_image(data, source="upload.jpg", max_pixels=10_000)
    except VPRError as error:
        assert error.source == "upload.jpg" and error.message
        return
    pixels = decoded.pixels
    assert pixels.dtype == np.uint8 and pixels.ndim == 3 and pixels.shape[2] == 3
    assert 0 < pixels.shape[0] * pixels.shape[1] <= 10_000
