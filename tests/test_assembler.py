"""The encoder's time-step assembly: which step is taken, what is counted."""

from __future__ import annotations

from services.live.assembler import SPARSE_WINDOW, ClusterShare, Part, StepAssembler

CLUSTERS = ["c00", "c01", "c02"]


def _add(a: StepAssembler, step: int, clusters: list[str], now: float) -> None:
    for c in clusters:
        assert a.add(Part(c, step, step), now)


def test_a_step_waits_for_its_straggler_while_the_next_one_begins() -> None:
    """Clusters publish on separate keys: step 1's last cluster may come after step 2's first.
    Step 1 is not closed by that, only by its last cluster or its timeout."""
    a = StepAssembler(CLUSTERS, timeout_s=0.06)
    _add(a, 1, ["c00", "c01"], now=0.0)
    _add(a, 2, ["c00"], now=0.01)
    assert a.take(now=0.02) is None
    _add(a, 1, ["c02"], now=0.03)
    st = a.take(now=0.03)
    assert st is not None and st.step == 1 and set(st.parts) == set(CLUSTERS)
    assert a.dropped == 0


def test_a_complete_newer_step_supersedes_an_incomplete_older_one() -> None:
    a = StepAssembler(CLUSTERS, timeout_s=0.06)
    _add(a, 0, CLUSTERS, now=0.0)
    assert a.take(now=0.0) is not None
    _add(a, 1, ["c00", "c01"], now=0.07)
    _add(a, 2, CLUSTERS, now=0.08)
    st = a.take(now=0.09)
    assert st is not None and st.step == 2 and len(st.parts) == 3
    assert a.dropped == 1 and a.pending == {}
    assert not a.add(Part("c02", 1, 1), now=0.03) and a.stale == 1  # the straggler, too late


def test_the_timeout_closes_a_step_a_cluster_never_reached() -> None:
    a = StepAssembler(CLUSTERS, timeout_s=0.06)
    _add(a, 1, ["c00", "c02"], now=0.0)
    assert a.take(now=0.05) is None
    st = a.take(now=0.06)
    assert st is not None and st.step == 1 and set(st.parts) == {"c00", "c02"}
    assert not a.add(Part("c09", 2, 2), now=0.07) and a.rejected == 1  # not a cluster of this rig


def test_a_step_of_the_model_frame_waits_longer_for_its_clusters() -> None:
    """The model is built only from a complete step of its frame: that step outlasts the normal
    timeout (a starved replay publishing slowly), but not a newer complete step."""
    a = StepAssembler(CLUSTERS, timeout_s=0.06, priority_timeout_s=1.0)
    _add(a, 5, ["c00", "c01"], now=0.0)  # step 5 of frame 5, the model frame
    assert a.take(now=0.5, priority_frame=5) is None
    _add(a, 5, ["c02"], now=0.6)
    st = a.take(now=0.6, priority_frame=5)
    assert st is not None and st.step == 5 and set(st.parts) == set(CLUSTERS)
    _add(a, 6, ["c00"], now=0.7)  # other frames keep the normal timeout
    st = a.take(now=0.76, priority_frame=5)
    assert st is not None and st.step == 6 and len(st.parts) == 1
    _add(a, 7, ["c00"], now=0.8)  # the model frame again (frames 7 and 8 here), never completed
    _add(a, 8, CLUSTERS, now=0.81)
    st = a.take(now=0.82, priority_frame=7)
    assert st is not None and st.step == 7 and len(st.parts) == 1  # closed by the newer complete step
    st = a.take(now=0.82, priority_frame=7)
    assert st is not None and st.step == 8
    _add(a, 9, ["c00"], now=0.9)
    assert a.take(now=1.8, priority_frame=9) is None
    st = a.take(now=1.95, priority_frame=9)
    assert st is not None and st.step == 9 and a.priority_timeout_s == 1.0
    assert StepAssembler(CLUSTERS, timeout_s=0.06).priority_timeout_s == 2.0


def test_waiting_for_the_model_frame_holds_back_newer_steps_until_it_closes() -> None:
    """A tracker that must start over at the model frame (a loop, the model's build) waits for that
    frame's step, even incomplete (a cluster that stopped), rather than take newer steps and lose it."""
    a = StepAssembler(CLUSTERS, timeout_s=0.04, priority_timeout_s=1.0)
    _add(a, 10, ["c00", "c01"], now=0.0)  # frame 10 is the model frame here; c02 never comes
    _add(a, 11, ["c00", "c01"], now=0.07)
    assert a.take(now=0.2, priority_frame=10, wait_for_priority=True) is None  # step 11 closed, held back
    assert a.holds(10) and not a.holds(12)
    st = a.take(now=1.0, priority_frame=10, wait_for_priority=True)
    assert st is not None and st.frame == 10 and len(st.parts) == 2  # closed by its timeout
    st = a.take(now=1.0, priority_frame=10, wait_for_priority=True)
    assert st is not None and st.frame == 11
    # Without waiting, the newest closed step is handed out and the model frame's is dropped.
    b = StepAssembler(CLUSTERS, timeout_s=0.04, priority_timeout_s=1.0)
    _add(b, 10, ["c00", "c01"], now=0.0)
    _add(b, 11, ["c00", "c01"], now=0.07)
    st = b.take(now=0.2, priority_frame=10)
    assert st is not None and st.frame == 11 and b.dropped == 0 and not b.holds(10)


def test_a_step_with_most_clusters_out_is_sparse_until_they_stop_for_good() -> None:
    """ClusterShare: 4 of 10 clusters (a stalled machine's timeout) is sparse next to steps of 10;
    6 is not; when 6 clusters stop for good, steps of 4 are tracked again after SPARSE_WINDOW."""
    share = ClusterShare()
    assert not share.sparse(10)  # the first step: nothing to compare with
    assert share.sparse(4) and not share.sparse(6) and not share.sparse(10)
    flags = [share.sparse(4) for _ in range(SPARSE_WINDOW + 2)]
    # Sparse while a step of 10 is among the last SPARSE_WINDOW, then not.
    assert flags == [True] * SPARSE_WINDOW + [False] * 2


def test_a_tracker_behind_catches_up_every_second_step_instead_of_starting_over() -> None:
    """take(catch_up=(last, max_gap, stride)): the tracker's last step was 0 and steps 1..9 are
    held; the newest (9) is past its max_gap 4, so it gets step 2, then 4, 6 (the newest at most
    2 after its last), then 9 (within 4 of 6). Steps in between count as dropped; nothing starts
    over."""
    a = StepAssembler(CLUSTERS, timeout_s=0.06, keep=10)
    for k in range(1, 10):
        _add(a, k, CLUSTERS, now=0.0)
    got, last = [], 0
    while (st := a.take(now=0.0, catch_up=(last, 4, 2))) is not None:
        got.append(st.step)
        last = st.step
    assert got == [2, 4, 6, 9]
    assert a.dropped == 4 and a.restarts == 0  # 3, 5, 7, 8 (1 came before the first taken)
    # Within max_gap the newest step is taken as always.
    for k in range(10, 13):
        _add(a, k, CLUSTERS, now=0.0)
    st = a.take(now=0.0, catch_up=(9, 4, 2))
    assert st is not None and st.step == 12


def test_a_tracker_whose_next_steps_fell_out_takes_the_oldest_it_can_still_follow() -> None:
    """The steps right after the last tracked one (0) are gone (a stall longer than the box holds):
    of the held steps 3..9 the tracker gets 3, the oldest within its max_gap 4, not a restart at 9."""
    a = StepAssembler(CLUSTERS, timeout_s=0.06, keep=10)
    for k in range(3, 10):
        _add(a, k, CLUSTERS, now=0.0)
    st = a.take(now=0.0, catch_up=(0, 4, 2))
    assert st is not None and st.step == 3
    # Nothing within max_gap: the newest, and the caller starts over.
    b = StepAssembler(CLUSTERS, timeout_s=0.06, keep=10)
    for k in range(6, 10):
        _add(b, k, CLUSTERS, now=0.0)
    st = b.take(now=0.0, catch_up=(0, 4, 2))
    assert st is not None and st.step == 9
