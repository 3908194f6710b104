"""The peer codecs `skelcomp evaluate` measures skelcomp against, on the same frames.

Each peer turns one capture frame (all clusters' depth and colour maps) into bytes and back into a
coloured world-space cloud:

- ``yang``: lossless 16-bit PNG depth plus JPEG colour, per cluster per frame (OpenCV), the paper's
  real-time peer (Yang et al.).
- ``rvl-jpeg``: RVL depth (Wilson 2017, "Fast lossless depth image compression"; implemented here
  and vectorized with numpy, see :func:`rvl_encode`) plus the same JPEG colour.
- ``h264``: libx264 through PyAV, two streams per cluster: colour as yuv420p at CRF 13 (75% of the
  best quality on x264's 51..0 CRF scale), and depth losslessly (qp 0, yuv444p, the 16-bit depth
  split into its high byte in Y and low byte in U, V constant 0); preset veryfast, tune zerolatency
  (no B-frames, one packet per frame, as a live link needs), x264's default GOP (one key frame).
- ``draco``: Google Draco (DracoPy) on the fused point cloud of each frame, positions quantized to
  11 bits over the cloud's bounding box (~1 mm on a 2 m person), colours as 8-bit attributes,
  compression level 7.

For rate-distortion curves (`skelcomp evaluate --curves`) a peer takes a setting after ``@``
(:func:`make_peer`): ``draco@B`` quantizes positions to B bits (8..12 on the curves), ``h264@C``
codes colour at CRF C with depth lossless, and ``h264-lossy-depth@C`` codes depth lossy too, at the
same CRF, as the luma of a 10-bit stream (:data:`LOSSY_DEPTH`: 4 mm steps from 1.5 m), with which
pixels have depth beside it as a deflated bit mask (lossless), because lossless depth makes H.264's
bytes mostly depth.

The map peers' decoded depth maps are fused with the capture's own `Fuser` at the evaluation's
stride, so every method is compared against the same reference cloud.  No I/O, no printing.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from fractions import Fraction
from typing import Any, Protocol

import cv2
import numpy as np
import numpy.typing as npt

from skelcomp_core.camera import Fuser

U8 = npt.NDArray[np.uint8]
U16 = npt.NDArray[np.uint16]
F32 = npt.NDArray[np.float32]

JPEG_QUALITY = 75
PNG_LEVEL = 1  # OpenCV's default: zlib's fastest setting, as a real-time codec would use
H264_COLOR_CRF = 13
H264_PRESET = "veryfast"
DRACO_QUANT_BITS = 11
DRACO_LEVEL = 7
#: h264-lossy-depth: depth d (mm) travels as the 10-bit code 64 + (d - near) / step, 0 where there is
#: none; a decoded code under `invalid_below` is no depth (lossy coding smears the zeros).
LOSSY_DEPTH = {"near_mm": 1500, "step_mm": 4, "first_code": 64, "invalid_below": 32}


def _av() -> Any:
    """PyAV (libx264), imported on first use: it is part of the optional `peers` extra."""
    import av

    return av


def _draco() -> Any:
    """DracoPy, imported on first use: it is part of the optional `peers` extra."""
    import DracoPy

    return DracoPy


# --------------------------------------------------------------------------------------------------
# RVL (Wilson 2017)
# --------------------------------------------------------------------------------------------------


def _zigzag(d: npt.NDArray[np.int64]) -> npt.NDArray[np.int64]:
    out: npt.NDArray[np.int64] = (d << 1) ^ (d >> 63)
    return out


def _vle_nibbles(values: npt.NDArray[np.int64]) -> U8:
    """The nibble sequence of RVL's variable-length code: 3 data bits per nibble, least significant
    group first, bit 3 set on every nibble but a value's last."""
    bits = np.zeros(len(values), np.int64)
    v = values.copy()
    while bool((v > 0).any()):
        bits += v > 0
        v >>= 3
    count = np.maximum(bits, 1)  # zero still takes one nibble
    idx = np.repeat(np.arange(len(values)), count)
    start = np.cumsum(count) - count
    j = np.arange(int(count.sum())) - np.repeat(start, count)
    nib = (values[idx] >> (3 * j)) & 7
    nib |= np.where(j < count[idx] - 1, 8, 0)
    out: U8 = nib.astype(np.uint8)
    return out


def rvl_encode(depth: npt.ArrayLike) -> bytes:
    """RVL-compress a 16-bit depth image (any shape; row-major pixel order).

    The published format: a stream of VLE values, ``zeros, nonzeros, delta_1 .. delta_nonzeros`` per
    run pair, where the deltas are zig-zag coded differences to the previous non-zero pixel (the
    first one to 0); nibbles fill 32-bit words from their most significant nibble down, and words are
    stored little-endian (the reference C code's ``int*`` on x86).  Wilson's code uses ``short``
    pixels; here values are unsigned 16-bit, which is the same for depths below 32768.
    """
    d = np.asarray(depth, dtype=np.uint16).reshape(-1).astype(np.int64)
    n = d.size
    if n == 0:
        return b""
    nz = d != 0
    # Run boundaries: a pair is (zero run, following non-zero run); the first zero run may be empty.
    change = np.flatnonzero(nz[1:] != nz[:-1]) + 1
    starts = np.concatenate([[0], change])
    lengths = np.diff(np.concatenate([starts, [n]]))
    is_nz = nz[starts]
    if is_nz[0]:  # image starts with a non-zero run: an empty zero run first
        starts = np.concatenate([[0], starts])
        lengths = np.concatenate([[0], lengths])
        is_nz = np.concatenate([[False], is_nz])
    zeros = lengths[0::2]
    nonzeros = lengths[1::2]
    if len(nonzeros) < len(zeros):  # ends with a zero run: its pair has no non-zeros
        nonzeros = np.concatenate([nonzeros, [0]])
    vals_nz = d[nz]
    deltas = _zigzag(np.diff(np.concatenate([[0], vals_nz])))
    g = len(zeros)
    out = np.empty(2 * g + len(deltas), np.int64)
    head = 2 * np.arange(g) + np.concatenate([[0], np.cumsum(nonzeros)[:-1]])
    out[head] = zeros
    out[head + 1] = nonzeros
    body = np.ones(len(out), bool)
    body[head] = False
    body[head + 1] = False
    out[body] = deltas
    nib = _vle_nibbles(out)
    pad = (-len(nib)) % 8
    nib = np.concatenate([nib, np.zeros(pad, np.uint8)]).reshape(-1, 8).astype(np.uint32)
    words = (nib << (4 * np.arange(7, -1, -1, dtype=np.uint32))).sum(axis=1, dtype=np.uint32)
    data: bytes = words.astype("<u4").tobytes()
    return data


def rvl_decode(data: bytes, shape: tuple[int, ...]) -> U16:
    """Inverse of :func:`rvl_encode`; ValueError if ``data`` does not hold exactly ``shape`` pixels."""
    n = int(np.prod(shape))
    if len(data) % 4:
        raise ValueError(f"RVL stream of {len(data)} bytes is not whole 32-bit words")
    words = np.frombuffer(data, dtype="<u4").astype(np.uint32)
    nib = ((words[:, None] >> (4 * np.arange(7, -1, -1, dtype=np.uint32))) & 0xF).reshape(-1)
    last = (nib & 8) == 0
    ends = np.flatnonzero(last)
    if len(ends) == 0:
        if n == 0:
            return np.zeros(shape, np.uint16)
        raise ValueError("RVL stream holds no complete value")
    nib = nib[: ends[-1] + 1]
    vid = np.concatenate([[0], np.cumsum(last[: len(nib)])[:-1]])
    first = np.concatenate([[0], ends[:-1] + 1])
    j = np.arange(len(nib)) - first[vid]
    if int(j.max()) > 20:
        raise ValueError("RVL value longer than 63 bits")
    vals = np.bincount(vid, weights=((nib & 7).astype(np.int64) << (3 * j)).astype(np.float64))
    vals = np.rint(vals).astype(np.int64)
    # Serial scan of the run headers only; the deltas are then placed in one vectorized step.
    zero_runs: list[int] = []
    nz_runs: list[int] = []
    delta_at: list[int] = []
    pos, done, nv = 0, 0, len(vals)
    while done < n:
        if pos + 1 >= nv:
            raise ValueError(f"RVL stream ends after {done} of {n} pixels")
        z, k = int(vals[pos]), int(vals[pos + 1])
        if done + z + k > n or pos + 2 + k > nv:
            raise ValueError(f"RVL stream overruns the {n}-pixel image")
        zero_runs.append(z)
        nz_runs.append(k)
        delta_at.append(pos + 2)
        pos += 2 + k
        done += z + k
    if pos < nv and (first[pos] < 8 * (len(words) - 1) or bool(nib[first[pos] :].any())):
        raise ValueError(f"RVL stream has data after its {n} pixels")
    z_arr, k_arr, at = np.array(zero_runs), np.array(nz_runs), np.array(delta_at)
    sel = np.repeat(at, k_arr) + (np.arange(int(k_arr.sum())) - np.repeat(np.cumsum(k_arr) - k_arr, k_arr))
    pz = vals[sel]
    delta = (pz >> 1) ^ -(pz & 1)
    values = np.cumsum(delta)
    if values.size and (int(values.min()) < 1 or int(values.max()) > 65535):
        raise ValueError("RVL stream decodes to values outside 1..65535")
    out = np.zeros(n, np.uint16)
    # Pixel index of each non-zero: skip each pair's zeros, then count along its non-zero run.
    pair_start = np.cumsum(z_arr + k_arr) - k_arr  # first non-zero pixel of each pair
    pix = np.repeat(pair_start, k_arr) + (
        np.arange(int(k_arr.sum())) - np.repeat(np.cumsum(k_arr) - k_arr, k_arr)
    )
    out[pix] = values.astype(np.uint16)
    return out.reshape(shape)


# --------------------------------------------------------------------------------------------------
# Peers
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Decoded:
    points_world: F32  # (N, 3)
    colors: U8  # (N, 3)


class Peer(Protocol):
    name: str

    def encode(self, depths: list[U16], colors: list[U8]) -> list[bytes]:
        """One frame, all clusters -> the payloads sent for it (their total length is the cost)."""
        ...

    def decode(self, payloads: list[bytes]) -> Decoded:
        """The payloads of one frame (in order, after every earlier frame's) -> the receiver's cloud."""
        ...


def _jpeg(color: U8) -> bytes:
    ok, buf = cv2.imencode(
        ".jpg", cv2.cvtColor(color, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]
    )
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return bytes(buf)


def _unjpeg(data: bytes) -> U8:
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError("corrupt JPEG")
    return np.asarray(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), dtype=np.uint8)


class _MapPeer:
    """A peer that codes each cluster's depth and colour map on its own; the receiver fuses them."""

    name = ""

    def __init__(self, fuser: Fuser, stride: int) -> None:
        self.fuser = fuser
        self.stride = stride
        self.shapes = [(c.intrinsics.height, c.intrinsics.width) for c in fuser.cameras]

    def encode_depth(self, depth: U16) -> bytes:
        raise NotImplementedError

    def decode_depth(self, data: bytes, shape: tuple[int, int]) -> U16:
        raise NotImplementedError

    def encode(self, depths: list[U16], colors: list[U8]) -> list[bytes]:
        out = []
        for d, c in zip(depths, colors, strict=True):
            out.append(self.encode_depth(np.ascontiguousarray(d)))
            out.append(_jpeg(np.ascontiguousarray(c)))
        return out

    def decode_maps(self, payloads: list[bytes]) -> tuple[list[U16], list[U8]]:
        depths = [self.decode_depth(payloads[2 * k], s) for k, s in enumerate(self.shapes)]
        colors = [_unjpeg(payloads[2 * k + 1]) for k in range(len(self.shapes))]
        return depths, colors

    def decode(self, payloads: list[bytes]) -> Decoded:
        depths, colors = self.decode_maps(payloads)
        cloud = self.fuser.fuse(list(depths), list(colors), self.stride)
        return Decoded(cloud.points_world, cloud.colors)


class YangPeer(_MapPeer):
    name = "yang"

    def encode_depth(self, depth: U16) -> bytes:
        ok, buf = cv2.imencode(".png", depth, [cv2.IMWRITE_PNG_COMPRESSION, PNG_LEVEL])
        if not ok:
            raise RuntimeError("PNG encoding failed")
        return bytes(buf)

    def decode_depth(self, data: bytes, shape: tuple[int, int]) -> U16:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None or img.dtype != np.uint16 or img.shape != shape:
            raise ValueError("corrupt 16-bit PNG depth map")
        return np.asarray(img, dtype=np.uint16)


class RvlPeer(_MapPeer):
    name = "rvl-jpeg"

    def encode_depth(self, depth: U16) -> bytes:
        return rvl_encode(depth)

    def decode_depth(self, data: bytes, shape: tuple[int, int]) -> U16:
        return rvl_decode(data, shape)


def _h264_encoder(width: int, height: int, pix_fmt: str, options: dict[str, str]) -> Any:
    ctx = _av().CodecContext.create("libx264", "w")
    ctx.width, ctx.height, ctx.pix_fmt = width, height, pix_fmt
    ctx.time_base = Fraction(1, 15)
    ctx.options = {"preset": H264_PRESET, "tune": "zerolatency", **options}
    ctx.open()
    return ctx


class H264Peer(_MapPeer):
    """Two libx264 streams per cluster (colour lossy, depth lossless); state lives across frames."""

    name = "h264"

    def __init__(
        self, fuser: Fuser, stride: int, crf: int = H264_COLOR_CRF, lossy_depth: bool = False
    ) -> None:
        super().__init__(fuser, stride)
        if not 0 <= crf <= 51:
            raise ValueError(f"h264 CRF must be in 0..51, got {crf}")
        self.crf = crf
        self.lossy_depth = lossy_depth
        self._enc_color = [_h264_encoder(w, h, "yuv420p", {"crf": str(crf)}) for h, w in self.shapes]
        self._enc_depth = [
            _h264_encoder(w, h, "yuv420p10le", {"crf": str(crf)})
            if lossy_depth
            else _h264_encoder(w, h, "yuv444p", {"qp": "0"})
            for h, w in self.shapes
        ]
        self._dec = [_av().CodecContext.create("h264", "r") for _ in range(2 * len(self.shapes))]
        self._pts = 0

    @staticmethod
    def _packets(ctx: Any, frame: Any) -> bytes:
        return b"".join(bytes(p) for p in ctx.encode(frame))

    def encode(self, depths: list[U16], colors: list[U8]) -> list[bytes]:
        out = []
        for k, (d, c) in enumerate(zip(depths, colors, strict=True)):
            if self.lossy_depth:
                # The codes in the luma plane as they are, chroma flat (a gray10 frame would be
                # converted to limited-range luma and back, off by up to 60 codes); where there is no
                # depth, the nearby codes spread over it (so the codec sees no cliff to smear), and
                # which pixels have depth goes beside the stream, losslessly (a deflated bit mask).
                h, w = d.shape
                planes10 = np.full((h + h // 2, w), 512, np.uint16)
                codes = depth_to_10bit(d)
                planes10[:h] = np.where(d > 0, codes, _spread(codes))
                fd = _av().VideoFrame.from_ndarray(planes10, format="yuv420p10le")
            else:
                planes = np.zeros((3, *d.shape), np.uint8)
                planes[0] = d >> 8
                planes[1] = d & 0xFF
                fd = _av().VideoFrame.from_ndarray(planes, format="yuv444p")
            fc = (
                _av()
                .VideoFrame.from_ndarray(np.ascontiguousarray(c), format="rgb24")
                .reformat(format="yuv420p")
            )
            fd.pts = fc.pts = self._pts
            if self.lossy_depth:
                video = self._packets(self._enc_depth[k], fd)
                mask = zlib.compress(np.packbits(d > 0).tobytes(), 6)
                out.append(struct.pack("<I", len(video)) + video + mask)
                out.append(self._packets(self._enc_color[k], fc))
                continue
            out.append(self._packets(self._enc_depth[k], fd))
            out.append(self._packets(self._enc_color[k], fc))
        self._pts += 1
        return out

    def _decode_one(self, i: int, data: bytes) -> Any:
        frames = self._dec[i].decode(_av().Packet(data)) if data else []
        if len(frames) != 1:
            raise ValueError(f"H.264 stream {i}: {len(frames)} frames decoded from one frame's packet")
        return frames[0]

    def decode_maps(self, payloads: list[bytes]) -> tuple[list[U16], list[U8]]:
        depths, colors = [], []
        for k in range(len(self.shapes)):
            if self.lossy_depth:
                h, w = self.shapes[k]
                data = payloads[2 * k]
                (n,) = struct.unpack_from("<I", data)
                codes = self._decode_one(2 * k, data[4 : 4 + n]).to_ndarray()[:h]
                mask = np.unpackbits(np.frombuffer(zlib.decompress(data[4 + n :]), np.uint8))[: h * w]
                lo = LOSSY_DEPTH["first_code"]
                depths.append(
                    np.where(mask.reshape(h, w) > 0, depth_from_10bit(np.maximum(codes, lo)), 0).astype(
                        np.uint16
                    )
                )
            else:
                pl = self._decode_one(2 * k, payloads[2 * k]).to_ndarray(format="yuv444p")
                depths.append((pl[0].astype(np.uint16) << 8) | pl[1].astype(np.uint16))
            colors.append(self._decode_one(2 * k + 1, payloads[2 * k + 1]).to_ndarray(format="rgb24"))
        return depths, colors


def _spread(codes: U16, rounds: int = 3) -> U16:
    """The codes with the empty (0) pixels given nearby non-empty codes (repeated 9x9 max filters)."""
    out = codes.copy()
    for _ in range(rounds):
        grown = cv2.dilate(out, np.ones((9, 9), np.uint8))
        out = np.where(out > 0, out, grown)
    return out


def depth_to_10bit(depth: U16) -> U16:
    """(H, W) depth in mm as h264-lossy-depth's 10-bit codes (LOSSY_DEPTH); 0 stays 0, depth beyond
    the codes' range is clipped to their ends."""
    c = LOSSY_DEPTH
    d = depth.astype(np.int64)
    code = c["first_code"] + np.rint((d - c["near_mm"]) / c["step_mm"]).astype(np.int64)
    out = np.where(d > 0, np.clip(code, c["first_code"], 1023), 0)
    return np.ascontiguousarray(out, dtype=np.uint16)


def depth_from_10bit(code: U16) -> U16:
    """The inverse of :func:`depth_to_10bit` for decoded (lossy) codes: mm, 0 where no depth."""
    c = LOSSY_DEPTH
    v = code.astype(np.int64)
    d = c["near_mm"] + (v - c["first_code"]) * c["step_mm"]
    return np.where(v >= c["invalid_below"], np.maximum(d, 1), 0).astype(np.uint16)


class DracoPeer:
    """Draco on the fused cloud (the same reference cloud every method is scored against)."""

    name = "draco"

    def __init__(self, fuser: Fuser, stride: int, quant_bits: int = DRACO_QUANT_BITS) -> None:
        if not 1 <= quant_bits <= 30:
            raise ValueError(f"draco quantization bits must be in 1..30, got {quant_bits}")
        self.fuser = fuser
        self.stride = stride
        self.quant_bits = quant_bits

    def encode(self, depths: list[U16], colors: list[U8]) -> list[bytes]:
        cloud = self.fuser.fuse(list(depths), list(colors), self.stride)
        data = _draco().encode(
            cloud.points_world,
            quantization_bits=self.quant_bits,
            compression_level=DRACO_LEVEL,
            colors=cloud.colors,
        )
        return [bytes(data)]

    def decode(self, payloads: list[bytes]) -> Decoded:
        pc = _draco().decode(payloads[0])
        pts = np.asarray(pc.points, dtype=np.float32).reshape(-1, 3)
        col = np.asarray(pc.colors, dtype=np.uint8).reshape(-1, 3)
        return Decoded(pts, col)


PEERS: dict[str, Callable[[Fuser, int], Peer]] = {
    "yang": YangPeer,
    "rvl-jpeg": RvlPeer,
    "h264": H264Peer,
    "draco": DracoPeer,
}


#: The curves' settings (`skelcomp evaluate --curves`): each peer at several settings in one pass.
CURVES: dict[str, tuple[int, ...]] = {
    "draco": (8, 9, 10, 11, 12),
    "h264": (18, 24, 30, 36, 42, 51),
    "h264-lossy-depth": (18, 24, 30, 36, 42, 51),
}


def make_peer(name: str, fuser: Fuser, stride: int, h264_crf: int = H264_COLOR_CRF) -> Peer:
    """A fresh peer codec (fresh stream state) by name, or by ``name@setting`` (module doc: draco@B,
    h264@CRF, h264-lossy-depth@CRF); KeyError names the known ones, ValueError a bad setting."""
    base, _, setting = name.partition("@")
    if base not in (*PEERS, "h264-lossy-depth") or (base == "h264-lossy-depth" and not setting):
        raise KeyError(f"unknown peer {name!r}; known: {', '.join(PEERS)} (and NAME@SETTING, see --curves)")
    if setting and base not in CURVES:
        raise KeyError(f"peer {base!r} takes no setting (only {', '.join(CURVES)} do)")
    try:
        value = int(setting) if setting else None
    except ValueError:
        raise ValueError(f"peer {name!r}: the setting after @ must be an integer") from None
    if base == "draco":
        return DracoPeer(fuser, stride, DRACO_QUANT_BITS if value is None else value)
    if base in ("h264", "h264-lossy-depth"):
        crf = h264_crf if value is None else value
        return H264Peer(fuser, stride, crf, lossy_depth=base == "h264-lossy-depth")
    peer: Peer = PEERS[base](fuser, stride)
    return peer


def curve_methods() -> tuple[str, ...]:
    """Every peer setting of the curves, as `make_peer` names."""
    return tuple(f"{name}@{v}" for name, values in CURVES.items() for v in values)
