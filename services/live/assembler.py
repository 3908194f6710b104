"""Time steps out of a site's cluster messages: the encoder's first stage.

The clusters of a rig publish one :class:`protocol.CaptureFrame` each per time step, on keys of
their own; the :class:`StepAssembler` groups them by the publisher's step number and hands out the
newest closed step, counting the steps it had to drop. A message is kept as its raw payload and
decoded only if its step is taken (`materialize`).
"""

from __future__ import annotations

import collections
from dataclasses import dataclass, field

from protocol import CaptureFrame, InvalidField, ProtocolError, decode, decode_as, parse_capture_tag
from services.live import topics


@dataclass
class Part:
    """One cluster's message of a time step: decoded, or still the raw payload (decoded if taken)."""

    cluster: str
    step: int
    frame: int
    msg: CaptureFrame | None = None
    payload: bytes | None = None  # the packet, decoded only if its step is taken


@dataclass
class Step:
    """The clusters of one time step received so far."""

    step: int
    frame: int
    first_arrival: float  # monotonic seconds
    parts: dict[str, Part] = field(default_factory=dict)


#: A jump of the publisher's step counter larger than this is a restarted publisher, not drops.
RESTART_GAP = 1000

#: A step with fewer than this share of the clusters that recent steps had is not tracked (see
#: steps_sparse); "recent" is the last SPARSE_WINDOW steps, so clusters that stopped for good stop
#: counting after that many steps.
MIN_CLUSTER_SHARE = 0.6
SPARSE_WINDOW = 15


class ClusterShare:
    """Is a time step sparse: fewer than MIN_CLUSTER_SHARE of the clusters the last SPARSE_WINDOW
    steps had at most? Clusters that stopped for good stop counting after that many steps, so the
    rest is tracked again (degraded) rather than never."""

    def __init__(self) -> None:
        self._arrived: collections.deque[int] = collections.deque(maxlen=SPARSE_WINDOW)

    def sparse(self, clusters: int) -> bool:
        """Record a step with this many clusters and say whether it is sparse."""
        out = bool(self._arrived) and clusters < MIN_CLUSTER_SHARE * max(self._arrived)
        self._arrived.append(clusters)
        return out


class StepAssembler:
    """Groups a site's cluster messages by time step; hands out the newest closed step, counts the rest.

    A step is closed when every cluster has reported, when ``timeout_s`` has passed since its first
    cluster arrived, or when a newer step is complete. (Not merely begun: the clusters publish on
    separate keys, so under load a step's last cluster may arrive after the next step's first.)
    ``take`` returns the newest closed step (or a closed step of ``priority_frame``, the frame a
    (re)initialization needs, if one is pending) and
    forgets every older step: those count as ``dropped`` (including steps never seen at all, from the
    gaps of the publisher's step counter).  At most ``keep`` steps are held (plus any of the
    priority frame), so memory stays bounded however slow the consumer is.

    A step of the priority frame times out only after ``priority_timeout_s`` (default the larger
    of ``timeout_s`` and 2 s): the model can only be built from it complete, and a replay starved
    of CPU may take longer than ``timeout_s`` to publish one step's clusters (seen in the two-site
    demo: the model step closed incomplete, and the encoder waited a whole loop for the next one).
    """

    def __init__(
        self, clusters: list[str], timeout_s: float, keep: int = 4, priority_timeout_s: float | None = None
    ) -> None:
        self.clusters = clusters
        self.timeout_s = timeout_s
        self.priority_timeout_s = max(timeout_s, 2.0) if priority_timeout_s is None else priority_timeout_s
        self.keep = keep
        self.pending: dict[int, Step] = {}
        self.last_taken = -1
        self.dropped = 0
        self.restarts = 0
        self.taken = 0
        self.stale = 0  # messages of a step older than the last one taken
        self.rejected = 0  # messages that do not fit the rig (unknown cluster)

    def add(self, part: Part, now: float, priority_frame: int | None = None) -> bool:
        if part.cluster not in self.clusters:
            self.rejected += 1
            return False
        if part.step <= self.last_taken:
            self.stale += 1
            return False
        st = self.pending.get(part.step)
        if st is None:
            st = self.pending[part.step] = Step(part.step, part.frame, now)
            if len(self.pending) > self.keep:
                old = [k for k in sorted(self.pending) if self.pending[k].frame != priority_frame]
                for k in old[: len(self.pending) - self.keep]:
                    del self.pending[k]
        st.parts[part.cluster] = part
        return True

    def _complete(self, st: Step) -> bool:
        return len(st.parts) == len(self.clusters)

    def take(
        self,
        now: float,
        priority_frame: int | None = None,
        wait_for_priority: bool = False,
        patient: bool = True,
        catch_up: tuple[int, int, int] | None = None,
    ) -> Step | None:
        """The newest closed step, or (`priority_frame`) a closed step of that frame if there is one.
        With `wait_for_priority`, a step of that frame still open holds back every newer one until
        it closes (all its clusters, or its timeout): what a tracker that must start over at that
        frame needs, instead of newer steps it cannot use. Steps of that frame time out after
        priority_timeout_s if `patient` (a model needs them complete), else after timeout_s.

        `catch_up` (last, max_gap, stride): a tracker that can follow only steps at most max_gap
        after its last one (`last`) and is behind (the newest closed step is further) gets the
        newest closed step at most `stride` after `last` instead, if one is held, else the oldest
        held within `max_gap`: it works through the backlog every stride-th step rather than start
        over."""
        if not self.pending:
            return None
        newest_complete = max((s.step for s in self.pending.values() if self._complete(s)), default=-1)
        prio_timeout = self.priority_timeout_s if patient else self.timeout_s
        closed = [
            s
            for s in self.pending.values()
            if self._complete(s)
            or s.step < newest_complete
            or now - s.first_arrival >= (prio_timeout if s.frame == priority_frame else self.timeout_s)
        ]
        if wait_for_priority and any(
            s.frame == priority_frame and s not in closed for s in self.pending.values()
        ):
            return None
        if not closed:
            return None
        pick = max(closed, key=lambda s: s.step)
        if catch_up is not None:
            last, max_gap, stride = catch_up
            near = [s for s in closed if last < s.step <= last + stride]
            reach = [s for s in closed if last < s.step <= last + max_gap]
            if pick.step - last > max_gap and near:
                pick = max(near, key=lambda s: s.step)
            elif pick.step - last > max_gap and reach:
                # The steps right after `last` fell out of the box (a stall longer than it holds):
                # the oldest one the tracker can still follow.
                pick = min(reach, key=lambda s: s.step)
        if priority_frame is not None:
            prio = [s for s in closed if s.frame == priority_frame]
            if prio:
                pick = max(prio, key=lambda s: s.step)
        gap = pick.step - self.last_taken - 1
        if self.last_taken >= 0 and gap > RESTART_GAP:
            self.restarts += 1
        elif self.last_taken >= 0:
            self.dropped += max(0, gap)
        for k in [k for k in self.pending if k <= pick.step]:
            del self.pending[k]
        self.last_taken = pick.step
        self.taken += 1
        return pick

    def holds(self, frame: int) -> bool:
        """Is a step of this capture frame pending?"""
        return any(s.frame == frame for s in self.pending.values())

    def holds_before(self, frame: int) -> bool:
        """Is a step of an earlier capture frame pending (the capture looped back)?"""
        return any(s.frame < frame for s in self.pending.values())

    def queued(self) -> int:
        return len(self.pending)


def part_of(key: str, tag: bytes | None, payload: bytes) -> Part | ProtocolError:
    """A queued message as an assembler part: from its capture tag if it has one (no copy), else decoded."""
    cluster = topics.cluster_of(key)
    if tag is not None:
        try:
            step, frame = parse_capture_tag(tag)
            return Part(cluster, step, frame, payload=payload)
        except ProtocolError:
            pass  # a foreign attachment: fall back to the packet itself
    try:
        msg = decode_as(payload, CaptureFrame)
    except ProtocolError as e:
        return e
    if msg.cluster != cluster:
        return InvalidField(f"cluster {msg.cluster!r} published on the topic of {cluster!r}")
    return Part(cluster, msg.step, msg.frame, msg=msg)


def materialize(
    step: Step, shapes: dict[str, tuple[int, int]]
) -> tuple[dict[str, CaptureFrame], list[ProtocolError]]:
    """Decode a taken step's parts and check them against their tag and the rig."""
    out: dict[str, CaptureFrame] = {}
    bad: list[ProtocolError] = []
    for name, part in step.parts.items():
        msg = part.msg
        if msg is None:
            try:
                m = decode(part.payload or b"")
            except ProtocolError as e:
                bad.append(e)
                continue
            if not isinstance(m, CaptureFrame) or (m.cluster, m.step, m.frame) != (
                name,
                part.step,
                part.frame,
            ):
                bad.append(InvalidField(f"capture packet on {name!r} does not match its tag"))
                continue
            msg = m
        if msg.depth_mm.shape != shapes[name]:
            bad.append(InvalidField(f"{name}: image {msg.depth_mm.shape}, the rig says {shapes[name]}"))
            continue
        out[name] = msg
    return out, bad
