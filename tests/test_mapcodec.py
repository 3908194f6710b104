"""Residual map codecs: lossless ones round-trip exactly, JPEG within a stated error."""

from __future__ import annotations

import numpy as np
import pytest

from protocol.errors import InvalidField
from protocol.mapcodec import CODECS, JpegCodec, PngCodec, codec


@pytest.mark.parametrize("name", ["raw", "png"])
def test_lossless_codecs_round_trip_depth_and_colour(name: str) -> None:
    rng = np.random.default_rng(0)
    depth = rng.integers(-32768, 32767, (37, 53), dtype=np.int16)
    color = rng.integers(0, 256, (37, 53, 3), dtype=np.uint8)
    c = CODECS[name]
    np.testing.assert_array_equal(c.decode(c.encode(depth), depth.shape, "<i2"), depth)
    np.testing.assert_array_equal(c.decode(c.encode(color), color.shape, "|u1"), color)


def test_jpeg_colour_error_is_bounded_and_smaller_than_png() -> None:
    """A smooth colour change plus sensor noise, as real colour residuals are."""
    rng = np.random.default_rng(1)
    y, x = np.mgrid[0:96, 0:128]
    smooth = np.stack([20 * np.sin(x / 7.0), 15 * np.cos(y / 5.0), 0 * x], -1)
    color = np.clip(128 + smooth + rng.normal(0, 3, (96, 128, 3)), 0, 255).astype(np.uint8)
    j = JpegCodec(quality=90)
    data = j.encode(color)
    back = j.decode(data, color.shape, "|u1")
    assert np.abs(back.astype(int) - color.astype(int)).mean() <= 3.0
    assert len(data) < len(PngCodec().encode(color))


def test_bad_data_and_unknown_codec_raise_invalid_field() -> None:
    with pytest.raises(InvalidField, match="does not decode"):
        PngCodec().decode(b"not a png", (4, 4), "<i2")
    with pytest.raises(InvalidField, match="packet says"):
        PngCodec().decode(PngCodec().encode(np.zeros((4, 5), np.int16)), (5, 4), "<i2")
    with pytest.raises(InvalidField, match="unknown"):
        codec("webp2077")
    with pytest.raises(InvalidField, match="uint8"):
        JpegCodec().encode(np.zeros((4, 4), np.int16))


_CORRUPT_MAPS = r"""
import numpy as np
from protocol.errors import InvalidField
from protocol.mapcodec import JpegCodec, PngCodec

rng = np.random.default_rng(7)
color = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
depth = rng.integers(-300, 300, (48, 64), dtype=np.int16)
j, p = JpegCodec(), PngCodec()
jpg, png = j.encode(color), p.encode(depth)
flipped = bytearray(jpg)
for k in rng.integers(len(jpg) // 2, len(jpg) - 2, 6):
    flipped[k] ^= 0xFF
cases = [
    (j, jpg[: len(jpg) // 2], color.shape, "|u1"),          # truncated JPEG
    (j, jpg[:-200] + b"\xff\xd9", color.shape, "|u1"),      # "extraneous bytes before marker"
    (j, bytes(flipped), color.shape, "|u1"),                # flipped entropy-coded bytes
    (p, png[: len(png) // 2], depth.shape, "<i2"),          # "PNG input buffer is incomplete"
    (p, png[:40] + b"\xff" * 20 + png[60:], depth.shape, "<i2"),  # a broken chunk
]
rejected = 0
for c, data, shape, dtype in cases:
    try:
        c.decode(data, shape, dtype)
    except InvalidField:
        rejected += 1
# The good maps still decode, and print nothing either.
assert j.decode(jpg, color.shape, "|u1").shape == color.shape
assert (p.decode(png, depth.shape, "<i2") == depth).all()
print(rejected)
"""


def test_corrupt_maps_are_invalid_and_print_nothing_to_stderr() -> None:
    """libpng and libjpeg write their complaints to fd 2 themselves (OpenCV's log level does not
    reach them); a fresh process decoding corrupt maps must leave stderr empty."""
    import subprocess
    import sys
    from pathlib import Path

    r = subprocess.run(
        [sys.executable, "-c", _CORRUPT_MAPS],
        cwd=Path(__file__).resolve().parents[1],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    assert r.stderr == ""
    assert r.stdout.strip() == "5"
