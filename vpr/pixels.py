"""Raw-pixel differences for tiny frames (SeqSLAM's image difference), beside the CNN descriptors.

On frames of a few dozen pixels a CNN descriptor carries little (a 64×32 railway benchmark: single-image
R@20 0.22), while SeqSLAM's plain pixel differences, after patch normalisation, still line up along a
drive. So a gallery item whose image is tiny keeps a thumbnail (the item column `thumb`): the image in
grey, resized to THUMB_WIDTH × THUMB_HEIGHT, each PATCH × PATCH patch standardised (zero mean, unit
deviation) and stored as uint8 (128 + Z_SCALE · z, clipped): THUMB_BYTES = 2,048 bytes an item.

A sequence search whose frames are tiny (the rule `tiny_frames`: every frame's long side at most
TINY_LONG_SIDE) then builds its difference matrix from the sum of absolute differences between the
frame's and each place's thumbnail (a place: the minimum over its crops), mixed with the descriptor
distances by `PIXEL_WEIGHT` after each is standardised along its row (vpr.sequence_gallery).
"""

from __future__ import annotations

import io

import cv2
import numpy as np
from PIL import Image

from vpr.errors import InputError
from vpr.images import decode_image
from vpr.sequence import contrast_enhance

THUMB_WIDTH, THUMB_HEIGHT = 64, 32  # the railway benchmark's frame size; 2 KB of uint8
THUMB_BYTES = THUMB_WIDTH * THUMB_HEIGHT
# A frame is tiny, and gets pixel differences under `pixels="auto"`, when its long side is at most this:
# the input policy upscales such frames 2.5-8× to 320 px, where the descriptor has little left to see.
TINY_LONG_SIDE = 128
# Patch normalisation (SeqSLAM): each PATCH × PATCH block standardised on its own, so a lit and a dark
# frame of one place compare by their local structure. Chosen on Gardens Point shrunk to 64×32 and
# 64×36 (bench/bench_sequence_pixels.py, all three pairs at 1×, mixed at weight 0.25 with ±4 px): mean
# R@1 at L = 10 0.957 at patch 4, 0.924 at 8, 0.926 at 16; the README's Sequence search paragraph has more.
PATCH = 4
# Horizontal offsets (pixels of the thumbnail) tried per comparison, the least difference kept: the same
# sweep gave 0.957 at ±4 against 0.936 without (day_left's camera stands a metre to the side).
SHIFT = 4
Z_SCALE = 40.0  # uint8 steps per standard deviation: ±3.2 σ fit in 0..255
PIXEL_MODES = ("auto", "on", "off")


def thumbnail(image, patch: int = PATCH) -> np.ndarray:
    """An image (PIL image, or an H×W or H×W×C uint8 array) → its patch-normalised grey thumbnail,
    (THUMB_HEIGHT, THUMB_WIDTH) uint8."""
    if isinstance(image, np.ndarray):
        image = Image.fromarray(np.ascontiguousarray(image))
    grey = image.convert("L").resize((THUMB_WIDTH, THUMB_HEIGHT), Image.BILINEAR)
    return patch_normalise(np.asarray(grey, np.float32), patch)


def patch_normalise(grey: np.ndarray, patch: int = PATCH) -> np.ndarray:
    """(H, W) grey values → uint8 of the same shape, each patch standardised on its own (edge patches
    are the remainders). A flat patch (no deviation) becomes mid-grey: it carries no structure."""
    out = np.empty(grey.shape, np.float32)
    for y in range(0, grey.shape[0], patch):
        for x in range(0, grey.shape[1], patch):
            block = grey[y : y + patch, x : x + patch]
            std = block.std()
            out[y : y + patch, x : x + patch] = (block - block.mean()) / std if std > 1e-6 else 0.0
    return np.clip(np.rint(128.0 + Z_SCALE * out), 0, 255).astype(np.uint8)


def _tiny_pixels(data: bytes | str, source: str) -> np.ndarray | None:
    """A tiny image's pixels through the product's one decoder (vpr.images: EXIF, CMYK, 16-bit and alpha
    as every tier sees them), or None for a bigger one: the header alone decides (PIL opens lazily), so
    a big image is never decoded here."""
    with Image.open(io.BytesIO(data) if isinstance(data, bytes) else data) as image:
        if max(image.size) > TINY_LONG_SIDE:
            return None
    return decode_image(data, source=source).pixels


def file_thumbnail(path: str) -> bytes | None:
    """The stored thumbnail of a gallery image, or None when the image is not tiny (its long side above
    TINY_LONG_SIDE): only tiny galleries pay the 2 KB an item."""
    pixels = _tiny_pixels(path, path)
    return None if pixels is None else thumbnail(pixels).tobytes()


def file_thumbnails(paths) -> list[bytes | None]:
    return [file_thumbnail(path) for path in paths]


def tiny_frames(sizes) -> bool:
    """The `pixels="auto"` rule: every frame's long side (sizes as (height, width) or (width, height))
    is at most TINY_LONG_SIDE."""
    sizes = list(sizes)
    return bool(sizes) and all(max(size) <= TINY_LONG_SIDE for size in sizes)


def thumbs_from_bytes(values) -> np.ndarray | None:
    """Stored thumbnails (bytes, None where an item has none) → (n, THUMB_BYTES) uint8, or None when any
    item lacks one (a gallery is compared by pixels only when every item can be)."""
    values = list(values)
    if not values or any(v is None for v in values):
        return None
    joined = np.frombuffer(b"".join(values), np.uint8)
    if joined.size != len(values) * THUMB_BYTES:
        raise InputError(f"a thumbnail is not {THUMB_BYTES} bytes", field="thumb")
    return joined.reshape(len(values), THUMB_BYTES)


def pixel_differences(queries: np.ndarray, gallery: np.ndarray, shift: int = SHIFT) -> np.ndarray:
    """(frames, THUMB_BYTES) × (items, THUMB_BYTES) uint8 → (frames, items) float32: the mean absolute
    difference per pixel (SeqSLAM's sum of absolute differences over the pixel count), the least over
    horizontal offsets of up to `shift` pixels (over the columns the two images share): a camera a little
    to one side sees the same scene shifted."""
    q = np.asarray(queries, np.uint8).reshape(len(queries), THUMB_HEIGHT, THUMB_WIDTH)
    g = np.asarray(gallery, np.uint8).reshape(len(gallery), THUMB_HEIGHT, THUMB_WIDTH)
    out = np.full((len(q), len(g)), np.inf, np.float32)
    if not len(q) or not len(g):
        return out
    for dx in range(-shift, shift + 1):
        # OpenCV's absdiff and row sums on contiguous uint8 (exact integer sums): 20-40 ms a frame against
        # 5,000 thumbnails here, numpy's int16 path 231. The gallery's shifted window is copied once per
        # offset, the frame's row tiled (cv2.repeat) once per frame and offset.
        window = np.ascontiguousarray(g[:, :, max(-dx, 0) : THUMB_WIDTH + min(-dx, 0)]).reshape(len(g), -1)
        for i, frame in enumerate(q):
            row = np.ascontiguousarray(frame[:, max(dx, 0) : THUMB_WIDTH + min(dx, 0)]).reshape(1, -1)
            sums = cv2.reduce(cv2.absdiff(window, cv2.repeat(row, len(g), 1)), 1, cv2.REDUCE_SUM, dtype=cv2.CV_32S)
            np.minimum(out[i], sums[:, 0] / np.float32(window.shape[1]), out=out[i])
    return out


def query_thumbnails(frames, mode: str) -> np.ndarray | None:
    """The frames' (decoded H×W×C arrays) thumbnails when the search should try pixels: always under
    "on", under "auto" when every frame is tiny (tiny_frames), never under "off"."""
    if mode == "off" or (mode == "auto" and not tiny_frames(frame.shape[:2] for frame in frames)):
        return None
    return np.stack([thumbnail(frame).ravel() for frame in frames])


def upload_thumbnails(datas: list[bytes], mode: str) -> np.ndarray | None:
    """query_thumbnails for encoded images (the gateway's uploads, already checked by the embedders):
    under "auto" the headers decide before anything is decoded."""
    if mode == "off":
        return None
    if mode == "on":
        return np.stack([thumbnail(decode_image(data, source="upload").pixels).ravel() for data in datas])
    frames = [_tiny_pixels(data, "upload") for data in datas]
    if any(frame is None for frame in frames):
        return None
    return np.stack([thumbnail(frame).ravel() for frame in frames])


def check_pixels(mode) -> str:
    if mode not in PIXEL_MODES:
        raise InputError(f"{mode!r} is not allowed; pixels is one of {', '.join(PIXEL_MODES)}", field="pixels")
    return mode


def mix_differences(descriptor: np.ndarray | None, pixel: np.ndarray, weight: float) -> np.ndarray:
    """The difference matrix of a tiny-frame sequence search: each of the descriptor and the pixel
    differences standardised along its rows (so neither's units dominate), then (1 − weight) · the
    descriptor's + weight · the pixels'. weight 1 (or no descriptor matrix) is pixels alone."""
    pixel_z = contrast_enhance(pixel, None)
    if descriptor is None or weight >= 1.0:
        return pixel_z
    return (1.0 - weight) * contrast_enhance(descriptor, None) + weight * pixel_z
