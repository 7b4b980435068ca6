"""The hostile corpus over HTTP (issue #13): every input generated here, sent through the gateway's search routes
(v1 and the thesis's uploadAndProcessSet) and the other routes that take a name, against the real session cluster.

- Accepted and searched correctly: the same picture as an EXIF-rotated JPEG, CMYK JPEG, 16-bit PNG, palette PNG,
  RGBA PNG, WebP and animated GIF gives the same top-1 as the plain RGB JPEG of that picture.
- Refused with a 4xx whose envelope names the field and the problem: empty, truncated, a declared 30000×30000,
  text named .jpg, bodies and files over the limits, too many files, bad search parameters.
- Injection and traversal strings in every name the API takes (upload file names, city names, usernames, key
  names, gallery keys, saved-prediction paths): never a 500, and afterwards no file anywhere but under the
  gateway's storage directory (and its own database file) was written.
"""

from __future__ import annotations

import io
import os
import re
import struct
import tempfile
import tracemalloc
import zlib
from pathlib import Path
from urllib.parse import quote

import numpy as np
import pytest
from PIL import Image

from vpr.errors import InputError
from vpr.images import decode_image

THESIS = "/api/v1/searchengine/search/uploadAndProcessSet"
ROOT = Path(__file__).resolve().parents[2]
HOSTILE_NAMES = [
    "../../etc/passwd",
    "..\\..\\windows\\win.ini",
    "..\x00",
    "/etc/passwd",
    "<script>alert(1)</script>",
    "' OR 1=1 --",
    '"; DROP TABLE gateway_users; --',
    "x" * 5000,
    "東京タワー🗼",
    "\u202egpj.exe",  # right-to-left override: shows as "exe.jpg"
    "name\r\nSet-Cookie: a=b",
    "%2e%2e%2f%2e%2e%2fetc%2fpasswd",
]


# -- the picture in every format --------------------------------------------------------------------------------
def encode(image: Image.Image, format_name: str, **options) -> bytes:
    buffer = io.BytesIO()
    image.save(buffer, format_name, **options)
    return buffer.getvalue()


def rotated_with_exif(upright: Image.Image, orientation: int) -> bytes:
    """A JPEG whose stored pixels are turned so that applying its EXIF orientation gives `upright` back."""
    # Orientation 6 is displayed by turning 90° clockwise, so the stored copy is turned 90° counter-clockwise
    # (and 8 the other way round).
    stored = upright.transpose(Image.Transpose.ROTATE_90 if orientation == 6 else Image.Transpose.ROTATE_270)
    exif = Image.Exif()
    exif[0x0112] = orientation
    return encode(stored, "JPEG", quality=95, exif=exif)


def sixteen_bit(grey: Image.Image) -> bytes:
    values = np.asarray(grey, np.uint16) * 257  # the full 16-bit range: the decoder must scale, not clip
    image = Image.fromarray(values.astype(np.uint16))  # mode I;16
    data = encode(image, "PNG")
    assert Image.open(io.BytesIO(data)).mode.startswith("I"), "Pillow did not write a 16-bit PNG"
    return data


def with_alpha(picture: Image.Image) -> bytes:
    rgba = picture.convert("RGBA")
    alpha = np.full(picture.size[::-1], 255, np.uint8)
    alpha[:4, :4] = 0  # a transparent corner: composited onto white, far too small to move the search
    rgba.putalpha(Image.fromarray(alpha))
    return encode(rgba, "PNG")


def animated_gif(first: Image.Image, second: Image.Image) -> bytes:
    """Two frames; the search must use the first (the second is another gallery image entirely)."""
    frames = [frame.convert("P", palette=Image.Palette.ADAPTIVE) for frame in (first, second)]
    data = encode(frames[0], "GIF", save_all=True, append_images=frames[1:], duration=100, loop=0)
    assert getattr(Image.open(io.BytesIO(data)), "n_frames", 1) == 2
    return data


def png_declaring(width: int, height: int) -> bytes:
    """A PNG whose IHDR declares width×height, followed by a few bytes of image data: the header is all a
    decoder needs to know how much memory the pixels would take."""

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\x00" * 64)) + chunk(b"IEND", b"")
    )


def jpeg_declaring(width: int, height: int, small_jpeg: bytes) -> bytes:
    """A real small JPEG with its frame header (SOF0) rewritten to declare width×height."""
    data = bytearray(small_jpeg)
    sof = data.find(b"\xff\xc0")
    assert sof > 0, "no baseline frame header in the JPEG"
    data[sof + 5 : sof + 9] = struct.pack(">HH", height, width)
    return bytes(data)


# Files and parameters are refused before any database work: one database shows it. Names reach the
# database, so their tests run on all three.
SQLITE_ONLY = pytest.mark.parametrize("gateway_databases", ["sqlite"], indirect=True)


@pytest.fixture(scope="module")
def picture(gateway_cluster):
    """A gallery image of the session cluster (turin item 3) and a second one (milan item 5) as PIL images."""
    item, path = gateway_cluster.items["turin"][3]
    _, other_path = gateway_cluster.items["milan"][5]
    return item, Image.open(path).convert("RGB"), Image.open(other_path).convert("RGB")


def variants(picture) -> dict[str, tuple[bytes, bytes]]:
    """name -> (the variant's file, the plain RGB JPEG of the very picture the variant holds)."""
    _, upright, other = picture
    plain = encode(upright, "JPEG", quality=95)
    grey = upright.convert("L")
    return {
        "exif orientation 6": (rotated_with_exif(upright, 6), plain),
        "exif orientation 8": (rotated_with_exif(upright, 8), plain),
        "cmyk jpeg": (encode(upright.convert("CMYK"), "JPEG", quality=95), plain),
        "16-bit png": (sixteen_bit(grey), encode(grey.convert("RGB"), "JPEG", quality=95)),
        "palette png": (encode(upright.convert("P", palette=Image.Palette.ADAPTIVE, colors=256), "PNG"), plain),
        "rgba png with alpha": (with_alpha(upright), plain),
        "webp": (encode(upright, "WEBP", quality=90), plain),
        "animated gif": (animated_gif(upright, other), plain),
    }


VARIANTS = [
    "exif orientation 6",
    "exif orientation 8",
    "cmyk jpeg",
    "16-bit png",
    "palette png",
    "rgba png with alpha",
    "webp",
    "animated gif",
]


# -- what a test leaves on disk ------------------------------------------------------------------------------------
SKIPPED_DIRS = {".git", "__pycache__", ".pytest_cache", ".ruff_cache", ".hypothesis", "node_modules"}


def files_under(*roots: Path) -> set[Path]:
    found = set()
    for root in roots:
        for folder, dirs, names in os.walk(root):
            dirs[:] = [d for d in dirs if d not in SKIPPED_DIRS]
            found.update(Path(folder) / name for name in names)
    return found


@pytest.fixture(scope="module")
def disk_before(tmp_path_factory):
    """Before the hostile requests: every file under this run's pytest tree and the repository (nothing else
    writes there), the entries of the system temporary folder (shared with other processes, so only its names
    are compared), and /etc/passwd's modification time, which a traversal that wrote would change."""
    strict = (tmp_path_factory.getbasetemp(), ROOT)
    return strict, files_under(*strict), set(os.listdir(tempfile.gettempdir())), os.stat("/etc/passwd").st_mtime_ns


def written_by_a_gateway(path: Path) -> bool:
    """A saved prediction of some `gw` (one per database) or a SQLite gateway database (and its journal)."""
    if any(part.startswith("gateway-storage") for part in path.parts):
        return True
    return path.name.startswith("gateway.db") and any(part.startswith("sqlite") for part in path.parts)


def search(gw, user, files: list[tuple[str, bytes]], endpoint: str = "v1", field: str | None = None, **params):
    """POST the files (name, bytes) to the v1 search or the thesis endpoint."""
    field = field or ("files" if endpoint == "v1" else "file[]")
    parts = [(field, (name, data, "application/octet-stream")) for name, data in files]
    path = "/api/v1/search" if endpoint == "v1" else THESIS
    return gw.client.post(path, headers=user.headers, data={k: str(v) for k, v in params.items()}, files=parts)


def top1(response, endpoint: str) -> tuple:
    assert response.status_code == 200, response.text
    body = response.json()
    if endpoint == "v1":
        prediction = body["results"][0]["predictions"][0]
        return prediction["city"], prediction["pano_id"], prediction["cropped_index"]
    prediction = body[0]["predictions"][0]
    return prediction["city"], prediction["pano_id"], prediction["cropped_index"]


def assert_refused(response, status: int, field: str | None, *words: str) -> dict:
    assert response.status_code == status, response.text
    error = response.json()["error"]
    assert set(error) == {"code", "message", "field"}
    if field is not None:
        assert error["field"] == field, error
    for word in words:
        assert word in error["message"], error
    return error


@SQLITE_ONLY
# -- accepted formats -------------------------------------------------------------------------------------------
@pytest.mark.parametrize("endpoint", ["v1", "thesis"])
@pytest.mark.parametrize("variant", VARIANTS)
def test_every_supported_format_finds_what_the_plain_jpeg_finds(gw, picture, disk_before, variant, endpoint):
    item, upright, _ = picture
    data, reference = variants(picture)[variant]
    user = gw.user()
    expected = top1(search(gw, user, [("plain.jpg", reference)], endpoint, num_predictions=3), endpoint)
    if variant != "16-bit png":  # the grey picture is another picture; it must still match its own JPEG
        assert expected == ("turin", item["pano_id"], item["crop_index"])
    got = top1(search(gw, user, [(f"variant.{variant.split()[-1]}", data)], endpoint, num_predictions=3), endpoint)
    assert got == expected, variant


@pytest.mark.parametrize("orientation", [6, 8])
def test_exif_orientation_is_applied_before_the_search(picture, orientation):
    """The rotated copy decodes to the upright pixels (JPEG noise aside), not to the stored sideways ones."""
    _, upright, _ = picture
    decoded = decode_image(rotated_with_exif(upright, orientation)).pixels
    reference = np.asarray(upright, np.int16)
    assert decoded.shape == reference.shape
    assert np.abs(decoded.astype(np.int16) - reference).mean() < 6


# -- refused files ------------------------------------------------------------------------------------------------
def refused_files(picture) -> list[tuple[str, bytes, str]]:
    """(case, bytes, words the refusal says)."""
    _, upright, _ = picture
    small = encode(upright, "JPEG", quality=90)
    return [
        ("zero bytes", b"", "empty image file"),
        ("truncated jpeg", small[: len(small) // 2], "not a readable image"),
        ("png declaring 30000x30000", png_declaring(30_000, 30_000), "exceeds the limit"),
        ("jpeg declaring 30000x30000", jpeg_declaring(30_000, 30_000, small), "exceeds the limit"),
        ("text named .jpg", b"this is not an image, it is text\n" * 4, "not a readable image"),
        ("html named .jpg", b"<html><script>alert(1)</script></html>", "not a readable image"),
    ]


REFUSED_CASES = [
    "zero bytes",
    "truncated jpeg",
    "png declaring 30000x30000",
    "jpeg declaring 30000x30000",
    "text named .jpg",
    "html named .jpg",
]


@SQLITE_ONLY
@pytest.mark.parametrize("endpoint", ["v1", "thesis"])
@pytest.mark.parametrize("case", REFUSED_CASES)
def test_bad_files_are_refused_naming_the_file_and_the_problem(gw, picture, disk_before, case, endpoint):
    _, data, words = next(entry for entry in refused_files(picture) if entry[0] == case)
    user = gw.user()
    ok = encode(picture[1], "JPEG", quality=90)
    response = search(gw, user, [("fine.jpg", ok), ("bad.jpg", data)], endpoint)
    field = "files[1]" if endpoint == "v1" else "file[1]"
    assert_refused(response, 400, field, "bad.jpg", words)


@pytest.mark.parametrize("declared", ["png", "jpeg"])
def test_a_declared_30000_squared_image_is_refused_without_allocating_it(picture, declared):
    """30000×30000 RGB would be 2.7 GB; the refusal must come from the header, before any pixel is decoded."""
    small = encode(picture[1], "JPEG", quality=90)
    data = png_declaring(30_000, 30_000) if declared == "png" else jpeg_declaring(30_000, 30_000, small)
    tracemalloc.start()
    try:
        with pytest.raises(InputError, match="exceeds the limit of 1000000"):
            decode_image(data, max_pixels=1_000_000)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 5_000_000, f"{peak} bytes allocated while refusing a header"


@SQLITE_ONLY
def test_bodies_and_files_over_the_limits_are_refused(gw, disk_before):
    user = gw.user()
    settings = gw.settings
    big_file = b"\xff\xd8" + b"\x00" * settings.max_file_bytes
    assert_refused(search(gw, user, [("big.jpg", big_file)]), 413, "files[0]", "big.jpg", str(settings.max_file_bytes))
    assert_refused(search(gw, user, [("big.jpg", big_file)], "thesis"), 413, "file[0]", str(settings.max_file_bytes))
    body = b"\x00" * (settings.max_request_bytes + 1)
    for path in ("/api/v1/search", THESIS):
        response = gw.client.post(
            path, headers={**user.headers, "Content-Type": "multipart/form-data; boundary=x"}, content=body
        )
        assert_refused(response, 413, None, str(settings.max_request_bytes))


@SQLITE_ONLY
@pytest.mark.parametrize("endpoint", ["v1", "thesis"])
@pytest.mark.parametrize("extra", [1, 2, 20])
def test_too_many_files_are_refused_naming_the_files_field(gw, picture, disk_before, endpoint, extra):
    """One over the limit, and far over it (past the form parser's own file limit, which must say it the same way)."""
    user = gw.user()
    tiny = encode(picture[1].resize((16, 12)), "JPEG", quality=80)
    count = gw.settings.max_files_per_request + extra
    response = search(gw, user, [(f"q{i}.jpg", tiny) for i in range(count)], endpoint)
    assert_refused(response, 400, "files", str(gw.settings.max_files_per_request))


PARAMETER_CASES = [
    ({"num_preds_per_query": "ten"}, "num_preds_per_query", "not an integer"),
    ({"num_preds_per_query": "1.5"}, "num_preds_per_query", "not an integer"),
    ({"num_preds_per_query": "0"}, "num_preds_per_query", "allowed"),
    ({"num_preds_per_query": "9" * 400}, "num_preds_per_query", "allowed"),
    ({"num_predictions": "-3"}, "num_predictions", "allowed"),
    ({"num_preds_to_save": "-1"}, "num_preds_to_save", "allowed"),
    ({"precision": "6"}, "precision", "0 to 5"),
    ({"precision": "high"}, "precision", "not an integer"),
    ({"radius": "-5", "center_lat": "45.07", "center_lng": "7.68"}, "radius", "allowed"),
    ({"radius": "0", "center_lat": "45.07", "center_lng": "7.68"}, "radius", "allowed"),
    ({"radius": "nan", "center_lat": "45.07", "center_lng": "7.68"}, "radius", "allowed"),
    ({"radius": "inf", "center_lat": "45.07", "center_lng": "7.68"}, "radius", "allowed"),
    ({"radius": "far"}, "radius", "not a number"),
    ({"center_lat": "91", "center_lng": "7.68", "radius": "500"}, "center_lat", "-90 to 90"),
    ({"center_lat": "-90.0001", "center_lng": "7.68"}, "center_lat", "-90 to 90"),
    ({"center_lat": "nan", "center_lng": "7.68", "radius": "500"}, "center_lat", "-90 to 90"),
    ({"center_lat": "45", "center_lng": "inf", "radius": "500"}, "center_lng", "-180 to 180"),
    ({"center_lat": "45", "center_lng": "-Infinity"}, "center_lng", "-180 to 180"),
    ({"center_lng": "181"}, "center_lng", "-180 to 180"),
    ({"center_lat": "north"}, "center_lat", "not a number"),
    ({"rerank": "maybe"}, "rerank", "allowed: on, off"),
    ({"sequence": "maybe"}, "sequence", "allowed: true, false"),
    ({"sequence": "true", "sequence_length": "9" * 400}, "sequence_length", "allowed"),
    ({"sequence": "true", "sequence_length": "-1"}, "sequence_length", "allowed"),
    ({"sequence": "true", "sequence_length": "ten"}, "sequence_length", "not an integer"),
    ({"sequence": "true", "min_speed": "inf"}, "min_speed", "allowed"),
    ({"sequence": "true", "max_speed": "-1"}, "max_speed", "allowed"),
    ({"sequence": "true", "min_speed": "fast"}, "min_speed", "not a number"),
    ({"sequence": "true", "ranking": "voting"}, "ranking", "allowed: ranking=distance"),
    ({"sequence": "true", "pixels": "x" * 5000}, "pixels", "allowed: auto, on, off"),
    ({"sequence": "true", "pixel_weight": "nan"}, "pixel_weight", "allowed: more than 0 to 1"),
    ({"cities": "../../etc/passwd"}, "cities", "not a valid city name"),
    ({"cities": "turin,<script>"}, "cities", "not a valid city name"),
    ({"cities": "' OR 1=1 --"}, "cities", "not a valid city name"),
    ({"cities": "x" * 5000}, "cities", "not a valid city name"),
    ({"cities": "torino\u0301"}, "cities", "not a valid city name"),
]


@SQLITE_ONLY
@pytest.mark.parametrize("endpoint", ["v1", "thesis"])
@pytest.mark.parametrize("params, field, words", PARAMETER_CASES, ids=[str(case[0])[:60] for case in PARAMETER_CASES])
def test_bad_search_parameters_are_refused_naming_the_field(gw, picture, disk_before, endpoint, params, field, words):
    user = gw.user()
    ok = encode(picture[1], "JPEG", quality=90)
    assert_refused(search(gw, user, [("q.jpg", ok)], endpoint, **params), 400, field, words)


@SQLITE_ONLY
def test_bad_parameters_in_the_thesis_query_string_are_refused_too(gw, picture, disk_before):
    """The thesis's clients put everything in the query string (with '?' for '&'); the same rules apply there."""
    user = gw.user()
    ok = encode(picture[1], "JPEG", quality=90)
    files = [("file[]", ("q.jpg", ok, "image/jpeg"))]
    for query, field in [
        ("center_lat=95&center_lng=7&radius=50000", "center_lat"),
        ("center_lat=45?center_lng=nan?radius=5", "center_lng"),
        ("radius=-1&center_lat=45&center_lng=7", "radius"),
        ("num_predictions=10?uid=abc", "uid"),
        ("num_predictions=10?uid=-1", "uid"),
        ("num_predictions=10?uid=1%00", "uid"),
    ]:
        response = gw.client.post(f"{THESIS}?{query}", headers=user.headers, files=files)
        assert_refused(response, 400, field)
    other = gw.client.post(f"{THESIS}?uid={user.id + 1000}", headers=user.headers, files=files)
    assert_refused(other, 403, "uid")


@SQLITE_ONLY
def test_async_must_be_a_yes_or_no(gw, picture, disk_before):
    user = gw.user()
    ok = encode(picture[1], "JPEG", quality=90)
    assert_refused(search(gw, user, [("q.jpg", ok)], **{"async": "<script>"}), 400, "async", "allowed: true, false")


@SQLITE_ONLY
def test_an_unexpected_file_field_is_refused_by_name(gw, picture, disk_before):
    user = gw.user()
    ok = encode(picture[1], "JPEG", quality=90)
    for field in ["../../etc/passwd", "files[0]'; --", "<script>"]:
        response = search(gw, user, [("q.jpg", ok)], field=field)
        assert_refused(response, 400, field, "unexpected file field")


# -- names ---------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("endpoint", ["v1", "thesis"])
def test_hostile_upload_names_are_searched_and_saved_only_under_storage(gw, picture, disk_before, endpoint):
    item, upright, _ = picture
    user = gw.user()
    data = encode(upright, "JPEG", quality=95)
    storage = Path(gw.settings.storage_dir).resolve()
    for name in [*HOSTILE_NAMES, "y" * 1000]:
        filename = name if name.lower().endswith(".jpg") else name + ".jpg"
        response = search(gw, user, [(filename, data)], endpoint, num_preds_per_query=2, num_preds_to_save=1)
        if len(filename) > 4096:  # past python-multipart's 4 KiB part header line: the form is unreadable
            assert_refused(response, 400, "form", "file name longer than 4 KiB")
            continue
        assert top1(response, endpoint) == ("turin", item["pano_id"], item["crop_index"]), name
        body = response.json()
        url = body["results"][0]["query"]["url"] if endpoint == "v1" else body[0]["query"]["url"]
        assert url.startswith("predictions/")
        saved = (storage / url).resolve()
        assert saved.is_file() and saved.is_relative_to(storage / "predictions"), (name, url)
        assert saved.read_bytes() == data
        # saved by position only: nothing of the uploaded name reaches the path
        assert re.fullmatch(r"q\d+\.(jpg|jpeg|png|webp|gif)", saved.name) and "/" not in url.split("/", 2)[2], url
        # The owner gets it back at that URL; what it is named cannot leave the folder either.
        assert gw.client.get("/" + url, headers=user.headers).content == data


@pytest.mark.parametrize("name", HOSTILE_NAMES)
def test_hostile_names_in_saved_prediction_paths_and_gallery_routes_are_404_or_400(gw, disk_before, name):
    user = gw.user()
    quoted = quote(name, safe="")
    for path in (
        f"/predictions/{quoted}/{quoted}",
        f"/predictions/{user.id}_2024-03-01_12-00-00/{quoted}",
        f"/api/v1/gallery/{quoted}/items/image?key=x",
        f"/api/v1/gallery/turin/items/image?key={quoted}",
        f"/api/v1/gallery/turin/items/thumbnail?key={quoted}",
        f"/api/v1/search/jobs/{quoted}",
    ):
        response = gw.client.get(path, headers=user.headers)
        assert response.status_code in (400, 404, 422), (path, response.status_code, response.text)
        assert set(response.json()["error"]) == {"code", "message", "field"}
    points = gw.client.get(
        "/api/v1/gallery/points",
        params={"min_lat": 40, "min_lng": 5, "max_lat": 50, "max_lng": 15, "cities": name},
        headers=user.headers,
    )
    assert_refused(points, 400, "city")


@pytest.mark.parametrize("name", HOSTILE_NAMES)
def test_hostile_usernames_never_log_in_nor_fail_the_server(gw, disk_before, name):
    response = gw.client.post("/api/v1/auth/login", json={"username": name, "password": "correct horse battery"})
    assert response.status_code in (400, 401, 422), response.text
    assert set(response.json()["error"]) == {"code", "message", "field"}
    form = gw.client.post("/api/v1/auth/login", data={"username": name, "password": "x"})
    assert form.status_code in (400, 401, 422), form.text
    admin = gw.user("admin")
    created = gw.client.post(
        "/api/v1/admin/users", headers=admin.headers, json={"username": name, "password": "correct horse battery"}
    )
    assert_refused(created, created.status_code, "username")
    assert 400 <= created.status_code < 500


@pytest.mark.parametrize("name", HOSTILE_NAMES)
def test_hostile_key_names_are_stored_verbatim_or_refused_naming_the_field(gw, disk_before, name):
    user = gw.user()
    response = gw.client.post("/api/v1/me/keys", headers=user.headers, json={"name": name})
    if response.status_code == 201:
        assert response.json()["name"] == name
        listed = gw.client.get("/api/v1/me/keys", headers=user.headers).json()
        assert name in [key["name"] for key in listed["keys"]]
    else:
        assert_refused(response, 422, "name")
        assert len(name) > 100 or any(ord(c) < 32 for c in name), name


def test_no_file_was_written_outside_the_storage_directory(gw, disk_before):
    """Runs last in this module (for each database): everything new on disk is a gateway's saved predictions or
    its SQLite database; nothing landed where a traversal would put it."""
    strict, before, tmp_entries, passwd_mtime = disk_before
    unexpected = sorted(str(path) for path in files_under(*strict) - before if not written_by_a_gateway(path))
    assert not unexpected, unexpected[:20]
    markers = ("passwd", "win.ini", "script", "OR 1=1", "DROP TABLE", "東京")
    new_in_tmp = set(os.listdir(tempfile.gettempdir())) - tmp_entries
    assert not [name for name in new_in_tmp if any(marker in name for marker in markers)]
    assert os.stat("/etc/passwd").st_mtime_ns == passwd_mtime
    saved = [path for path in (Path(gw.settings.storage_dir) / "predictions").rglob("*") if path.is_file()]
    assert saved, "the hostile-name test saved nothing here: this check would prove nothing"
    assert all(path.resolve().is_relative_to(Path(gw.settings.storage_dir).resolve()) for path in saved)
