"""Inter-frame residuals: delta frames against what the decoder holds, keyframes, and lost frames."""

from __future__ import annotations

import numpy as np
import pytest

from protocol import FrameFlags, FramePacket, ModelPacket, decode, encode
from services.stream import CompressConfig, Delta, StreamDecoder, decode_residuals
from services.tools.compress import compress_frames
from skelcomp_core.codec.codec import Atlas
from skelcomp_core.codec.residuals import NO_DATA, OFFSET_NONE
from skelcomp_core.codec.temporal import (
    KEEP,
    NONE32,
    Held,
    apply,
    apply_reference,
    pack_colors,
    predict,
    predict_reference,
    unpack_colors,
)
from tests.conftest import encoder_of


def _maps(rng: np.random.Generator, shape: tuple[int, int], seen: float) -> tuple[np.ndarray, ...]:
    depth = rng.integers(-3000, 3000, shape).astype(np.int16)
    depth[rng.random(shape) > seen] = NO_DATA
    color = rng.integers(0, 256, (*shape, 3)).astype(np.uint8)
    offset = rng.integers(0, 0xEF, shape).astype(np.uint8)
    offset[depth == NO_DATA] = OFFSET_NONE
    return depth, color, offset


def test_packed_colors_round_trip_and_never_read_as_none() -> None:
    rng = np.random.default_rng(0)
    _, color, _ = _maps(rng, (40, 50), 1.0)
    packed = pack_colors(color)
    assert not (packed == NONE32).any()
    np.testing.assert_array_equal(unpack_colors(packed), color)


def test_a_delta_frame_rebuilds_every_cell_within_the_hold_tolerances() -> None:
    """Kept depths and colours are within (depth_tol, color_tol) of this frame's values, new ones
    exact (a new depth with its offset), and the decoder's held maps after `apply` are exactly the
    encoder's after `predict`."""
    rng = np.random.default_rng(1)
    shape = (64, 96)
    d0, c0, o0 = _maps(rng, shape, 0.7)
    held_enc = held_dec = Held.of_keyframe(d0, c0, o0)
    for _ in range(6):
        # The next frame: most cells move a little, some a lot, some appear or vanish.
        d1 = np.where(d0 == NO_DATA, rng.integers(-3000, 3000, shape), d0 + rng.integers(-12, 13, shape))
        d1 = d1.astype(np.int16)
        d1[rng.random(shape) > 0.75] = NO_DATA
        c1 = np.clip(c0.astype(int) + rng.integers(-20, 21, c0.shape), 0, 255).astype(np.uint8)
        o1 = np.where(d1 == NO_DATA, OFFSET_NONE, rng.integers(0, 0xEF, shape)).astype(np.uint8)
        dd, do, dc, held_enc = predict(d1, c1, o1, held_enc, 8, 16)
        depth, color, offset, held_dec = apply(dd, do, dc, held_dec)
        seen = d1 != NO_DATA
        new_d = seen & (dd != KEEP)
        new_c = dc != NONE32
        for new in (new_d, new_c):  # both kinds occur, and are decided apart
            assert 0.2 < new.sum() / seen.sum() < 0.8
        assert (new_d != new_c)[seen].mean() > 0.2
        np.testing.assert_array_equal(depth == NO_DATA, ~seen)  # exactly the cells seen now
        np.testing.assert_array_equal(offset == OFFSET_NONE, ~seen)
        assert np.abs(depth[seen].astype(int) - d1[seen]).max() <= 8
        assert np.abs(color[seen].astype(int) - c1[seen]).max() <= 16
        np.testing.assert_array_equal(depth[new_d], d1[new_d])
        np.testing.assert_array_equal(offset[new_d], o1[new_d])
        np.testing.assert_array_equal(color[new_c], c1[new_c])
        for a, b in zip(
            (held_enc.depth, held_enc.color, held_enc.offset, held_enc.known),
            (held_dec.depth, held_dec.color, held_dec.offset, held_dec.known),
            strict=True,
        ):
            np.testing.assert_array_equal(a, b)
        d0, c0 = d1, c1


def test_a_delta_frame_that_does_not_fit_the_held_maps_is_refused() -> None:
    rng = np.random.default_rng(2)
    d0, c0, o0 = _maps(rng, (20, 30), 0.5)
    held = Held.of_keyframe(d0, c0, o0)
    dd, do, dc, _ = predict(d0, c0, o0, held, 8, 16)
    seen = d0 != NO_DATA
    assert (dd[seen] == KEEP).all() and (dc == NONE32).all()  # an unchanged frame keeps every cell
    bad = dd.copy()
    bad[~seen] = KEEP  # keeps cells the keyframe never sent
    with pytest.raises(ValueError, match="never sent"):
        apply(bad, do, dc, held)
    bad = dd.copy()
    bad[seen] = 5  # new depths without their offsets
    with pytest.raises(ValueError, match="offsets"):
        apply(bad, do, dc, held)
    bad_c = np.where(seen, NONE32, np.uint32(0x10203)).astype(np.uint32)  # colours of unseen cells
    with pytest.raises(ValueError, match="does not see"):
        apply(dd, do, bad_c, held)
    with pytest.raises(ValueError, match="cells"):
        apply(dd[:10], do[:10], dc[:10], held)


def _same_held(a: Held, b: Held) -> None:
    pairs = zip((a.depth, a.color, a.offset, a.known), (b.depth, b.color, b.offset, b.known), strict=True)
    for x, y in pairs:
        assert x.dtype == y.dtype
        np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize("tols", [(0, 0), (8, 16), (40, 255)])
def test_the_compiled_kernels_give_exactly_the_numpy_reference(tols: tuple[int, int]) -> None:
    """`predict` and `apply` (one compiled pass) against the numpy versions, cell for cell: cells
    that appear, vanish, stay, a depth code equal to KEEP, and read-only inputs (decoded packets)."""
    rng = np.random.default_rng(5)
    shape = (48, 70)
    d0, c0, o0 = _maps(rng, shape, 0.6)
    held = held_ref = Held.of_keyframe(d0, c0, o0)
    for _ in range(4):
        d1 = np.where(rng.random(shape) < 0.5, d0, d0 + rng.integers(-30, 31, shape)).astype(np.int16)
        d1[rng.random(shape) > 0.7] = NO_DATA
        d1[0, :3] = KEEP  # a real code that would read as KEEP
        c1 = np.clip(c0.astype(int) + rng.integers(-30, 31, c0.shape) * (rng.random(c0.shape) < 0.5), 0, 255)
        c1 = c1.astype(np.uint8)
        o1 = np.where(d1 == NO_DATA, OFFSET_NONE, rng.integers(0, 0xEF, shape)).astype(np.uint8)
        for a in (d1, c1, o1):
            a.flags.writeable = False
        got, want = predict(d1, c1, o1, held, *tols), predict_reference(d1, c1, o1, held_ref, *tols)
        for x, y in zip(got[:3], want[:3], strict=True):
            assert x.dtype == y.dtype
            np.testing.assert_array_equal(x, y)
        _same_held(got[3], want[3])
        dec, dec_ref = apply(*got[:3], held), apply_reference(*want[:3], held_ref)
        for x, y in zip(dec[:3], dec_ref[:3], strict=True):
            assert x.dtype == y.dtype
            np.testing.assert_array_equal(x, y)
        _same_held(dec[3], dec_ref[3])
        _same_held(dec[3], got[3])
        held, held_ref, d0, c0 = got[3], want[3], d1, c1


def test_the_zdelta_codec_round_trips_a_delta_frame_and_refuses_a_corrupt_one() -> None:
    """`zdelta` carries predict's three maps exactly, in fewer bytes than three zsparse maps, and a
    corrupt or misshapen block is one InvalidField."""
    import zlib

    from protocol.errors import InvalidField
    from protocol.mapcodec import DELTA, DELTA_KEEP, DELTA_NO_DATA, DELTA_NONE32, DELTA_OFFSET_NONE, codec

    assert (DELTA_KEEP, DELTA_NO_DATA, DELTA_NONE32, DELTA_OFFSET_NONE) == (
        KEEP,
        NO_DATA,
        NONE32,
        OFFSET_NONE,
    )
    rng = np.random.default_rng(6)
    shape = (70, 90)
    d0, c0, o0 = _maps(rng, shape, 0.5)
    held = Held.of_keyframe(d0, c0, o0)
    d1 = np.where(rng.random(shape) < 0.5, d0, d0 + rng.integers(-30, 31, shape)).astype(np.int16)
    d1[rng.random(shape) > 0.6] = NO_DATA
    c1 = np.clip(c0.astype(int) + rng.integers(-30, 31, c0.shape), 0, 255).astype(np.uint8)
    o1 = np.where(d1 == NO_DATA, OFFSET_NONE, rng.integers(0, 0xEF, shape)).astype(np.uint8)
    maps = predict(d1, c1, o1, held, 8, 16)[:3]
    data = DELTA.encode(*maps)
    for got, want in zip(DELTA.decode(data, shape), maps, strict=True):
        assert got.dtype == want.dtype
        np.testing.assert_array_equal(got, want)
    zs = codec("zsparse")
    assert len(data) < sum(len(zs.encode(m)) for m in maps)
    raw = zlib.decompress(data)
    for bad, needle in (
        (data[:-3], "zlib|end"),
        (b"not zlib", "zlib"),
        (zlib.compress(raw[:-1]), "end inside"),
        (zlib.compress(raw + b"\0"), "after its colours"),
    ):
        with pytest.raises(InvalidField, match=needle):
            DELTA.decode(bad, shape)
    with pytest.raises(InvalidField):
        DELTA.decode(data, (70, 89))  # another grid's block
    bad_o = maps[1].copy()
    bad_o[maps[0] == KEEP] = 3  # an offset for a kept depth
    with pytest.raises(InvalidField, match="offsets only"):
        DELTA.encode(maps[0], bad_o, maps[2])


# -- the stream: FramePacker and StreamDecoder on a tracked capture ------------------------------------


@pytest.fixture(scope="module")
def streams(capture_30):  # type: ignore[no-untyped-def]
    """The first 12 frames at level 100, intra and with a keyframe every 5 frames (same tracking)."""
    _, cap = capture_30
    out = {}
    for every in (1, 5):
        cfg = CompressConfig(level=100.0, frames=12, keyframe_every=every)
        items = list(compress_frames(cap, cfg, init="truth"))
        model = items[0]
        assert isinstance(model, ModelPacket)
        # Through the wire: what a decoder gets.
        packets = [decode(encode(fp)) for fp, _ in items[1:]]
        assert all(isinstance(p, FramePacket) for p in packets)
        out[every] = (model, packets)
    return out


def _decoded(model: ModelPacket, packets: list[FramePacket]) -> tuple[StreamDecoder, list]:  # type: ignore[type-arg]
    dec = StreamDecoder()
    dec.set_model(model)
    return dec, [dec.decode(p) for p in packets]


@pytest.mark.slow  # about 15 s (tracking 12 frames twice)
def test_keyframes_every_n_frames_and_delta_frames_are_smaller(streams) -> None:  # type: ignore[no-untyped-def]
    _, intra = streams[1]
    _, inter = streams[5]
    assert [bool(p.flags & FrameFlags.DELTA) for p in intra] == [False] * 12
    # Frame 0, 5 and 10 are keyframes.
    assert [bool(p.flags & FrameFlags.DELTA) for p in inter] == [i % 5 != 0 for i in range(12)]
    for p in inter:
        assert isinstance(decode_residuals(p, 15), Delta if p.flags & FrameFlags.DELTA else Atlas)
    # The keyframes are the intra frames, byte for byte (same poses, same maps).
    for i in (0, 5, 10):
        assert encode(inter[i]) == encode(intra[i])
    delta = np.median([len(encode(p)) for p in inter if p.flags & FrameFlags.DELTA])
    key = np.median([len(encode(p)) for p in intra])
    assert delta < 0.9 * key


@pytest.mark.slow
def test_delta_frames_rebuild_the_intra_picture_within_the_hold_tolerance(streams) -> None:  # type: ignore[no-untyped-def]
    model, intra = streams[1]
    _, inter = streams[5]
    _, want = _decoded(model, intra)
    dec, got = _decoded(model, inter)
    assert dec.stale == 0 and not dec.wants_keyframe
    for i, ((p1, c1), (p2, c2)) in enumerate(zip(got, want, strict=True)):
        # One point per seen cell in both; a kept cell's point is within the depth tolerance (8 mm,
        # plus the sub-cell offset the held values carry) of the intra frame's.
        assert len(p1) == len(p2), i
        if i % 5 == 0:
            np.testing.assert_array_equal(p1, p2)
            np.testing.assert_array_equal(c1, c2)
        else:
            err = np.linalg.norm(p1.astype(np.float64) - p2, axis=1)
            assert np.median(err) < 0.002 and err.max() < 0.05, i


@pytest.mark.slow
def test_a_lost_frame_shows_rigid_motion_until_the_next_keyframe(streams) -> None:  # type: ignore[no-untyped-def]
    """Frame 2 is dropped: frames 3 and 4 are shown as the motion-only picture (never a stale grid),
    the decoder asks for a keyframe, and frame 5 (a keyframe) is exact again."""
    model, inter = streams[5]
    _, full = _decoded(model, inter)
    dec = StreamDecoder()
    dec.set_model(model)
    kept = [p for p in inter if p.seq != 2]
    got = {p.seq: dec.decode(p) for p in kept[:3]}  # frames 0, 1, 3
    assert dec.stale == 1 and dec.wants_keyframe
    got[4] = dec.decode(kept[3])
    assert dec.stale == 2 and dec.wants_keyframe
    motion = StreamDecoder()
    motion.set_model(model)
    for seq in (3, 4):
        p = inter[seq]
        rigid = motion.decode(FramePacket(p.epoch, p.seq, p.capture_time_s, p.poses, 0.0, 0, ()))
        np.testing.assert_array_equal(got[seq][0], rigid[0])
        np.testing.assert_array_equal(got[seq][1], rigid[1])
        assert len(got[seq][0]) != len(full[seq][0])
    for p in kept[4:]:
        got[p.seq] = dec.decode(p)
    assert not dec.wants_keyframe and dec.stale == 2
    for seq in range(5, 12):
        np.testing.assert_array_equal(got[seq][0], full[seq][0])
        np.testing.assert_array_equal(got[seq][1], full[seq][1])
    np.testing.assert_array_equal(got[1][0], full[1][0])


@pytest.mark.slow
def test_the_packer_sends_a_keyframe_when_asked_and_after_a_gap(capture_30) -> None:  # type: ignore[no-untyped-def]
    _, cap = capture_30
    cfg = CompressConfig(level=100.0, keyframe_every=100)
    enc = encoder_of(cap, cfg)
    cloud = cap.fuse(1, stride=cfg.input_stride, normals=True)
    res = enc.tracker.track(cloud)
    pk = enc.packer
    args = (res.T_world_link, 0.0, 100.0, False, cloud.points_world, cloud.colors, res.labels)

    def delta(seq: int, **kw: bool) -> bool:
        fp, _ = pk.pack(res.T_world_link, seq, *args[1:], **kw)
        return bool(fp.flags & FrameFlags.DELTA)

    assert [delta(0), delta(1), delta(2)] == [False, True, True]
    assert [delta(3, keyframe=True), delta(4)] == [False, True]
    assert [delta(6), delta(7)] == [False, True]  # seq 5 never packed: a gap
    fp, _ = pk.pack(res.T_world_link, 8, 0.0, 50.0, False, cloud.points_world, cloud.colors, res.labels)
    assert not fp.flags & FrameFlags.DELTA  # another level
    assert (pk.keyframes, pk.deltas) == (4, 4)
