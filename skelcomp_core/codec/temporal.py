"""Inter-frame residuals: a frame's residual atlas predicted from what the decoder already holds.

In link coordinates a person's surface barely moves from one frame to the next, so a decoder keeps,
per grid cell, the newest depth code, sub-cell offset and colour it was sent since the last keyframe
(`Held`). A delta frame then says, per cell seen now, whether the held depth (with its offset) still
stands and, separately, whether the held colour does, or gives the new values. A keyframe is an
ordinary frame: every seen cell's values.

A delta frame's maps, over the same atlas layout as a keyframe's:

- depth (int16): `NO_DATA` where nothing is seen now, `KEEP` where the held depth and offset stand,
  else the cell's new depth code (clipped to stay off `KEEP`);
- offset (uint8): the new offset where the depth is new, `OFFSET_NONE` elsewhere;
- colour (uint32): ``R | G << 8 | B << 16`` where the colour is new, `NONE32` elsewhere.

A depth is kept when the decoder holds the cell and its code moved by at most `depth_tol` steps; a
colour when no channel moved by more than `color_tol`. The two are decided apart: on a noisy
capture, colours stand far more often than depths. Updated values are absolute, never differences,
so a decoder's picture cannot drift: the encoder's `Held` (with the colours before the keyframe's
lossy colour codec) and the decoder's (after it) differ only by that codec's error in kept cells.

`predict` and `apply` run one compiled pass over the cells (`_predict`, `_apply`: 45k cells, where
numpy's dozen temporaries cost 1.5-2 ms); `predict_reference` and `apply_reference` are the numpy
versions the tests hold them to.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from skelcomp_core.jit import kernel, readonly

from .residuals import NO_DATA, OFFSET_NONE

I16 = npt.NDArray[np.int16]
U8 = npt.NDArray[np.uint8]
U32 = npt.NDArray[np.uint32]
Bool = npt.NDArray[np.bool_]

KEEP = np.int16(-32767)  # depth code of a cell whose held depth and offset stand
NONE32 = np.uint32(0xFFFFFFFF)  # colour of a cell whose held colour stands (or that is not seen)


@dataclass(frozen=True)
class Held:
    """Per atlas cell, the newest values a decoder was sent since its keyframe (`known` where any)."""

    depth: I16  # (rows, cols)
    color: U8  # (rows, cols, 3)
    offset: U8  # (rows, cols)
    known: Bool  # (rows, cols)

    @staticmethod
    def of_keyframe(depth: I16, color: U8, offset: U8) -> Held:
        """What a keyframe's maps leave held: its seen cells."""
        if color.shape != (*depth.shape, 3) or offset.shape != depth.shape:
            raise ValueError(f"keyframe maps of {depth.shape}, {color.shape[:2]} and {offset.shape} cells")
        return Held(depth.copy(), color.copy(), offset.copy(), depth != NO_DATA)


def pack_colors(color: U8) -> U32:
    """(rows, cols) uint32 ``R | G << 8 | B << 16`` of (rows, cols, 3) colours (never NONE32)."""
    c = color.astype(np.uint32)
    out: U32 = (c[..., 0] | (c[..., 1] << 8) | (c[..., 2] << 16)).astype(np.uint32)
    return out


def unpack_colors(packed: U32) -> U8:
    """The colours of `pack_colors` (meaningless where `packed` is NONE32)."""
    return np.stack([(packed >> s) & 0xFF for s in (0, 8, 16)], axis=-1).astype(np.uint8)


def _ro(a: npt.NDArray[Any]) -> npt.NDArray[Any]:
    """A kernel's input: contiguous and read-only (one specialization for decoded and made arrays)."""
    out: npt.NDArray[Any] = readonly(np.ascontiguousarray(a))
    return out


def _copy(held: Held) -> Held:
    return Held(held.depth.copy(), held.color.copy(), held.offset.copy(), held.known.copy())


def _check_frame(depth: I16, color: U8, offset: U8, held: Held) -> None:
    if depth.shape != held.depth.shape:
        raise ValueError(f"maps of {depth.shape} cells against held maps of {held.depth.shape}")
    if color.shape != (*depth.shape, 3) or offset.shape != depth.shape:
        raise ValueError(f"a frame's maps of {depth.shape}, {color.shape[:2]} and {offset.shape} cells")


def predict(
    depth: I16, color: U8, offset: U8, held: Held, depth_tol: int, color_tol: int
) -> tuple[I16, U8, U32, Held]:
    """A delta frame of this frame's maps against `held`: (depth map, offset map, colour map, the
    held values after it, as the decoder will hold them)."""
    _check_frame(depth, color, offset, held)
    shape = depth.shape
    d_out, o_out, c_out = np.empty(shape, np.int16), np.empty(shape, np.uint8), np.empty(shape, np.uint32)
    after = _copy(held)  # the kernel writes what the frame changes
    _predict(
        _ro(depth), _ro(color), _ro(offset), _ro(held.depth), _ro(held.color), _ro(held.known),
        int(depth_tol), int(color_tol),
        d_out, o_out, c_out, after.depth, after.color, after.offset, after.known,
    )  # fmt: skip
    return d_out, o_out, c_out, after


def predict_reference(
    depth: I16, color: U8, offset: U8, held: Held, depth_tol: int, color_tol: int
) -> tuple[I16, U8, U32, Held]:
    """`predict` in numpy (the kernel's test reference)."""
    _check_frame(depth, color, offset, held)
    seen = depth != NO_DATA
    was = seen & held.known
    dd = np.abs(depth.astype(np.int32) - held.depth.astype(np.int32))
    dc = np.abs(color.astype(np.int16) - held.color.astype(np.int16)).max(axis=-1)
    new_d = seen & ~(was & (dd <= depth_tol))
    new_c = seen & ~(was & (dc <= color_tol))
    code = np.where(depth == KEEP, KEEP + 1, depth).astype(np.int16)  # a real code never reads as KEEP
    d_out = np.where(new_d, code, np.where(seen, KEEP, NO_DATA)).astype(np.int16)
    o_out = np.where(new_d, offset, OFFSET_NONE).astype(np.uint8)
    c_out = np.where(new_c, pack_colors(color), NONE32).astype(np.uint32)
    after = Held(
        np.where(new_d, code, held.depth).astype(np.int16),
        np.where(new_c[..., None], color, held.color).astype(np.uint8),
        np.where(new_d, offset, held.offset).astype(np.uint8),
        held.known | seen,
    )
    return d_out, o_out, c_out, after


def _check_delta(depth: I16, offset: U8, color: U32, held: Held) -> None:
    if depth.shape != held.depth.shape or offset.shape != depth.shape or color.shape != depth.shape:
        raise ValueError(
            f"delta maps of {depth.shape} / {offset.shape} / {color.shape} cells, "
            f"held maps of {held.depth.shape}"
        )


def apply(depth: I16, offset: U8, color: U32, held: Held) -> tuple[I16, U8, U8, Held]:
    """A delta frame's maps on `held`: the frame's (depth, colour, offset) atlas as a keyframe would
    carry it, and the held values after it. ValueError for a stream that keeps a cell never sent or
    updates one without its values (corrupt, or not the frame `held` came from)."""
    _check_delta(depth, offset, color, held)
    shape = depth.shape
    out_depth, out_offset = np.empty(shape, np.int16), np.empty(shape, np.uint8)
    after = _copy(held)  # the kernel writes what the frame changes
    ok = _apply(
        _ro(depth), _ro(offset), _ro(color), _ro(held.known),
        out_depth, out_offset, after.depth, after.color, after.offset, after.known,
    )  # fmt: skip
    if not ok:
        apply_reference(depth, offset, color, held)  # raises, saying what was wrong
        raise ValueError("a delta frame that does not fit the held maps")  # pragma: no cover
    return out_depth, after.color, out_offset, after


def apply_reference(depth: I16, offset: U8, color: U32, held: Held) -> tuple[I16, U8, U8, Held]:
    """`apply` in numpy (the kernel's test reference)."""
    _check_delta(depth, offset, color, held)
    seen = depth != NO_DATA
    new_d = seen & (depth != KEEP)
    new_c = color != NONE32
    kept = (seen & ~new_d) | (seen & ~new_c)
    if (kept & ~held.known).any():
        raise ValueError(f"a delta frame keeps {int((kept & ~held.known).sum())} cells never sent")
    has_o = offset != OFFSET_NONE
    if (new_d != has_o).any():
        n, m = int(new_d.sum()), int(has_o.sum())
        raise ValueError(f"a delta frame updates {n} depths with offsets for {m}")
    if (new_c & ~seen).any() or (color[new_c] > 0xFFFFFF).any():
        raise ValueError("a delta frame updates colours of cells it does not see, or with no colour")
    after = Held(
        np.where(new_d, depth, held.depth).astype(np.int16),
        np.where(new_c[..., None], unpack_colors(color), held.color).astype(np.uint8),
        np.where(new_d, offset, held.offset).astype(np.uint8),
        held.known | seen,
    )
    out_depth = np.where(seen, after.depth, NO_DATA).astype(np.int16)
    out_offset = np.where(seen, after.offset, OFFSET_NONE).astype(np.uint8)
    return out_depth, after.color, out_offset, after


_KEEP = int(KEEP)
_NO_DATA = int(NO_DATA)
_OFFSET_NONE = int(OFFSET_NONE)
_NONE32 = int(NONE32)


@kernel
def _predict(
    depth: I16, color: U8, offset: U8, h_depth: I16, h_color: U8, h_known: Bool,
    depth_tol: int, color_tol: int,
    d_out: I16, o_out: U8, c_out: U32, a_depth: I16, a_color: U8, a_offset: U8, a_known: Bool,
) -> None:  # fmt: skip
    """The delta maps, and the held values after them (a_*: a copy of held, on entry)."""
    rows, cols = depth.shape
    for i in range(rows):
        for j in range(cols):
            d = np.int32(depth[i, j])
            hd = h_depth[i, j]
            if d == _NO_DATA:
                d_out[i, j] = _NO_DATA
                o_out[i, j] = _OFFSET_NONE
                c_out[i, j] = _NONE32
                continue
            a_known[i, j] = True
            was = h_known[i, j]
            code = d + 1 if d == _KEEP else d  # a real code never reads as KEEP
            if was and abs(d - np.int32(hd)) <= depth_tol:
                d_out[i, j] = _KEEP
                o_out[i, j] = _OFFSET_NONE
            else:
                d_out[i, j] = code
                o_out[i, j] = offset[i, j]
                a_depth[i, j] = code
                a_offset[i, j] = offset[i, j]
            dc = np.int32(0)
            for k in range(3):
                dk = np.int32(color[i, j, k]) - np.int32(h_color[i, j, k])
                if dk < 0:
                    dk = -dk
                if dk > dc:
                    dc = dk
            if was and dc <= color_tol:
                c_out[i, j] = _NONE32
            else:
                r, g, b = np.uint32(color[i, j, 0]), np.uint32(color[i, j, 1]), np.uint32(color[i, j, 2])
                c_out[i, j] = r | (g << np.uint32(8)) | (b << np.uint32(16))
                for k in range(3):
                    a_color[i, j, k] = color[i, j, k]


@kernel
def _apply(
    depth: I16, offset: U8, color: U32, h_known: Bool,
    out_depth: I16, out_offset: U8, a_depth: I16, a_color: U8, a_offset: U8, a_known: Bool,
) -> bool:  # fmt: skip
    """The frame's depth and offset maps and the held values after it (a_*: a copy of held, on
    entry); False (outputs incomplete) for maps that do not fit `held` (apply_reference says how)."""
    rows, cols = depth.shape
    for i in range(rows):
        for j in range(cols):
            d = np.int32(depth[i, j])
            c = color[i, j]
            known = h_known[i, j]
            if d == _NO_DATA:
                if c != _NONE32 or offset[i, j] != _OFFSET_NONE:
                    return False
                out_depth[i, j] = _NO_DATA
                out_offset[i, j] = _OFFSET_NONE
                continue
            new_d = d != _KEEP
            new_c = c != _NONE32
            if (new_d != (offset[i, j] != _OFFSET_NONE)) or (not known and not (new_d and new_c)):
                return False
            if new_c and c > np.uint32(0xFFFFFF):
                return False
            if new_d:
                a_depth[i, j] = d
                a_offset[i, j] = offset[i, j]
            if new_c:
                a_color[i, j, 0] = np.uint8(c & np.uint32(0xFF))
                a_color[i, j, 1] = np.uint8((c >> np.uint32(8)) & np.uint32(0xFF))
                a_color[i, j, 2] = np.uint8((c >> np.uint32(16)) & np.uint32(0xFF))
            a_known[i, j] = True
            out_depth[i, j] = a_depth[i, j]
            out_offset[i, j] = a_offset[i, j]
    return True


def warm_up() -> None:
    """Compile (or load) this module's kernels on a tiny grid."""
    depth = np.array([[NO_DATA, 5], [7, NO_DATA]], np.int16)
    color = np.full((2, 2, 3), 100, np.uint8)
    offset = np.full((2, 2), 17, np.uint8)
    held = Held.of_keyframe(depth, color, offset)
    d, o, c, _ = predict(depth + 1, color, offset, held, 0, 0)
    apply(d, o, c, held)
