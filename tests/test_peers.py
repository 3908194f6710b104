"""The peer codecs of `skelcomp evaluate`: RVL against its published algorithm, lossless depth exact."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from services.tools.peers import (
    CURVES,
    DRACO_QUANT_BITS,
    LOSSY_DEPTH,
    DracoPeer,
    H264Peer,
    RvlPeer,
    YangPeer,
    curve_methods,
    depth_from_10bit,
    depth_to_10bit,
    make_peer,
    rvl_decode,
    rvl_encode,
)

# --------------------------------------------------------------------------------------------------
# RVL: a literal port of Wilson's reference C code (CompressRVL / DecompressRVL, 2017) as the oracle
# --------------------------------------------------------------------------------------------------


def _wilson_compress(pixels: list[int]) -> bytes:
    words: list[int] = []
    state = {"word": 0, "nibbles": 0}

    def vle(value: int) -> None:
        while True:
            nibble = value & 0x7
            value >>= 3
            if value:
                nibble |= 0x8
            state["word"] = ((state["word"] << 4) | nibble) & 0xFFFFFFFF
            state["nibbles"] += 1
            if state["nibbles"] == 8:
                words.append(state["word"])
                state["word"], state["nibbles"] = 0, 0
            if not value:
                break

    i, n, previous = 0, len(pixels), 0
    while i != n:
        zeros = 0
        while i != n and not pixels[i]:
            i, zeros = i + 1, zeros + 1
        vle(zeros)
        nonzeros = 0
        j = i
        while j != n and pixels[j]:
            j, nonzeros = j + 1, nonzeros + 1
        vle(nonzeros)
        for _ in range(nonzeros):
            current = pixels[i]
            i += 1
            delta = current - previous
            vle((delta << 1) ^ (delta >> 31))
            previous = current
    if state["nibbles"]:
        words.append((state["word"] << 4 * (8 - state["nibbles"])) & 0xFFFFFFFF)
    return np.array(words, dtype="<u4").tobytes()


def _wilson_decompress(data: bytes, num_pixels: int) -> list[int]:
    words = list(np.frombuffer(data, dtype="<u4").astype(np.int64))
    st = {"pos": 0, "word": 0, "nibbles": 0}

    def vle() -> int:
        value, bits = 0, 29
        while True:
            if not st["nibbles"]:
                st["word"] = int(words[st["pos"]])
                st["pos"] += 1
                st["nibbles"] = 8
            nibble = st["word"] & 0xF0000000
            value |= ((nibble << 1) & 0xFFFFFFFF) >> bits
            st["word"] = (st["word"] << 4) & 0xFFFFFFFF
            st["nibbles"] -= 1
            bits -= 3
            if not nibble & 0x80000000:
                return value

    out: list[int] = []
    previous, left = 0, num_pixels
    while left:
        zeros = vle()
        left -= zeros
        out += [0] * zeros
        nonzeros = vle()
        left -= nonzeros
        for _ in range(nonzeros):
            positive = vle()
            previous += (positive >> 1) ^ -(positive & 1)
            out.append(previous)
    return out


def test_rvl_hand_computed_bit_layout() -> None:
    # [0, 0, 5, 7, 0]: VLE(2 zeros) = 2, VLE(2 non-zeros) = 2, zigzag(5) = 10 = 0b1_010 -> nibbles
    # 0xA (010 + continuation), 0x1; zigzag(7 - 5) = 4; then VLE(1 zero) = 1, VLE(0 non-zeros) = 0.
    # Seven nibbles 2 2 A 1 4 1 0, first in the top of the word, padded: 0x22A14100, little-endian.
    assert rvl_encode(np.array([0, 0, 5, 7, 0], np.uint16)) == bytes([0x00, 0x41, 0xA1, 0x22])
    # [3, 1]: an empty zero run first (0), 2 non-zeros, zigzag(3) = 6, zigzag(-2) = 3 -> 0x02630000.
    assert rvl_encode(np.array([3, 1], np.uint16)) == bytes([0x00, 0x00, 0x63, 0x02])
    # [4000] (4 m): zigzag = 8000 = octal 17500 -> 3-bit groups 0, 0, 5, 7, 1 least significant first:
    # nibbles 0 1 | 8 8 D F 1 -> 0x0188DF10.
    assert rvl_encode(np.array([4000], np.uint16)) == bytes([0x10, 0xDF, 0x88, 0x01])
    for arr in ([0, 0, 5, 7, 0], [3, 1], [4000]):
        a = np.array(arr, np.uint16)
        assert np.array_equal(rvl_decode(rvl_encode(a), a.shape), a)


def test_rvl_matches_the_reference_code_both_ways() -> None:
    rng = np.random.default_rng(7)
    for trial in range(12):
        h, w = int(rng.integers(1, 30)), int(rng.integers(1, 40))
        img = rng.integers(300, 6000, size=(h, w)).astype(np.uint16)
        img[rng.random((h, w)) < [0.0, 0.3, 0.7, 1.0][trial % 4]] = 0  # none, some, most, all zero
        ours = rvl_encode(img)
        assert ours == _wilson_compress([int(v) for v in img.reshape(-1)])
        assert _wilson_decompress(ours, img.size) == [int(v) for v in img.reshape(-1)]
        assert np.array_equal(rvl_decode(ours, img.shape), img)


def test_rvl_rejects_truncated_and_overlong_streams() -> None:
    img = np.array([[0, 0, 1200, 1210, 1190, 0, 0, 0, 900]], np.uint16)
    data = rvl_encode(img)
    with pytest.raises(ValueError):
        rvl_decode(data[:-4], img.shape)
    with pytest.raises(ValueError):
        rvl_decode(data[:-1], img.shape)
    with pytest.raises(ValueError, match="overruns"):
        rvl_decode(data, (1, 4))
    with pytest.raises(ValueError, match="after its 5 pixels"):
        rvl_decode(data, (1, 5))


# --------------------------------------------------------------------------------------------------
# The peers on real capture frames
# --------------------------------------------------------------------------------------------------


def test_lossless_depth_peers_are_exact_and_colour_is_close(capture_30) -> None:  # type: ignore[no-untyped-def]
    _, cap = capture_30
    fuser = cap.fuser
    peers = [YangPeer(fuser, 2), RvlPeer(fuser, 2), H264Peer(fuser, 2)]
    for i in range(3):  # H.264 streams carry state from frame to frame
        f = cap.frame(i)
        for peer in peers:
            payloads = peer.encode(f.depth_mm, f.color_rgb)
            depths, colors = peer.decode_maps(payloads)
            for k in range(len(f.depth_mm)):
                np.testing.assert_array_equal(depths[k], f.depth_mm[k], err_msg=f"{peer.name} cluster {k}")
                mse = np.mean((colors[k].astype(np.float64) - f.color_rgb[k]) ** 2)
                assert 10 * np.log10(255**2 / mse) > 35.0, peer.name
            raw = sum(d.nbytes for d in f.depth_mm)
            assert sum(len(p) for p in payloads[0::2]) < raw / 10  # depth compresses (mostly background)


def test_map_peer_decodes_to_the_reference_cloud(capture_30) -> None:  # type: ignore[no-untyped-def]
    _, cap = capture_30
    f = cap.frame(4)
    ref = cap.fuse(f, stride=2)
    peer = RvlPeer(cap.fuser, 2)
    out = peer.decode(peer.encode(f.depth_mm, f.color_rgb))
    np.testing.assert_array_equal(out.points_world, ref.points_world)


def test_draco_geometry_within_its_quantization_step(capture_30) -> None:  # type: ignore[no-untyped-def]
    _, cap = capture_30
    f = cap.frame(2)
    ref = cap.fuse(f, stride=2)
    peer = DracoPeer(cap.fuser, 2)
    payloads = peer.encode(f.depth_mm, f.color_rgb)
    out = peer.decode(payloads)
    assert len(out.points_world) == len(ref)
    step = float((ref.points_world.max(axis=0) - ref.points_world.min(axis=0)).max()) / (
        2**DRACO_QUANT_BITS - 1
    )
    d, _ = cKDTree(out.points_world).query(ref.points_world)
    assert float(d.max()) <= step * np.sqrt(3) / 2 * 1.01
    assert len(payloads[0]) < len(ref) * 6  # well under the 15 bytes of float32 xyz + rgb


def test_h264_crf_trades_colour_bytes_for_quality_depth_stays_exact(capture_30) -> None:  # type: ignore[no-untyped-def]
    _, cap = capture_30
    f = cap.frame(0)
    sizes, quality = {}, {}
    for crf in (13, 40):
        peer = H264Peer(cap.fuser, 2, crf=crf)
        payloads = peer.encode(f.depth_mm, f.color_rgb)
        depths, colors = peer.decode_maps(payloads)
        assert all(np.array_equal(d, r) for d, r in zip(depths, f.depth_mm, strict=True))
        sizes[crf] = sum(len(p) for p in payloads[1::2])
        mse = np.mean(
            [np.mean((c.astype(np.float64) - r) ** 2) for c, r in zip(colors, f.color_rgb, strict=True)]
        )
        quality[crf] = 10 * np.log10(255**2 / mse)
    assert sizes[40] < sizes[13] / 2 and quality[40] < quality[13]
    with pytest.raises(ValueError, match="CRF"):
        H264Peer(cap.fuser, 2, crf=52)


def test_lossy_depth_codes_round_trip_within_a_step() -> None:
    d = np.array([[0, 1500, 1501, 2600, 5336, 9000, 900]], np.uint16)
    back = depth_from_10bit(depth_to_10bit(d)).astype(np.int64)
    assert back[0, 0] == 0  # no depth stays no depth
    step = LOSSY_DEPTH["step_mm"]
    assert np.all(np.abs(back[0, 1:5] - d[0, 1:5]) <= step / 2)
    assert back[0, 5] == 1500 + (1023 - LOSSY_DEPTH["first_code"]) * step  # clipped to the far end
    assert back[0, 6] == 1500  # and to the near one
    # A decoded code in the smeared band next to no depth is no depth, not a point near the camera.
    assert depth_from_10bit(np.array([[LOSSY_DEPTH["invalid_below"] - 1]], np.uint16))[0, 0] == 0


def test_curve_settings_make_the_peers_they_name(capture_30) -> None:  # type: ignore[no-untyped-def]
    _, cap = capture_30
    f = cap.frame(0)
    d8, d12 = make_peer("draco@8", cap.fuser, 2), make_peer("draco@12", cap.fuser, 2)
    assert isinstance(d8, DracoPeer) and (d8.quant_bits, d12.quant_bits) == (8, 12)  # type: ignore[attr-defined]
    assert len(d8.encode(f.depth_mm, f.color_rgb)[0]) < len(d12.encode(f.depth_mm, f.color_rgb)[0])
    lossy = make_peer("h264-lossy-depth@18", cap.fuser, 2)
    assert isinstance(lossy, H264Peer) and lossy.lossy_depth and lossy.crf == 18
    depths, _ = lossy.decode_maps(lossy.encode(f.depth_mm, f.color_rgb))
    both = [(a > 0) & (b > 0) for a, b in zip(f.depth_mm, depths, strict=True)]
    err = np.concatenate(
        [np.abs(a[m].astype(np.int64) - b[m]) for a, b, m in zip(f.depth_mm, depths, both, strict=True)]
    )
    # Lossy, but near: 11 mm median at CRF 18 when measured (2026-12-18); the step is 4 mm.
    assert np.median(err) < 30
    assert sum(int(m.sum()) for m in both) > 0.95 * sum(int((a > 0).sum()) for a in f.depth_mm)
    assert len(curve_methods()) == len(CURVES["draco"]) + len(CURVES["h264"]) + len(
        CURVES["h264-lossy-depth"]
    )
    for bad, err_type in (
        ("draco@x", ValueError),
        ("yang@3", KeyError),
        ("zstd", KeyError),
        ("draco@0", ValueError),
    ):
        with pytest.raises(err_type):
            make_peer(bad, cap.fuser, 2)
