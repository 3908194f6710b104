"""compress/decompress: a capture through the .skc stream and back."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from protocol import ATLAS_LINK, FramePacket, ModelPacket
from services.stream import CompressConfig, decode_residuals, shared_model
from services.tools.compress import compress, compress_frames, decode_stream
from skelcomp_core.codec.codec import Atlas, Codec
from skelcomp_core.codec.residuals import NO_DATA


@pytest.mark.slow  # about 8 s
def test_stream_file_reconstruction_equals_in_memory(tmp_path: Path, capture_30) -> None:  # type: ignore[no-untyped-def]
    """With lossless map codecs, decoding the file gives exactly what the encoder's own codec
    reconstructs from the residuals it computed."""
    _, cap = capture_30
    cfg = CompressConfig(level=100.0, color_codec="png", frames=4)
    out = tmp_path / "c.skc"
    summary = compress(cap, out, cfg)
    assert summary["frames"] == 4
    expected = []
    codec = None
    for item in compress_frames(cap, cfg):
        if isinstance(item, ModelPacket):
            codec = Codec(shared_model(item))
            n_links = len(item.links)
            continue
        fp, _ = item
        assert isinstance(fp, FramePacket) and codec is not None
        expected.append(codec.reconstruct(fp.poses.astype(np.float64), decode_residuals(fp, n_links), 100.0))
    got = [(p, c) for _, p, c in decode_stream(out)]
    assert len(got) == len(expected) == 4
    for (p1, c1), (p2, c2) in zip(got, expected, strict=True):
        np.testing.assert_array_equal(p1, p2)
        np.testing.assert_array_equal(c1, c2)


def test_motion_only_frames_are_small_and_residuals_resample_the_frame(tmp_path: Path, capture_30) -> None:  # type: ignore[no-untyped-def]
    _, cap = capture_30
    s0 = compress(cap, tmp_path / "m.skc", CompressConfig(level=0.0, frames=3))
    s100 = compress(cap, tmp_path / "r.skc", CompressConfig(level=100.0, frames=3))
    assert s0["frame_bytes_median"] < 1500  # 15 link poses and a header
    assert s100["frame_bytes_median"] > 5 * s0["frame_bytes_median"]
    n0 = [len(p) for _, p, _ in decode_stream(tmp_path / "m.skc")]
    assert len(set(n0)) == 1  # motion only: exactly the model, every frame
    # With residuals, every link is resampled from its grid: one point per cell the frame saw (the
    # frame fused at stride 2 has ~1.1x as many points as the model: a cell holds about 1.5).
    for fp, p, _ in decode_stream(tmp_path / "r.skc"):
        # One atlas per channel holds every link's grid (protocol version 4).
        assert sorted((m.link, m.channel) for m in fp.residuals) == [
            (ATLAS_LINK, "color"), (ATLAS_LINK, "depth"), (ATLAS_LINK, "offset"),
        ]  # fmt: skip
        atlas = decode_residuals(fp, 15)
        assert isinstance(atlas, Atlas)
        seen = int(np.count_nonzero(atlas.depth != NO_DATA))
        assert len(p) == seen
        assert 0.4 * n0[0] < seen < n0[0]


@pytest.mark.slow  # about 5 s
def test_decompress_writes_ply_and_rejects_a_corrupt_stream(tmp_path: Path, capture_30) -> None:  # type: ignore[no-untyped-def]
    _, cap = capture_30
    stream = tmp_path / "s.skc"
    compress(cap, stream, CompressConfig(level=50.0, frames=2))
    out = tmp_path / "ply"
    r = subprocess.run(
        [sys.executable, "-m", "services.cli", "decompress", str(stream), "-o", str(out), "--json"],
        capture_output=True, text=True, check=False,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    files = sorted(out.glob("*.ply"))
    assert [f.name for f in files] == ["frame_000000.ply", "frame_000001.ply"]
    head = files[0].read_bytes()[:300].decode("ascii", errors="replace")
    n = int(head.split("element vertex ")[1].split()[0])
    assert files[0].stat().st_size == head.index("end_header\n") + len("end_header\n") + n * 15
    bad = tmp_path / "bad.skc"
    bad.write_bytes(stream.read_bytes()[:-7])
    r = subprocess.run(
        [sys.executable, "-m", "services.cli", "decompress", str(bad), "-o", str(tmp_path / "x")],
        capture_output=True, text=True, check=False,
    )  # fmt: skip
    assert r.returncode != 0 and "Traceback" not in r.stderr and "bytes present" in r.stderr


def test_fill_empty_keeps_seen_cells_and_smooths_the_rest() -> None:
    from protocol.mapcodec import codec
    from services.stream import fill_empty

    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:48, 0:64]
    color = np.stack([2 * xx + 40, 3 * yy + 20, 0 * xx + 90], axis=2).astype(np.uint8)
    seen = rng.random((48, 64)) < 0.35
    seen[:, 40:] = False  # a wide empty band too
    sparse = np.where(seen[..., None], color, 128).astype(np.uint8)
    filled = fill_empty(sparse, seen)
    np.testing.assert_array_equal(filled[seen], color[seen])
    # The gaps take their neighbourhood's colour: close to the smooth ramp they sit in.
    gaps = ~seen
    gaps[:, 40:] = False
    assert np.median(np.abs(filled[gaps].astype(int) - color[gaps].astype(int))) <= 4
    jpeg = codec("jpeg444")
    assert len(jpeg.encode(filled)) < 0.8 * len(jpeg.encode(sparse))
    np.testing.assert_array_equal(fill_empty(color, np.ones((48, 64), bool)), color)


def test_compiled_residuals_and_rebuild_equal_the_numpy_codec(capture_30) -> None:  # type: ignore[no-untyped-def]
    """On real frames: the compiled frame residuals (segmenting the dense cloud, or with the
    tracker's labels) are the numpy codec's maps exactly, and so is the compiled rebuild."""
    from tests.conftest import encoder_of

    _, cap = capture_30
    cfg = CompressConfig(level=100.0)
    enc = encoder_of(cap, cfg)
    model = shared_model(enc.model)
    fast, ref = Codec(model), Codec(model, compiled=False)
    seen = 0
    for f in (1, 7):
        cloud = cap.fuse(f, stride=4, normals=True)
        res = enc.tracker.track(cloud)
        dense = cap.fuse(f, stride=2)
        for pts, col, labels in (
            (dense.points_world, dense.colors, None),
            (cloud.points_world, cloud.colors, res.labels),
        ):
            a = fast.residuals(res.T_world_link, pts, col, 100.0, labels)
            b = ref.residuals(res.T_world_link, pts, col, 100.0, labels)
            for ra, rb in zip(a, b, strict=True):
                assert (ra is None) == (rb is None)
                if ra is None or rb is None:
                    continue
                np.testing.assert_array_equal(ra.depth, rb.depth)
                np.testing.assert_array_equal(ra.color, rb.color)
                np.testing.assert_array_equal(ra.offset, rb.offset)
                seen += int((ra.depth != NO_DATA).sum())
            for r in (a, [None] * len(a)):
                p1, c1 = fast.reconstruct(res.T_world_link, r, 100.0)
                p2, c2 = ref.reconstruct(res.T_world_link, r, 100.0)
                np.testing.assert_allclose(p1, p2, atol=1e-6)
                np.testing.assert_array_equal(c1, c2)
    assert seen > 10_000


def test_compiled_fill_of_unseen_cells_matches_the_opencv_box_mean() -> None:
    from services.stream import fill_empty
    from skelcomp_core.codec.residuals import fill_unseen

    rng = np.random.default_rng(3)
    color = rng.integers(0, 256, (40, 57, 3), dtype=np.uint8)
    seen = rng.random((40, 57)) < 0.3
    seen[:, 40:] = False  # a wide empty band: cells with no seen cell near them
    a, b = fill_unseen(color, seen), fill_empty(color, seen)
    np.testing.assert_array_equal(a[seen], color[seen])
    assert np.abs(a.astype(int) - b).max() <= 1  # float32 box sums in OpenCV, float64 here


def test_per_link_maps_and_the_atlas_rebuild_the_same_frame(capture_30) -> None:  # type: ignore[no-untyped-def]
    """A decoder reads both layouts of protocol version 4: one map per link and channel, or one
    atlas per channel; with lossless codecs they rebuild the same points. An atlas whose shape is
    not the model's grids' is refused."""
    from protocol import FrameFlags, ResidualMap
    from services.stream import atlas_maps, residual_maps
    from tests.conftest import encoder_of

    _, cap = capture_30
    enc = encoder_of(cap, CompressConfig())
    codec = Codec(shared_model(enc.model))
    cloud, dense = cap.fuser.fuse_pair(list(cap.frame(4).depth_mm), list(cap.frame(4).color_rgb), 4, 2)
    T = enc.tracker.track(cloud).T_world_link
    atlas = codec.residual_atlas(T, dense.points_world, dense.colors, 100.0)
    assert atlas is not None
    packets = [
        FramePacket(1, 0, 0.0, T.astype(np.float32), 100.0, int(FrameFlags(0)), maps)
        for maps in (
            atlas_maps(atlas, "zsparse", "png", "zsparse"),
            residual_maps(atlas.per_link(codec.grids(100.0).table), "zsparse", "png", "zsparse"),
        )
    ]
    (p1, c1), (p2, c2) = (
        codec.reconstruct(fp.poses.astype(np.float64), decode_residuals(fp, 15), 100.0) for fp in packets
    )
    np.testing.assert_array_equal(c1, c2)
    np.testing.assert_allclose(p1, p2, atol=1e-6)
    bad = ResidualMap(ATLAS_LINK, "depth", "raw", 3, 4, "<i2", 1, 0.001, np.zeros((3, 4), np.int16).tobytes())
    with pytest.raises(ValueError, match="grids make"):
        codec.reconstruct(
            T, decode_residuals(FramePacket(1, 0, 0.0, T.astype(np.float32), 100.0, 0, (bad,)), 15), 100.0
        )


@pytest.fixture(scope="module")
def skirt_2(tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    """CMU 01_01 in the synthesizer's skirt (waist to below the knees), 2 frames, default rig, ti noise."""
    from services.tools.synth import SynthConfig, synthesize
    from tests.conftest import require_cmu

    out = tmp_path_factory.mktemp("skirt") / "s2"
    return synthesize(
        SynthConfig(motion=str(require_cmu()), out=out, frames=2, garment="skirt"), progress=False
    )


@pytest.mark.parametrize("level", [0.0, 100.0])
def test_a_skirt_is_surface_the_codec_sends(skirt_2, level: float) -> None:  # type: ignore[no-untyped-def]
    """Loose clothing lies beyond the tracker's segmentation (0.12 m off a cylinder): the display
    model and the residual grids reach farther, so the rebuilt frame has it."""
    from protocol import decode_as, encode
    from services.stream import StreamDecoder
    from tests.conftest import encoder_of

    cap = skirt_2
    missing: dict[float, float] = {}
    for reach in (0.12, 0.30):
        enc = encoder_of(cap, CompressConfig(level=level, segment_reach_m=reach))
        dec = StreamDecoder()
        dec.set_model(decode_as(encode(enc.model), ModelPacket))
        cloud = cap.fuse(1, stride=4, normals=True)
        res = enc.tracker.track(cloud)
        fp, _ = enc.pack(cloud, res, 1, 1 / cap.fps, level=level, residual_cloud=cap.fuse(1, stride=2))
        pts, _ = dec.decode(decode_as(encode(fp), FramePacket))
        ref = cap.fuse(1, stride=2).points_world
        d, _ = cKDTree(pts).query(ref)
        missing[reach] = float(np.mean(d > 0.03))
    assert missing[0.30] < 0.01, missing  # every part of the frame within 3 cm of a rebuilt point
    assert missing[0.12] > 0.2, missing  # the tracker's reach leaves the skirt out (a quarter of it)
