"""Image codecs for residual maps, behind one interface (paper Sec. 5.2: PNG for depth, JPEG for colour).

A codec turns a (H, W) or (H, W, 3) integer grid into bytes and back. Depth residuals are int16
(shifted to uint16 for PNG, which is lossless); colour residuals are uint8 (JPEG, lossy, with a
quality). New codecs register in `CODECS` under a short name; the name travels in
`ResidualMap.codec`, so a decoder knows how to read each map.

A corrupt map is one `InvalidField`, and never a line on stderr: OpenCV's own log is silenced once
here, and libpng and libjpeg, which print their complaints to file descriptor 2 themselves (OpenCV's
log level does not reach them), decode with that descriptor pointed at a scratch file; a complaint
there makes the map invalid even when the library returned an image (libjpeg's "Corrupt JPEG data"
is a warning).
"""

from __future__ import annotations

import os
import threading
import zlib
from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np
import numpy.typing as npt

from .errors import InvalidField

Grid = npt.NDArray[np.integer]

cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)

_FD2_LOCK = threading.Lock()
_scratch: list[int] = []  # the scratch file's descriptor, opened on first use


def _imdecode(data: bytes, flags: int, what: str) -> npt.NDArray[np.uint8]:
    """`cv2.imdecode` with whatever the image library prints to fd 2 caught: InvalidField if it
    returned nothing or complained. While it runs, the process's other threads' stderr goes to the
    scratch file too (and would make this map invalid): the services log from their main thread,
    which is this one."""
    buf = np.frombuffer(data, np.uint8)
    with _FD2_LOCK:
        if not _scratch:
            _scratch.append(os.memfd_create("skelcomp-imdecode", os.MFD_CLOEXEC))
        scratch = _scratch[0]
        saved = os.dup(2)
        try:
            os.dup2(scratch, 2)
            img = cv2.imdecode(buf, flags)
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        said = b""
        if os.fstat(scratch).st_size:
            said = os.pread(scratch, 200, 0)
            os.ftruncate(scratch, 0)
            os.lseek(scratch, 0, os.SEEK_SET)
    if img is None or said:
        detail = said.decode("utf-8", "replace").strip().splitlines()
        raise InvalidField(f"{what} map does not decode" + (f" ({detail[0]})" if detail else ""))
    return np.asarray(img)


class MapCodec(Protocol):
    @property
    def name(self) -> str: ...

    def encode(self, grid: Grid) -> bytes: ...

    def decode(self, data: bytes, shape: tuple[int, ...], dtype: str) -> Grid: ...


def _check_shape(out: npt.NDArray[np.generic], shape: tuple[int, ...], name: str) -> None:
    if out.shape != shape:
        raise InvalidField(f"{name} map decodes to {out.shape}, the packet says {shape}")


@dataclass(frozen=True)
class RawCodec:
    """Little-endian bytes as they are: the reference, and the lossless baseline."""

    name: str = "raw"

    def encode(self, grid: Grid) -> bytes:
        return np.ascontiguousarray(grid, dtype=grid.dtype.newbyteorder("<")).tobytes()

    def decode(self, data: bytes, shape: tuple[int, ...], dtype: str) -> Grid:
        dt = np.dtype(dtype)
        if len(data) != int(np.prod(shape)) * dt.itemsize:
            raise InvalidField(f"raw map holds {len(data)} bytes, {shape} of {dtype} needs more or less")
        out: Grid = np.frombuffer(data, dtype=dt).reshape(shape).copy()
        return out


@dataclass(frozen=True)
class PngCodec:
    """Lossless PNG; int16 grids are offset by 32768 into uint16 (16-bit greyscale PNG)."""

    name: str = "png"
    level: int = 3  # zlib effort: 3 is near the best size at a fraction of level 9's time

    def encode(self, grid: Grid) -> bytes:
        img = grid
        if grid.dtype == np.int16:
            img = (grid.astype(np.int32) + 32768).astype(np.uint16)
        if img.ndim == 3:
            img = img[..., ::-1]  # OpenCV writes BGR
        ok, buf = cv2.imencode(".png", np.ascontiguousarray(img), [cv2.IMWRITE_PNG_COMPRESSION, self.level])
        if not ok:
            raise InvalidField(f"PNG cannot encode a {grid.dtype} grid of shape {grid.shape}")
        return bytes(buf.tobytes())

    def decode(self, data: bytes, shape: tuple[int, ...], dtype: str) -> Grid:
        img = _imdecode(data, cv2.IMREAD_UNCHANGED, "PNG")
        if img.ndim == 3:
            img = img[..., ::-1]
        out: Grid = (
            (img.astype(np.int32) - 32768).astype(np.int16) if dtype == "<i2" else img.astype(np.dtype(dtype))
        )
        _check_shape(out, shape, "PNG")
        return np.ascontiguousarray(out)


@dataclass(frozen=True)
class JpegCodec:
    """Lossy JPEG of uint8 grids (colour residuals, offset by 128)."""

    name: str = "jpeg"
    quality: int = 90
    full_chroma: bool = False  # 4:4:4 instead of OpenCV's default 4:2:0 chroma subsampling

    def encode(self, grid: Grid) -> bytes:
        if grid.dtype != np.uint8:
            raise InvalidField(f"JPEG takes uint8 grids, got {grid.dtype}")
        # OpenCV writes BGR; cvtColor makes the swapped copy in half the time of a flipped view's.
        img = cv2.cvtColor(np.ascontiguousarray(grid), cv2.COLOR_RGB2BGR) if grid.ndim == 3 else grid
        params = [cv2.IMWRITE_JPEG_QUALITY, self.quality]
        if self.full_chroma:
            params += [cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444]
        ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(img), params)
        if not ok:
            raise InvalidField(f"JPEG cannot encode a grid of shape {grid.shape}")
        return bytes(buf.tobytes())

    def decode(self, data: bytes, shape: tuple[int, ...], dtype: str) -> Grid:
        # Decoded straight to RGB: half the time of BGR and a flipped copy (the same values).
        flags = cv2.IMREAD_COLOR_RGB if len(shape) == 3 else cv2.IMREAD_GRAYSCALE
        out: Grid = np.asarray(_imdecode(data, flags, "JPEG"), dtype=np.uint8)
        _check_shape(out, shape, "JPEG")
        return np.ascontiguousarray(out)


def _sentinel(dt: np.dtype[np.generic]) -> int:
    """The "no data" value of a sparse grid: the smallest signed value, the largest unsigned one."""
    info = np.iinfo(dt)  # type: ignore[type-var]
    return int(info.min) if info.min < 0 else int(info.max)


@dataclass(frozen=True)
class SparseCodec:
    """Lossless, for single-channel integer grids where most cells hold no data (the sentinel: the
    dtype's minimum if signed, e.g. int16 -32768 = NO_DATA, else its maximum, e.g. uint8 255).

    Layout, deflated as one block: the occupancy mask (numpy packbits, row-major), then the values
    of the occupied cells in row-major order as byte planes (all low bytes, then the next byte, ...).
    About half the size of PNG on residual grids, where the mask's noise defeats PNG's filters.
    """

    name: str = "zsparse"
    level: int = 1  # zlib effort: level 6 saves 3% of the bytes for 2.5x the time

    def encode(self, grid: Grid) -> bytes:
        if grid.ndim != 2 or grid.dtype.kind not in "iu":
            raise InvalidField(f"zsparse takes 2-D integer grids, got {grid.dtype} of shape {grid.shape}")
        flat = grid.reshape(-1)
        has = flat != _sentinel(grid.dtype)
        vals = np.ascontiguousarray(flat[has], dtype=grid.dtype.newbyteorder("<"))
        planes = vals.view(np.uint8).reshape(-1, grid.dtype.itemsize).T
        return zlib.compress(np.packbits(has).tobytes() + planes.tobytes(), self.level)

    def decode(self, data: bytes, shape: tuple[int, ...], dtype: str) -> Grid:
        dt = np.dtype(dtype)
        if len(shape) != 2 or dt.kind not in "iu":
            raise InvalidField(f"zsparse decodes 2-D integer grids, the packet says {shape} of {dtype}")
        cells = int(np.prod(shape))
        mask_bytes = (cells + 7) // 8
        limit = mask_bytes + cells * dt.itemsize
        inflater = zlib.decompressobj()
        try:
            raw = inflater.decompress(data, limit + 1)
        except zlib.error as exc:
            raise InvalidField(f"zsparse map: corrupt zlib data ({exc})") from None
        if len(raw) > limit or inflater.unconsumed_tail or not inflater.eof:
            raise InvalidField("zsparse map: the data does not end where the grid's shape says")
        if len(raw) < mask_bytes:
            raise InvalidField(f"zsparse map: {len(raw)} bytes hold no {cells}-cell mask")
        has = np.unpackbits(np.frombuffer(raw, np.uint8, mask_bytes))[:cells].astype(bool)
        n = int(has.sum())
        body = np.frombuffer(raw, np.uint8, offset=mask_bytes)
        if len(body) != n * dt.itemsize:
            raise InvalidField(f"zsparse map: {len(body)} value bytes for {n} cells of {dtype}")
        vals = body.reshape(dt.itemsize, n).T.copy().view(dt.newbyteorder("<")).reshape(-1)
        out: Grid = np.full(cells, _sentinel(dt), dt)
        out[has] = vals
        return out.reshape(shape)


CODECS: dict[str, MapCodec] = {
    "raw": RawCodec(),
    "png": PngCodec(),
    "jpeg": JpegCodec(),
    # Residual grids are per-point colours, not photographs: 4:2:0 blurs every cell's colour into its
    # neighbours' (measured on the default capture: RMSE 10.1 at 4:2:0 vs 6.0 at 4:4:4, q 90).
    "jpeg444": JpegCodec(name="jpeg444", full_chroma=True),
    "zsparse": SparseCodec(),
}


def codec(name: str) -> MapCodec:
    """The registered codec of that name; InvalidField for one this build does not know."""
    try:
        return CODECS[name]
    except KeyError:
        raise InvalidField(f"unknown residual map codec {name!r} (known: {', '.join(CODECS)})") from None
