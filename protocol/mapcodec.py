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


def _inflate(data: bytes, limit: int, name: str) -> bytes:
    """A deflated map's bytes, never more than `limit` of them (InvalidField otherwise)."""
    inflater = zlib.decompressobj()
    try:
        raw = inflater.decompress(data, limit + 1)
    except zlib.error as exc:
        raise InvalidField(f"{name} map: corrupt zlib data ({exc})") from None
    if len(raw) > limit or inflater.unconsumed_tail or not inflater.eof:
        raise InvalidField(f"{name} map: the data does not end where the grid's shape says")
    return raw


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
        raw = _inflate(data, limit, "zsparse")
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


#: A delta frame's cell codes (skelcomp_core.codec.temporal): no data, the held depth stands, the held
#: colour stands; the offset of a cell whose depth is kept or not seen.
DELTA_NO_DATA, DELTA_KEEP, DELTA_NONE32, DELTA_OFFSET_NONE = -32768, -32767, 0xFFFFFFFF, 255


class DeltaCodec:
    """`zdelta`, lossless: a delta frame's three maps as one block (version 6), so that what one map
    says the others need not repeat. Decoded: depth (int16: `DELTA_NO_DATA` where nothing is seen,
    `DELTA_KEEP` where the held depth stands, else the new code), offset (uint8, the new offset where
    the depth is new, else `DELTA_OFFSET_NONE`), colour (uint32 ``R | G << 8 | B << 16`` where the
    colour is new, else `DELTA_NONE32`; only seen cells may have one).

    Layout, deflated as one block: the seen cells' mask (numpy packbits, row-major); one bit per
    seen cell, set where its depth is kept; the new depths (little-endian int16) as two byte planes;
    their offsets; one bit per seen cell, set where its colour is new; the new colours' R, G and B
    planes. Each part's length follows from the ones before it, and the whole must end exactly
    there. (Against three `zsparse` maps, 62.9 -> 51.3 KB a delta frame on the default capture:
    the offsets' and the colours' masks were the depth map's over again.)"""

    name = "zdelta"
    level = 1

    def encode(self, depth: npt.NDArray[np.int16], offset: npt.NDArray[np.uint8],
               color: npt.NDArray[np.uint32]) -> bytes:  # fmt: skip
        if depth.ndim != 2 or offset.shape != depth.shape or color.shape != depth.shape:
            raise InvalidField(f"zdelta: maps of {depth.shape}, {offset.shape} and {color.shape} cells")
        seen = depth != DELTA_NO_DATA
        new_d = seen & (depth != DELTA_KEEP)
        new_c = color != DELTA_NONE32
        if ((offset != DELTA_OFFSET_NONE) != new_d).any() or (new_c & ~seen).any():
            raise InvalidField("zdelta: offsets only with new depths, colours only in seen cells")
        if (color[new_c] > 0xFFFFFF).any():
            raise InvalidField("zdelta: a colour above 0xFFFFFF")
        vals = np.ascontiguousarray(depth[new_d], dtype="<i2").view(np.uint8).reshape(-1, 2).T
        c = color[new_c]
        parts = (
            np.packbits(seen),
            np.packbits(depth[seen] == DELTA_KEEP),
            vals,
            offset[new_d],
            np.packbits(new_c[seen]),
            np.stack([(c >> s) & 0xFF for s in (0, 8, 16)]).astype(np.uint8),
        )
        return zlib.compress(b"".join(np.ascontiguousarray(x).tobytes() for x in parts), self.level)

    def decode(
        self, data: bytes, shape: tuple[int, int]
    ) -> tuple[npt.NDArray[np.int16], npt.NDArray[np.uint8], npt.NDArray[np.uint32]]:
        cells = int(np.prod(shape))
        mask_bytes = (cells + 7) // 8
        limit = 2 * mask_bytes + cells * 6 + 1  # every cell seen, new and coloured
        raw = _inflate(data, limit, "zdelta")
        buf = np.frombuffer(raw, np.uint8)
        at = 0

        def take(n: int, what: str) -> npt.NDArray[np.uint8]:
            nonlocal at
            if at + n > len(buf):
                raise InvalidField(f"zdelta map: {len(buf)} bytes end inside its {what}")
            out = buf[at : at + n]
            at += n
            return out

        seen = np.unpackbits(take(mask_bytes, "mask"))[:cells].astype(bool)
        n_seen = int(seen.sum())
        keep = np.unpackbits(take((n_seen + 7) // 8, "keep bits"))[:n_seen].astype(bool)
        n_new = n_seen - int(keep.sum())
        planes = take(2 * n_new, "depths").reshape(2, n_new)
        vals = (planes[0].astype(np.uint16) | (planes[1].astype(np.uint16) << 8)).view(np.int16)
        offs = take(n_new, "offsets")
        new_c_seen = np.unpackbits(take((n_seen + 7) // 8, "colour bits"))[:n_seen].astype(bool)
        n_c = int(new_c_seen.sum())
        rgb = take(3 * n_c, "colours").reshape(3, n_c).astype(np.uint32)
        if at != len(buf):
            raise InvalidField(f"zdelta map: {len(buf) - at} bytes after its colours")
        if (vals == DELTA_NO_DATA).any() or (vals == DELTA_KEEP).any() or (offs == DELTA_OFFSET_NONE).any():
            raise InvalidField("zdelta map: a new depth or offset with a reserved code")
        seen_d = np.where(keep, DELTA_KEEP, 0).astype(np.int16)
        seen_d[~keep] = vals
        depth = np.full(cells, DELTA_NO_DATA, np.int16)
        depth[seen] = seen_d
        offset = np.full(cells, DELTA_OFFSET_NONE, np.uint8)
        offset[np.flatnonzero(seen)[~keep]] = offs
        color = np.full(cells, DELTA_NONE32, np.uint32)
        color[np.flatnonzero(seen)[new_c_seen]] = rgb[0] | (rgb[1] << 8) | (rgb[2] << 16)
        return depth.reshape(shape), offset.reshape(shape), color.reshape(shape)


DELTA = DeltaCodec()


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
