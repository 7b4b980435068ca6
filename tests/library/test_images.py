import io

import numpy as np
import pytest
from PIL import Image

from vpr.errors import InputError
from vpr.images import decode_image, resize_long_side, target_size


def encode(image: Image.Image, fmt: str, **kwargs) -> bytes:
    buffer = io.BytesIO()
    image.save(buffer, format=fmt, **kwargs)
    return buffer.getvalue()


def test_exif_orientation_is_applied():
    pixels = np.zeros((20, 40, 3), np.uint8)
    pixels[:, :20] = 255  # left half white
    image = Image.fromarray(pixels)
    exif = image.getexif()
    exif[0x0112] = 6  # rotate 90° clockwise to display
    decoded = decode_image(encode(image, "JPEG", exif=exif)).pixels
    assert decoded.shape == (40, 20, 3)
    assert decoded[:20].mean() > 200 and decoded[20:].mean() < 50  # left half became the top half


@pytest.mark.parametrize("mode", ["CMYK", "P", "LA", "RGBA", "I;16", "L"])
def test_colour_modes_become_rgb(mode):
    rgb = Image.fromarray(np.random.default_rng(0).integers(0, 255, (16, 24, 3), dtype=np.uint8))
    if mode == "I;16":
        image = Image.fromarray((np.arange(16 * 24).reshape(16, 24) * 170).astype(np.uint16))
    else:
        image = rgb.convert(mode)
    fmt = "JPEG" if mode == "CMYK" else ("TIFF" if mode == "I;16" else "PNG")
    decoded = decode_image(encode(image, fmt)).pixels
    assert decoded.shape == (16, 24, 3) and decoded.dtype == np.uint8
    if mode == "I;16":
        assert decoded.max() > 200  # scaled from 16 bits, not clipped or crushed


def test_transparent_pixels_composite_on_white():
    image = Image.new("RGBA", (8, 8), (0, 0, 0, 0))
    assert decode_image(encode(image, "PNG")).pixels.min() == 255


def test_webp_decodes():
    image = Image.new("RGB", (30, 10), (10, 200, 30))
    assert decode_image(encode(image, "WEBP", lossless=True)).pixels[0, 0].tolist() == [10, 200, 30]


def test_pixel_limit_refuses_bombs():
    data = encode(Image.new("RGB", (2000, 2000)), "PNG")
    with pytest.raises(InputError, match="exceeds the limit"):
        decode_image(data, source="bomb.png", max_pixels=1_000_000)


def test_unreadable_and_disallowed_images_name_the_source(tmp_path):
    bad = tmp_path / "broken.jpg"
    bad.write_bytes(b"not an image at all")
    with pytest.raises(InputError, match="broken.jpg.*not a readable image"):
        decode_image(bad)
    with pytest.raises(InputError, match="format GIF is not allowed"):
        decode_image(encode(Image.new("P", (4, 4)), "GIF"), allowed_formats=("JPEG",))
    with pytest.raises(InputError, match="cannot read image"):
        decode_image(tmp_path / "missing.jpg")
    with pytest.raises(InputError, match="empty"):
        decode_image(b"")


def test_exif_gps_is_read():
    image = Image.new("RGB", (8, 8))
    exif = image.getexif()
    gps = {1: "N", 2: (45.0, 4.0, 12.0), 3: "E", 4: (7.0, 41.0, 24.0)}
    exif[0x8825] = gps
    decoded = decode_image(encode(image, "JPEG", exif=exif))
    assert decoded.exif_gps == pytest.approx((45.07, 7.69), abs=1e-4)
    assert decode_image(encode(Image.new("RGB", (8, 8)), "JPEG")).exif_gps is None


@pytest.mark.parametrize(
    "size, expected",
    [((960, 540), (320, 180)), ((512, 512), (320, 320)), ((640, 480), (320, 240)), ((480, 640), (240, 320))],
)
def test_long_side_policy_keeps_aspect(size, expected):
    assert target_size(*size) == expected
    assert resize_long_side(np.zeros((size[1], size[0], 3), np.uint8)).shape[:2] == (expected[1], expected[0])


def test_a_png_whose_chunk_lengths_lie_is_an_input_error():
    """Pillow says SyntaxError ("broken PNG file") for it; hypothesis found one in CI."""
    import struct

    buffer = io.BytesIO()
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (16, 24, 3), dtype=np.uint8)).save(buffer, "PNG")
    data = bytearray(buffer.getvalue())
    at = data.index(b"IDAT") - 4
    data[at : at + 4] = struct.pack(">I", struct.unpack(">I", data[at : at + 4])[0] // 2)
    with pytest.raises(InputError, match="not a readable image.*broken PNG"):
        decode_image(bytes(data), source="lying.png")


def test_small_frames_are_enlarged_bicubic_and_large_ones_shrunk_bilinear():
    """The input policy: a tiny frame's upscale is bicubic (sharper edges than bilinear, which
    bench/bench_small_frames.py measured to help), a large image's downscale stays bilinear."""
    from PIL import Image

    board = (np.indices((8, 16)).sum(0) % 2 * 255).astype(np.uint8)
    tiny = np.repeat(board[..., None], 3, axis=2)
    big = resize_long_side(tiny, 128)
    assert big.shape == (64, 128, 3)
    bilinear = np.asarray(Image.fromarray(tiny).resize((128, 64), Image.Resampling.BILINEAR))
    edges = lambda image: np.abs(np.diff(image[..., 0].astype(np.int32), axis=1)).sum()  # noqa: E731
    assert edges(big) > 1.05 * edges(bilinear)
    photo = np.random.default_rng(0).integers(0, 256, (360, 640, 3), dtype=np.uint8)
    shrunk = resize_long_side(photo, 320)
    expected = np.asarray(Image.fromarray(photo).resize((320, 180), Image.Resampling.BILINEAR, reducing_gap=2.0))
    assert np.array_equal(shrunk, expected)
