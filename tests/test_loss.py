"""Noticing a lost person: the share of points no link explains, against the model's baseline."""

from __future__ import annotations

import numpy as np
import pytest

from skelcomp_core.camera import FusedCloud
from skelcomp_core.track.articp import Tracker
from skelcomp_core.track.loss import LossConfig, LossMonitor


def test_a_run_above_the_baseline_is_a_loss_once_then_counted_afresh() -> None:
    # The baseline: what the model's frame left unexplained (an object in view is no loss).
    mon = LossMonitor(LossConfig(unexplained=0.1, frames=3), baseline=0.2)
    assert [mon.update(u) for u in (0.29, 0.31, 0.35, 0.40)] == [False, False, False, True]
    # A frame back near the baseline breaks a run; a held pose (nan) neither counts nor breaks it.
    assert [mon.update(u) for u in (0.5, 0.5, 0.2, 0.5, float("nan"), 0.5)] == [False] * 6
    assert mon.update(0.5)
    mon.restart()  # the tracker starts over from the model's pose: the run is broken
    assert [mon.update(u) for u in (0.5, 0.5)] == [False, False] and mon.update(0.5)
    mon.new_model(0.45)  # a new model, whose frame showed the object: a new baseline
    assert not any(mon.update(0.5) for _ in range(6)) and mon.last == 0.5


@pytest.mark.parametrize("cfg", [{"unexplained": 0.0}, {"unexplained": 1.0}, {"frames": 0}])
def test_bad_settings_are_refused(cfg: dict[str, float]) -> None:
    with pytest.raises(ValueError, match="loss"):
        LossConfig(**cfg)  # type: ignore[arg-type]


def _with_clutter(cloud: FusedCloud, share: float, rng: np.random.Generator) -> FusedCloud:
    """`cloud` and, 1 m beside the person, a 0.3 m box of points: `share` of the result."""
    n = round(share * len(cloud) / (1 - share))
    centre = cloud.points_world.mean(axis=0) + np.array([1.0, 0.0, 0.0], np.float32)
    box = (centre + rng.uniform(-0.15, 0.15, (n, 3))).astype(np.float32)
    normals = np.tile(np.array([[-1.0, 0.0, 0.0]], np.float32), (n, 1))
    assert cloud.normals_world is not None
    return FusedCloud(
        np.vstack([cloud.points_world, box]),
        np.vstack([cloud.colors, np.full((n, 3), 200, np.uint8)]),
        np.concatenate([cloud.cluster, np.zeros(n, np.uint8)]),
        np.vstack([cloud.normals_world, normals]),
    )


def test_points_no_link_explains_for_frames_on_end_are_a_loss(capture_30) -> None:  # type: ignore[no-untyped-def]
    """Real noisy frames (10 clusters, ti noise): tracked, a frame leaves under 3% unexplained and the
    monitor stays quiet; from frame 10 on a quarter of the points lie 1 m off the person, and the
    fifth such frame in a row is the loss, not an earlier one."""
    from skelcomp_core.capture import load_initial_skeleton

    _, cap = capture_30
    tracker = Tracker(load_initial_skeleton(cap.path), cap.fuse(0, stride=2, normals=True))
    baseline = tracker.unexplained0
    assert 0.0 <= baseline < 0.03
    mon = LossMonitor(LossConfig(frames=5), baseline)
    rng = np.random.default_rng(0)
    lost, shares = [], []
    for f in range(20):
        cloud = cap.fuse(f, stride=4, normals=True)
        res = tracker.track(cloud if f < 10 else _with_clutter(cloud, 0.25, rng))
        shares.append(res.unexplained)
        if mon.update(res.unexplained):
            lost.append(f)
    assert max(shares[:10]) < 0.03, shares
    assert min(shares[10:]) > 0.2, shares
    assert lost == [14, 19]


def test_an_encoder_that_could_not_estimate_again_says_so_at_start(
    monkeypatch: pytest.MonkeyPatch,
    capture_30,  # type: ignore[no-untyped-def]
) -> None:
    """`--init-method keypoints` without the pose model: refused at start (one clear error), not a
    crash at the first loss, unless re-initialization is off and the skeleton is given."""
    import logging
    import signal

    from services import pose2d
    from services.errors import ServiceError
    from services.live.encoder import Encoder, EncoderConfig

    monkeypatch.setattr(pose2d, "available", lambda: False)
    skel = capture_30[1].path / "truth" / "initial_skeleton.json"
    log = logging.getLogger("test")
    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:  # an Encoder takes SIGINT and SIGTERM for its stop flag: given back to pytest after
        with pytest.raises(ServiceError, match="--reinit-after 0"):
            Encoder(EncoderConfig(site="A", init_method="keypoints", skeleton=skel), log)
        with pytest.raises(ServiceError, match="pose model"):
            Encoder(EncoderConfig(site="A", init_method="keypoints"), log)
        Encoder(EncoderConfig(site="A", init_method="keypoints", skeleton=skel, reinit_after_s=0.0), log)
        Encoder(EncoderConfig(site="A", skeleton=skel), log)  # auto falls back to the geometry
    finally:
        for sig, h in handlers.items():
            signal.signal(sig, h)


def test_after_a_gap_the_model_frame_is_waited_for_only_while_it_may_soon_come(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """After a gap the encoder waits for the model frame (frame 0 of a 150-frame rig at 15 fps) for
    --gap-wait (3 s), then estimates the skeleton again on the current step, unless a loop would
    bring frame 0 back within another 3 s; with re-initialization off it always waits. On a clock of
    the test's own."""
    import logging
    import signal
    import types

    from services.live import encoder as encoder_mod
    from services.live.encoder import Encoder, EncoderConfig

    rig = types.SimpleNamespace(model_frame=0, info=types.SimpleNamespace(frame_count=150, fps=15.0))
    log = logging.getLogger("test")
    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        enc = Encoder(EncoderConfig(site="A"), log)
        off = Encoder(EncoderConfig(site="A", reinit_after_s=0.0), log)
    finally:
        for sig, h in handlers.items():
            signal.signal(sig, h)
    enc.loss = LossMonitor(LossConfig(frames=15))  # as the rig's arrival sets it
    now = [50.0]
    monkeypatch.setattr(encoder_mod, "time", types.SimpleNamespace(monotonic=lambda: now[0]))

    def waited_out(e: Encoder, frame: int) -> bool:
        return e._waited_out_the_gap(rig, types.SimpleNamespace(frame=frame))  # type: ignore[arg-type]

    assert not waited_out(enc, 40)  # the wait starts
    now[0] += 2.9
    assert not waited_out(enc, 83)
    now[0] += 0.2  # 3.1 s waited
    assert waited_out(enc, 86)  # frame 0 is 64 frames (4.3 s) away: estimate again
    assert not waited_out(enc, 110)  # 40 frames (2.7 s) away: it is due, wait on
    assert enc.counts.gap_reinits == 1
    assert not waited_out(off, 40)
    now[0] += 10.0
    assert not waited_out(off, 86) and off.counts.gap_reinits == 0


def test_skelcomp_track_reports_where_the_person_would_be_lost(capture_30) -> None:  # type: ignore[no-untyped-def]
    """`skelcomp track`'s summary says which share of the points no link explained and where the
    live encoder would have re-initialized: nowhere, on a capture it tracks."""
    from services.tools.track import TrackRun, track_capture

    _, cap = capture_30
    s = track_capture(cap, TrackRun(frames=15))
    assert s["losses"] == []
    assert 0.0 <= s["unexplained_median"] <= s["unexplained_max"] < 0.03, s
