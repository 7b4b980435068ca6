"""The one image-decoding function and the one input-size policy of the product.

Every tier (CLI, embedder, gateway) decodes through `decode_image`, so the safety limits
(pixel count against decompression bombs, allowed formats) and the colour handling
(EXIF orientation, CMYK, 16-bit, palette, alpha) are the same everywhere.
"""

from __future__ import annotations

import io
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image, ImageOps, UnidentifiedImageError

from vpr.errors import InputError

ALLOWED_FORMATS = ("JPEG", "PNG", "WEBP", "BMP", "TIFF", "GIF")
DEFAULT_MAX_PIXELS = 40_000_000  # a 12k×3k panorama fits; a decompression bomb does not
DEFAULT_LONG_SIDE = 320


@dataclass(frozen=True)
class DecodedImage:
    """RGB pixels (H×W×3 uint8) plus what the file said about where it was taken."""

    pixels: np.ndarray
    source: str
    exif_gps: tuple[float, float] | None = None


def decode_image(
    data: bytes | str | Path,
    *,
    source: str | None = None,
    max_pixels: int = DEFAULT_MAX_PIXELS,
    allowed_formats: tuple[str, ...] = ALLOWED_FORMATS,
) -> DecodedImage:
    """Decode bytes or a file into upright 8-bit RGB, refusing anything unsafe or unknown."""
    if isinstance(data, (str, Path)):
        source = source or str(data)
        try:
            data = Path(data).read_bytes()
        except OSError as error:
            raise InputError(f"cannot read image: {error.strerror}", source=source) from None
    source = source or "<bytes>"
    if not data:
        raise InputError("empty image file", source=source)
    try:
        with warnings.catch_warnings():
            # PIL warns before its own bomb error; we enforce our own limit below instead.
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            image = Image.open(io.BytesIO(data))
            if image.format not in allowed_formats:
                raise InputError(
                    f"format {image.format} is not allowed; allowed: {', '.join(allowed_formats)}", source=source
                )
            width, height = image.size
            if width * height > max_pixels:
                raise InputError(
                    f"{width}×{height} = {width * height} pixels exceeds the limit of {max_pixels}", source=source
                )
            exif_gps = _exif_gps(image)
            image = ImageOps.exif_transpose(image)
            pixels = _to_rgb(image)
    except InputError:
        raise
    except UnidentifiedImageError:
        raise InputError("not a readable image (unknown or corrupt format)", source=source) from None
    except Image.DecompressionBombError as error:
        # Pillow's own bomb check, at twice its MAX_IMAGE_PIXELS, can fire inside Image.open, before our limit
        # above is asked; it too reads only the header, so nothing was allocated. Said in our words.
        raise InputError(f"the image exceeds the limit of {max_pixels} pixels ({error})", source=source) from None
    except (OSError, ValueError, SyntaxError, EOFError) as error:
        # Pillow's plugins raise SyntaxError for a broken chunk (PNG) and EOFError for a cut-off frame
        raise InputError(f"not a readable image ({error})", source=source) from None
    return DecodedImage(pixels=pixels, source=source, exif_gps=exif_gps)


def _to_rgb(image: Image.Image) -> np.ndarray:
    if image.mode in ("I;16", "I;16B", "I;16L", "I"):
        # 16-bit greyscale: scale the full range to 8 bits rather than clipping at 255.
        array = np.asarray(image, dtype=np.float64)
        scale = 65535.0 if array.max() > 255 else 255.0
        grey = np.clip(array / scale * 255.0 + 0.5, 0, 255).astype(np.uint8)
        return np.repeat(grey[..., None], 3, axis=2)
    if image.mode in ("RGBA", "LA", "PA") or (image.mode == "P" and "transparency" in image.info):
        # Composite transparency onto white, so transparent areas don't turn black.
        rgba = image.convert("RGBA")
        background = Image.new("RGBA", rgba.size, (255, 255, 255, 255))
        image = Image.alpha_composite(background, rgba)
    return np.asarray(image.convert("RGB"), dtype=np.uint8).copy()


def _exif_gps(image: Image.Image) -> tuple[float, float] | None:
    """Latitude/longitude from EXIF, or None. Only echoed back; never used to search unless asked."""
    try:
        gps = image.getexif().get_ifd(0x8825)
    except Exception:  # malformed EXIF must never make a valid image unreadable
        return None
    if not gps or 2 not in gps or 4 not in gps:
        return None
    try:

        def degrees(value) -> float:
            d, m, s = (float(x) for x in value)
            return d + m / 60.0 + s / 3600.0

        lat = degrees(gps[2]) * (-1 if str(gps.get(1, "N")).upper().startswith("S") else 1)
        lng = degrees(gps[4]) * (-1 if str(gps.get(3, "E")).upper().startswith("W") else 1)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    if abs(lat) > 90 or abs(lng) > 180:
        return None
    return round(lat, 7), round(lng, 7)


def target_size(width: int, height: int, long_side: int = DEFAULT_LONG_SIDE) -> tuple[int, int]:
    """(width, height) with the long side at `long_side`, keeping the aspect ratio; never squash."""
    scale = long_side / max(width, height)
    return max(1, round(width * scale)), max(1, round(height * scale))


def resize_long_side(pixels: np.ndarray, long_side: int = DEFAULT_LONG_SIDE) -> np.ndarray:
    """Resize H×W×3 uint8 so the long side is `long_side` (960×540 → 320×180, 512² → 320²).

    Shrinking is bilinear; enlarging a small frame is bicubic, which bench/bench_small_frames.py chose on
    Gardens Point queries shrunk to 64-160 px (a sharper upscale keeps more of a tiny frame's edges)."""
    height, width = pixels.shape[:2]
    size = target_size(width, height, long_side)
    if size == (width, height):
        return pixels
    if size[0] > width:
        return np.asarray(Image.fromarray(pixels).resize(size, Image.Resampling.BICUBIC))
    return np.asarray(Image.fromarray(pixels).resize(size, Image.Resampling.BILINEAR, reducing_gap=2.0))
