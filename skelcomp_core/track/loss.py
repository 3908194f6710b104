"""Noticing that the tracker has lost the person: too few of the points are explained, for too long.

Each tracked frame's input points are segmented onto the fitted links (`TrackResult.labels`); a point
farther than `TrackerConfig.segment_max_dist_m` from every link is no link's. While the tracker
follows the person, that share stays near what it was when the model was built: 0.0-1.6% a frame on
the twelve captures of docs/init.md (300 frames each at most, `ti` noise), 3.3% at worst. A limb
flung away from its points or a person who moved off the links raises it; so does a second person
or an object that walks in, which an estimate on the current frame also settles. The tracker
recovers from short losses by itself (a T-pose frame followed by the first motion frame: 12-18% for
8 frames, then back to 0.6%), so only a long one counts.

The share is taken against a baseline, what the model's own frame left unexplained under the skeleton
it was built with (`Tracker.unexplained0`): an object already in view then is no loss.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class LossConfig:
    unexplained: float = 0.10  # share of a frame's points no link explains, above the baseline
    frames: int = 15  # that many tracked frames in a row (1 s at 15 fps): lost

    def __post_init__(self) -> None:
        if not 0.0 < self.unexplained < 1.0:
            raise ValueError(f"loss.unexplained must be in (0, 1), got {self.unexplained}")
        if self.frames < 1:
            raise ValueError(f"loss.frames must be >= 1, got {self.frames}")


class LossMonitor:
    """Feed it each tracked frame's unexplained share (`TrackResult.unexplained`); `update` says True
    once the share has stayed `unexplained` above the baseline for `frames` frames in a row, then
    counts afresh. Frames without a share (a held pose: nan) neither count nor break the run."""

    def __init__(self, cfg: LossConfig | None = None, baseline: float = 0.0) -> None:
        self.cfg = cfg if cfg is not None else LossConfig()
        self.baseline = baseline
        self.run = 0  # frames in a row above the baseline's limit
        self.last = float("nan")

    def new_model(self, baseline: float) -> None:
        """A model was built; `baseline` is the share of its frame's points that no link explained."""
        self.baseline, self.run = float(baseline), 0

    def restart(self) -> None:
        """The tracker starts over from the model's pose (the same model): the run is broken."""
        self.run = 0

    def update(self, unexplained: float) -> bool:
        if not np.isfinite(unexplained):
            return False
        self.last = float(unexplained)
        self.run = self.run + 1 if self.last > self.baseline + self.cfg.unexplained else 0
        if self.run >= self.cfg.frames:
            self.run = 0
            return True
        return False
