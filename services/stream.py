"""A stream's two ends: the encoder (tracker, shared model, frame packer) and the decoder.

The adapter between the core (tracker, residual codec) and the wire (protocol messages, map codecs),
driven alike by the live encoder and decoder, `skelcomp compress` / `decompress` and `evaluate`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from protocol import (
    ATLAS_LINK,
    FrameFlags,
    FramePacket,
    LinkSpec,
    ModelPacket,
    ResidualMap,
)
from protocol.mapcodec import DELTA as DELTA_CODEC
from protocol.mapcodec import codec as map_codec
from protocol.quant import snap_poses
from skelcomp_core.camera import FusedCloud
from skelcomp_core.codec.codec import Atlas, Codec, SkeletonModel
from skelcomp_core.codec.residuals import NO_DATA, Residual, fill_unseen
from skelcomp_core.codec.temporal import Held, apply, predict
from skelcomp_core.skeleton import Link, Skeleton
from skelcomp_core.track.articp import Model, Tracker, TrackResult, build_model
from skelcomp_core.track.config import TrackerConfig


@dataclass(frozen=True)
class CompressConfig:
    level: float = 100.0  # residual level, percent of the paper's full grid (0 = motion only)
    depth_codec: str = "zsparse"  # lossless; half of PNG's bytes on these sparse grids
    color_codec: str = "jpeg444"  # JPEG without chroma subsampling: a cell is a point's own colour
    offset_codec: str = "zsparse"  # where in each cell its points lie; "" sends none (cell centres)
    frames: int | None = None
    input_stride: int = 4
    residual_stride: int = 2  # residuals are sampled from the frame fused at this stride
    model_stride: int = 2
    display_fraction: float = 1.0  # share of the first frame (at model_stride) the decoder animates
    # The display model and the residual grids take every point within this distance of a link's
    # cylinder surface. The tracker's own segmentation stops at `tracker.segment_max_dist_m` (0.12 m),
    # where a point is an outlier to fit; to the codec it is surface to send: a skirt hangs up to 25 cm
    # off the thighs, and at 0.12 m 30% of a skirted frame's points were never sent (D1 33 -> 55 dB).
    segment_reach_m: float = 0.30
    # Inter-frame residuals (`skelcomp_core.codec.temporal`): a keyframe every this many frames, the
    # frames between predicted from it (1: every frame a keyframe). A cell is kept when its depth code
    # moved by at most `hold_depth` steps and no colour channel by more than `hold_color`.
    keyframe_every: int = 1
    hold_depth: int = 8
    hold_color: int = 16
    site: str = "local"
    tracker: TrackerConfig = field(default_factory=TrackerConfig)


def model_packet(
    skeleton: Skeleton, m: Model, epoch: int, site: str, fps: float, raw_bytes: int
) -> ModelPacket:
    """The model packet: the skeleton and the segmented display model in link coordinates."""
    links = tuple(
        LinkSpec(lk.name, lk.parent, lk.joint_m, lk.axis, lk.length_m, lk.radius_m) for lk in skeleton.links
    )
    return ModelPacket(
        epoch=epoch,
        site=site,
        fps=fps,
        raw_bytes_per_frame=raw_bytes,
        links=links,
        point_link=m.link.astype(np.uint8),
        points_link=m.points_link.astype(np.float32),
        colors=m.colors,
        normals_link=m.normals_link.astype(np.float32),
    )


def shared_model(packet: ModelPacket) -> SkeletonModel:
    """The decoder's (and the encoder's) view of the model: exactly what the packet carries."""
    skel = Skeleton(
        tuple(
            Link(lk.name, lk.parent, np.asarray(lk.joint_m), np.asarray(lk.axis), lk.length_m, lk.radius_m)
            for lk in packet.links
        )
    )
    return SkeletonModel.create(skel, packet.point_link, packet.points_link, packet.colors)


def fill_empty(color: np.ndarray, seen: np.ndarray, box: int = 5) -> np.ndarray:
    """(H, W, 3) uint8 with the cells not `seen` set to the mean of the seen cells in the `box` x
    `box` cells around them (where there are none: the mean of all seen cells): the OpenCV reference
    of the compiled `residuals.fill_unseen`, which the packer uses. The decoder never
    reads those cells; a smooth image codes smaller and rings less into the seen cells (measured on
    the default capture, JPEG q 90 4:4:4: 40 KB at RMSE 6.2 per frame, against 54 KB at 8.1 with
    the empty cells left flat)."""
    if seen.all() or not seen.any():
        return color
    known = seen.astype(np.float32)
    w = np.dstack([color.astype(np.float32) * known[..., None], known])
    sm = cv2.blur(w, (box, box), borderType=cv2.BORDER_REPLICATE)  # colour x known, and known
    den = sm[..., 3:]
    fill = sm[..., :3] / np.maximum(den, 1e-6)
    fill = np.where(den > 1e-6, fill, w[..., :3].sum(axis=(0, 1)) / known.sum())
    return np.where(seen[..., None], color, np.clip(np.rint(fill), 0, 255).astype(np.uint8))


def residual_maps(
    res: list[Residual | None], depth_codec: str, color_codec: str, offset_codec: str = "zsparse"
) -> tuple[ResidualMap, ...]:
    """One depth, colour and offset map per link (the maps of protocol versions <= 3)."""
    out = []
    dc, cc = map_codec(depth_codec), map_codec(color_codec)
    oc = map_codec(offset_codec) if offset_codec else None
    for i, r in enumerate(res):
        if r is None:
            continue
        h, w = r.depth.shape
        out.append(ResidualMap(i, "depth", dc.name, h, w, "<i2", 1, r.depth_step_m, dc.encode(r.depth)))
        col = fill_unseen(r.color, r.depth != NO_DATA) if r.absolute_color else r.color
        out.append(ResidualMap(i, "color", cc.name, h, w, "|u1", 3, 1.0, cc.encode(col)))
        if oc is not None and r.offset is not None:
            out.append(ResidualMap(i, "offset", oc.name, h, w, "|u1", 1, 1.0, oc.encode(r.offset)))
    return tuple(out)


def atlas_maps(
    atlas: Atlas, depth_codec: str, color_codec: str, offset_codec: str = "zsparse"
) -> tuple[ResidualMap, ...]:
    """Every link's maps as one depth, one colour and one offset map (ATLAS_LINK): three codec
    calls a frame instead of three a link, and one deflate context over all links."""
    dc, cc = map_codec(depth_codec), map_codec(color_codec)
    h, w = atlas.depth.shape
    col = fill_unseen(atlas.color, atlas.depth != NO_DATA)
    out = [
        ResidualMap(ATLAS_LINK, "depth", dc.name, h, w, "<i2", 1, atlas.depth_step_m, dc.encode(atlas.depth)),
        ResidualMap(ATLAS_LINK, "color", cc.name, h, w, "|u1", 3, 1.0, cc.encode(col)),
    ]
    if offset_codec and atlas.offset is not None:
        oc = map_codec(offset_codec)
        out.append(ResidualMap(ATLAS_LINK, "offset", oc.name, h, w, "|u1", 1, 1.0, oc.encode(atlas.offset)))
    return tuple(out)


def decode_residuals(packet: FramePacket, n_links: int) -> list[Residual | None] | Atlas | Delta | None:
    """The packet's residual maps: an Atlas (version 4's one map per channel for all links), a
    Delta (version 6's delta frame), or per link (None for links without maps); None for a packet
    without any."""
    atlas = [rm for rm in packet.residuals if rm.link == ATLAS_LINK]
    if atlas and any(rm.channel == "delta" for rm in atlas):
        return _decode_delta(atlas)
    if atlas:
        return _decode_atlas(atlas)
    if not packet.residuals:
        return None
    return _decode_per_link(packet, n_links)


def _decode_map(rm: ResidualMap) -> np.ndarray:
    shape = (rm.height, rm.width) if rm.channels == 1 else (rm.height, rm.width, rm.channels)
    return map_codec(rm.codec).decode(rm.data, shape, rm.dtype)


def _decode_atlas(maps: list[ResidualMap]) -> Atlas:
    by = {rm.channel: rm for rm in maps}
    if "depth" not in by:
        raise ValueError("an atlas of residual maps without its depth map")
    depth = _decode_map(by["depth"]).astype(np.int16, copy=False)
    color = _decode_map(by["color"]).astype(np.uint8, copy=False) if "color" in by else None
    offset = _decode_map(by["offset"]).astype(np.uint8, copy=False) if "offset" in by else None
    if color is None:
        color = np.full((*depth.shape, 3), 128, np.uint8)
    for name, g in (("color", color), ("offset", offset)):
        if g is not None and g.shape[:2] != depth.shape:
            raise ValueError(f"atlas: {name} map {g.shape[:2]} does not match its depth map {depth.shape}")
    return Atlas(depth, color, offset, by["depth"].scale)


def _decode_delta(maps: list[ResidualMap]) -> Delta:
    if len(maps) != 1 or maps[0].codec != DELTA_CODEC.name:
        got = ", ".join(f"{rm.channel} ({rm.codec})" for rm in maps)
        raise ValueError(f"a delta frame's maps are one {DELTA_CODEC.name} delta map, not {got}")
    rm = maps[0]
    depth, offset, color = DELTA_CODEC.decode(rm.data, (rm.height, rm.width))
    return Delta(depth, offset, color, rm.scale)


def _decode_per_link(packet: FramePacket, n_links: int) -> list[Residual | None]:
    depth: dict[int, tuple[np.ndarray, float]] = {}
    color: dict[int, np.ndarray] = {}
    offset: dict[int, np.ndarray] = {}
    for rm in packet.residuals:
        grid = _decode_map(rm)
        if rm.channel == "depth":
            depth[rm.link] = (grid, rm.scale)
        elif rm.channel == "color":
            color[rm.link] = grid
        else:
            offset[rm.link] = grid
    out: list[Residual | None] = [None] * n_links
    for i, (d, step) in depth.items():
        col = color.get(i, np.full((*d.shape, 3), 128, np.uint8))
        off = offset.get(i)
        for name, g in (("color", col), ("offset", off)):
            if g is not None and g.shape[:2] != d.shape:
                raise ValueError(f"link {i}: {name} map {g.shape[:2]} does not match its depth map {d.shape}")
        # Since protocol version 3 colour maps hold the cells' mean colours (not a difference).
        out[i] = Residual(
            d.astype(np.int16),
            col.astype(np.uint8),
            step,
            None if off is None else off.astype(np.uint8),
            absolute_color=True,
        )
    return out


def delta_maps(
    depth: np.ndarray, offset: np.ndarray, color: np.ndarray, depth_step_m: float
) -> tuple[ResidualMap, ...]:
    """A delta frame's one map (`skelcomp_core.codec.temporal.predict`'s depth codes with KEEP
    cells, the new depths' offsets and the new colours, as `protocol.mapcodec.DeltaCodec`)."""
    h, w = depth.shape
    data = DELTA_CODEC.encode(depth, offset, color)
    return (ResidualMap(ATLAS_LINK, "delta", DELTA_CODEC.name, h, w, "<i2", 1, depth_step_m, data),)


@dataclass(frozen=True)
class Delta:
    """A delta frame's decoded maps (see `delta_maps`)."""

    depth: np.ndarray  # (rows, cols) int16 with KEEP cells
    offset: np.ndarray  # (rows, cols) uint8, OFFSET_NONE where the depth is kept or not seen
    color: np.ndarray  # (rows, cols) uint32, NONE32 where the colour is kept or not seen
    depth_step_m: float


class FramePacker:
    """Frame packets from fitted poses: the residual half of the encoder.

    It needs only the model packet (the codec is rebuilt from exactly what the decoder gets), so the
    live encoder can run it in a worker process beside the tracker. With `cfg.keyframe_every` > 1 it
    sends a keyframe every that many frames, and between them delta frames against what the decoder
    holds; `pack(keyframe=True)` forces one (a decoder asked), and so does any break in the chain: a
    frame number that does not follow the last one packed, another level, a frame without residuals.
    """

    def __init__(self, model: ModelPacket, cfg: CompressConfig) -> None:
        self.cfg = cfg
        self.epoch = model.epoch
        self.codec = Codec(shared_model(model), offsets=bool(cfg.offset_codec))
        self._held: Held | None = None  # what the decoder holds after the last frame packed
        self._held_at = (-1, -1, -1.0)  # that frame's (epoch, seq, level)
        self._since_key = 0  # frames packed since the last keyframe
        self.keyframes = 0
        self.deltas = 0

    def pack(
        self,
        T_world_link: np.ndarray,
        seq: int,
        capture_time_s: float,
        level: float,
        degraded: bool = False,
        residual_points: np.ndarray | None = None,
        residual_colors: np.ndarray | None = None,
        labels: np.ndarray | None = None,
        keyframe: bool = False,
    ) -> tuple[FramePacket, float]:
        """The packet of one frame at `level`, with residual grids sampled from the (N, 3) world
        points and (N, 3) uint8 colours given (their link labels when already segmented under these
        poses); returns (packet, ms)."""
        t0 = time.perf_counter()
        # The poses exactly as the decoder will see them (quantized on the wire), so that the residuals
        # are taken against the same moved model the decoder rebuilds.
        poses = snap_poses("poses", T_world_link)
        maps: tuple[ResidualMap, ...] = ()
        flags = int(FrameFlags.DEGRADED) if degraded else 0
        held, self._held = self._held, None
        if level > 0 and residual_points is not None and residual_colors is not None:
            T = poses.astype(np.float64)
            cfg = self.cfg
            if labels is not None and cfg.segment_reach_m != cfg.tracker.segment_max_dist_m:
                labels = None  # the tracker's labels stop short of the codec's reach
            atlas = self.codec.residual_atlas(
                T, residual_points, residual_colors, level, labels, cfg.segment_reach_m
            )
            if atlas is not None:
                follows = self._held_at == (self.epoch, (seq - 1) % 2**32, level)
                if (
                    held is not None
                    and atlas.offset is not None
                    and follows
                    and not keyframe
                    and self._since_key + 1 < cfg.keyframe_every
                ):
                    depth, offset, color, self._held = predict(
                        atlas.depth, atlas.color, atlas.offset, held, cfg.hold_depth, cfg.hold_color
                    )
                    maps = delta_maps(depth, offset, color, atlas.depth_step_m)
                    flags |= int(FrameFlags.DELTA)
                    self._since_key += 1
                    self.deltas += 1
                else:
                    maps = atlas_maps(atlas, cfg.depth_codec, cfg.color_codec, cfg.offset_codec)
                    if cfg.keyframe_every > 1 and atlas.offset is not None:
                        self._held = Held.of_keyframe(atlas.depth, atlas.color, atlas.offset)
                    self._since_key = 0
                    self.keyframes += 1
        self._held_at = (self.epoch, seq, level)
        fp = FramePacket(
            epoch=self.epoch,
            seq=seq,
            capture_time_s=capture_time_s,
            poses=poses,
            residual_level=level,
            flags=flags,
            residuals=maps,
        )
        return fp, 1e3 * (time.perf_counter() - t0)


class StreamEncoder:
    """One site's encoder state: the tracker, the shared model and its codec.

    ``StreamEncoder(skeleton, dense, ...)`` builds the model from the first fused frame (at the model
    stride, with normals); :meth:`encode` then turns each later fused frame into a :class:`FramePacket`.
    The live encoder service and ``skelcomp compress`` both drive this class, so they stay identical.
    """

    def __init__(
        self,
        skeleton: Skeleton,
        dense: FusedCloud,
        *,
        raw_bytes_per_frame: int,
        fps: float,
        cfg: CompressConfig,
        epoch: int = 1,
    ) -> None:
        self.cfg = cfg
        self.level = cfg.level
        self.tracker = Tracker(skeleton, dense, cfg.tracker)
        # The decoder re-animates a denser model than the tracker needs: the whole first frame at the
        # model stride (the tracker keeps only a share of it).
        display = build_model(
            dense, self.tracker.poses, self.tracker.shapes, cfg.display_fraction,
            segment_max_dist_m=cfg.segment_reach_m,
        )  # fmt: skip
        self.model = model_packet(
            skeleton, display, epoch=epoch, site=cfg.site, fps=fps, raw_bytes=raw_bytes_per_frame
        )
        self.packer = FramePacker(self.model, cfg)

    @property
    def epoch(self) -> int:
        return self.model.epoch

    def set_epoch(self, epoch: int) -> None:
        """Renumber the stream (a restarted encoder whose model differs from the last one sent)."""
        self.model = replace(self.model, epoch=epoch)
        self.packer.epoch = epoch

    def encode(
        self,
        cloud: FusedCloud,
        seq: int,
        capture_time_s: float,
        missing_clusters: tuple[str, ...] = (),
        residual_cloud: FusedCloud | None = None,
    ) -> tuple[FramePacket, TrackResult, float]:
        """Track one fused frame and pack it; returns (packet, track result, residual-encode ms).

        ``residual_cloud``: the same frame fused at ``cfg.residual_stride`` (denser than the
        tracker's input) to sample the residual grids from; without it they come from ``cloud``.
        """
        res = self.tracker.track(cloud, missing_clusters)
        fp, ms = self.pack(cloud, res, seq, capture_time_s, residual_cloud=residual_cloud)
        return fp, res, ms

    def pack(
        self,
        cloud: FusedCloud,
        res: TrackResult,
        seq: int,
        capture_time_s: float,
        level: float | None = None,
        residual_cloud: FusedCloud | None = None,
        keyframe: bool = False,
    ) -> tuple[FramePacket, float]:
        """Pack an already tracked frame at ``level`` (default: the encoder's); returns (packet, ms).
        ``keyframe`` forces a keyframe (see FramePacker).

        The motion does not depend on the residual level, so one tracking result can be packed at
        several levels (``skelcomp evaluate`` does). ``residual_cloud`` as in :meth:`encode`; it is
        segmented onto the fitted skeleton here (counted in the ms).
        """
        level = self.level if level is None else level
        if residual_cloud is None:
            # The tracker already segmented this cloud under its final poses: reuse it.
            src, labels = cloud, res.labels
        else:
            src, labels = residual_cloud, None
        return self.packer.pack(
            res.T_world_link, seq, capture_time_s, level, res.degraded, src.points_world, src.colors, labels,
            keyframe,
        )  # fmt: skip


class StreamDecoder:
    """The remote side: holds the newest model packet and rebuilds frames of its epoch.

    Delta frames (FrameFlags.DELTA) apply to what the frames since the last keyframe left held; a
    delta frame that does not follow the last frame decoded (one was lost, or came out of order) is
    shown as rigid motion alone, and so is every one after it until a keyframe: `stale` counts them,
    and `wants_keyframe` is set until one arrives (the live decoder asks the sender for one).
    """

    def __init__(self) -> None:
        self.model: ModelPacket | None = None
        self._codec: Codec | None = None
        self._held: Held | None = None
        self._held_at = (-1, -1, -1.0)  # (epoch, seq, level) of the frame that left `_held`
        self.stale = 0
        self.wants_keyframe = False

    @property
    def epoch(self) -> int | None:
        return None if self.model is None else self.model.epoch

    def set_model(self, packet: ModelPacket) -> None:
        self.model = packet
        self._codec = Codec(shared_model(packet))
        self._held = None

    def decode(self, packet: FramePacket) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) float32 world points and (N, 3) uint8 colours; ValueError without a matching model."""
        if self.model is None or self._codec is None:
            raise ValueError(f"frame {packet.seq} arrived before any model")
        if packet.epoch != self.model.epoch:
            raise ValueError(
                f"frame {packet.seq} is of epoch {packet.epoch}, the model of {self.model.epoch}"
            )
        maps = self._residuals(packet)
        return self._codec.reconstruct(packet.poses.astype(np.float64), maps, packet.residual_level)

    def follow(self, packet: FramePacket) -> None:
        """Take in a frame without rebuilding it: only what it leaves held (a sender's mirror of
        its receivers keeps the delta chain this way between the frames it rebuilds)."""
        if self.model is not None and packet.epoch == self.model.epoch:
            self._residuals(packet)

    def _residuals(self, packet: FramePacket) -> list[Residual | None] | Atlas | None:
        """The frame's residuals as a keyframe's atlas would carry them; None (rigid motion alone)
        for a delta frame the held maps do not lead to."""
        maps = decode_residuals(packet, len(self.model.links) if self.model else 0)
        held, self._held = self._held, None
        at, self._held_at = self._held_at, (packet.epoch, packet.seq, packet.residual_level)
        if not packet.flags & FrameFlags.DELTA:
            if isinstance(maps, Delta):
                raise ValueError(f"frame {packet.seq}: delta maps in a frame not flagged DELTA")
            if isinstance(maps, Atlas) and maps.offset is not None:
                self._held = Held.of_keyframe(maps.depth, maps.color, maps.offset)
            self.wants_keyframe = False  # any frame that is not a delta starts the chain over
            return maps
        if not isinstance(maps, Delta):
            raise ValueError(f"frame {packet.seq} is flagged DELTA without a delta frame's maps")
        if held is None or at != (packet.epoch, (packet.seq - 1) % 2**32, packet.residual_level):
            self.stale += 1
            self.wants_keyframe = True
            return None
        try:
            depth, color, offset, self._held = apply(maps.depth, maps.offset, maps.color, held)
        except ValueError:
            self.wants_keyframe = True
            raise
        return Atlas(depth, color, offset, maps.depth_step_m)
