"""The tracker's configuration: one frozen section per stage of ARTICP, validated at construction.

Distances in metres, angles in degrees. Links are named as in the skeleton (`Skeleton.links`); the
`Tracker` checks the names against its skeleton. Why each default is what it is, and what it was
measured against, is in docs/tracking-notes.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from skelcomp_core.track.icp import ICPConfig
from skelcomp_core.track.nckdtree import ClusterConfig

RESTARTS = ("rest", "extended", "previous")
PREDICTIONS = ("hold", "centroid", "velocity")


def _default_icp() -> ICPConfig:
    """The per-level ICP: point-to-plane steps blended with point-to-point ones, over-relaxed."""
    return ICPConfig(
        max_iterations=20,
        max_corr_dist_m=0.08,
        trim_fraction=0.1,
        min_pairs=12,
        convergence_m=5e-4,
        point_to_plane=True,
        point_weight=0.3,
        # Over-relaxed steps take fewer updates to the same fits; larger factors lose limbs.
        relaxation=1.3,
    )


@dataclass(frozen=True)
class ModelConfig:
    """The model P: which points of the first (dense) cloud each link keeps, in its own frame."""

    fraction: float = 0.15  # share of each link's first-cloud points kept
    min_link_points: int = 60  # but never fewer than this per link (thin limbs need points to fit)
    # (link, points): links that keep at least this many instead. A forearm's ~60 noisy points fit a
    # pose flung the wrong way about as well as the right one (docs/tracking-notes.md).
    link_min_points: tuple[tuple[str, int], ...] = (("l_forearm", 120), ("r_forearm", 120))
    max_link_points: int = 100_000  # and never more (bounds the ICP cost of big links)
    # (link, points): links that keep at most this many. The head's ~400 points are a quarter of
    # the ICP work of a frame, and 200 track it as well.
    link_max_points: tuple[tuple[str, int], ...] = (("head", 200),)
    shell_m: float = 0.025  # limbs keep only points within this of their cylinder surface
    seed: int = 0  # of the random draw of the kept points

    def __post_init__(self) -> None:
        if not 0.0 < self.fraction <= 1.0:
            raise ValueError(f"model.fraction must be in (0, 1], got {self.fraction}")
        if not 1 <= self.min_link_points <= self.max_link_points:
            raise ValueError("need 1 <= model.min_link_points <= model.max_link_points")
        if any(not 1 <= n <= self.max_link_points for _, n in self.link_min_points):
            raise ValueError("need 1 <= model.link_min_points <= model.max_link_points")
        if any(n < 1 for _, n in self.link_max_points):
            raise ValueError("need model.link_max_points >= 1")


@dataclass(frozen=True)
class MatchingConfig:
    """Correspondences: the (n, c)-clustered search over Q, its cache, and which points are free."""

    clusters: ClusterConfig = field(default_factory=ClusterConfig)  # normal and colour bins
    clustered_kdtree: bool = True  # ablation: False searches one plain k-d tree
    candidates: int = 8  # nearest neighbours examined for the first one in an allowed cluster
    cache_margin_m: float = 0.02  # candidates are cached this much beyond the matching distance
    cache_refresh_m: float = (
        0.01  # an inexact cached answer is kept until its point moved this far (0: exact)
    )
    coarse_stride: int = 1  # compiled only: large links first fit every n-th model point (1: off)
    coarse_convergence_m: float = 2e-3  # ...until an update moves less than this, then all points
    coarse_corr_dist_m: float = 0.0  # > icp.max_corr_dist_m: roots first match this far (whole-body jumps)
    claim: bool = True  # a fitted link claims the points on its surface; later links cannot match them
    claim_m: float = 0.015  # half-width of the claimed shell around a fitted link's cylinder

    def __post_init__(self) -> None:
        if self.candidates < 1:
            raise ValueError(f"matching.candidates must be >= 1, got {self.candidates}")
        if self.coarse_stride < 1:
            raise ValueError(f"matching.coarse_stride must be >= 1, got {self.coarse_stride}")


@dataclass(frozen=True)
class HypothesisConfig:
    """Extra ICP starts for links that may have swung past a local minimum; the better fit wins."""

    links: tuple[str, ...] = ("l_forearm", "r_forearm")  # links also fitted from their straightened pose
    min_deg: float = 30.0  # only when bent more than this off their parent's axis
    tau_m: float = 0.04  # a fit's cost charges an unpaired point this much (0: the pair-count rule)
    gain: float = 1.15  # (tau 0) more pairs by this factor win outright; also the early-stop factor
    max_error_ratio: float = 1.25  # (tau 0) ...unless their RMS error is larger by this factor
    swing: bool = True  # also start them where they would be had they kept swinging
    swing_min_deg: float = 4.0  # ...when they swung more than this since the last frame
    root_turn: bool = True  # also start the root (and all below it) turned on as in the last frame
    patience: int = 4  # after this many updates, a start with fewer pairs than its rival's / gain stops

    def __post_init__(self) -> None:
        if self.patience < 1:
            raise ValueError(f"hypotheses.patience must be >= 1, got {self.patience}")
        if self.tau_m < 0:
            raise ValueError(f"hypotheses.tau_m must be >= 0, got {self.tau_m}")


@dataclass(frozen=True)
class DenoiseConfig:
    """Clouds moved onto their local planes before they are fitted (track/denoise.py)."""

    enabled: bool = True
    neighbours: int = 24  # nearest points each plane is fitted to, at most ...
    radius_m: float = 0.03  # ... within this
    min_neighbours: int = 6  # a point with fewer stays where it is

    def __post_init__(self) -> None:
        if not 3 <= self.min_neighbours <= self.neighbours:
            raise ValueError("need 3 <= denoise.min_neighbours <= denoise.neighbours")
        if self.radius_m <= 0:
            raise ValueError(f"denoise.radius_m must be > 0, got {self.radius_m}")


@dataclass(frozen=True)
class GlobalFitConfig:
    """Global fitting (Sec. 3.4): links whose second moments disagree with the model's are refitted."""

    enabled: bool = True  # ablation: False skips it
    restarts: tuple[str, ...] = RESTARTS  # starts a refit also tries: rest, extended, previous (see _start)
    threshold: float = 0.5  # relative second-moment error (Eq. 4) above which a link fails (S-)
    rounds: int = 1  # refit rounds per frame at most
    no_refit: tuple[str, ...] = ("l_hand", "r_hand")  # links never refitted (their own ICP fit stands)
    max_refit_backoff: int = 8  # frames a link whose refits keep failing waits, at most, between tries
    min_cover: float = 0.3  # a link now explaining under this share of its first-frame points fails
    # Links refitted aimed at the points no link explains near their joint (a limb fitted to the
    # wrong points passes the moment test: `Tracker._recover_strays`), once those points number
    # this share of the link's own expected count.
    aim_links: tuple[str, ...] = ("l_upperarm", "r_upperarm")
    aim_share: float = 0.35

    def __post_init__(self) -> None:
        if self.threshold <= 0 or self.rounds < 0:
            raise ValueError("global_fit.threshold must be > 0 and global_fit.rounds >= 0")
        if unknown := set(self.restarts) - set(RESTARTS):
            raise ValueError(f"unknown global_fit.restarts {sorted(unknown)}: use rest, extended, previous")
        if self.aim_share <= 0:
            raise ValueError(f"global_fit.aim_share must be > 0, got {self.aim_share}")


@dataclass(frozen=True)
class JointConfig:
    """Joint limits: how far a link may bend off its parent's axis and spin about its own."""

    # (link, largest angle between its axis and its parent's): elbows and knees cannot fold flat, and
    # a hand fitted to ~60 noisy points would otherwise flip.
    bend_limits_deg: tuple[tuple[str, float], ...] = (
        ("l_forearm", 150.0), ("r_forearm", 150.0), ("l_shin", 150.0), ("r_shin", 150.0),
        ("l_hand", 20.0), ("r_hand", 20.0),
    )  # fmt: skip
    # Links whose bend is measured from their start direction relative to their parent, not from
    # the parent's axis: a hand may start bent off its forearm (59 degrees in every capture of
    # synthesis version 2, whose wrists were all bent; 4-49 in the CMU clips, 1-68 in Boxing's), and
    # 45 degrees off the forearm's axis held such hands off their start pose; 20 degrees from the
    # start follows Boxing's wrists best without letting a hand's few points turn it (docs/init.md,
    # "The hands' bend limit").
    bend_from_start: tuple[str, ...] = ("l_hand", "r_hand")
    canonical_twist: bool = True  # limbs get the spin of the smallest turn from their start (_untwist)
    twist_gain: float = 1.0  # spin kept for links with off-axis children; limbs never spin (0)
    # (link, metres): links fitted as free bodies whose joint may then slide up to this far from where
    # its parent pins it. A shoulder rides on its clavicle, which the skeleton has no link for: pinned
    # to a rigid chest, raised arms put it 3-4 cm off (docs/tracking-notes.md).
    slack_m: tuple[tuple[str, float], ...] = (("l_upperarm", 0.05), ("r_upperarm", 0.05))

    def __post_init__(self) -> None:
        if any(not 0.0 <= s < 1.0 for _, s in self.slack_m):
            raise ValueError(f"joints.slack_m must be in [0, 1) m, got {self.slack_m}")

    def hands_from_forearms(self) -> JointConfig:
        """These limits with the hands' bend measured from the forearms' axes, up to 45 degrees: for
        a start whose hands are not measured but guessed (a template's straight ones, or an
        estimate being refined), which a cone about the start direction would hold them near."""
        hands = (("l_hand", 45.0), ("r_hand", 45.0))
        limits = tuple(kv for kv in self.bend_limits_deg if kv[0] not in dict(hands)) + hands
        rest = tuple(n for n in self.bend_from_start if n not in dict(hands))
        return replace(self, bend_limits_deg=limits, bend_from_start=rest)


@dataclass(frozen=True)
class TrackerConfig:
    """ARTICP settings: the stages' sections plus what spans them."""

    icp: ICPConfig = field(default_factory=_default_icp)  # each level's batched ICP
    model: ModelConfig = field(default_factory=ModelConfig)
    matching: MatchingConfig = field(default_factory=MatchingConfig)
    hypotheses: HypothesisConfig = field(default_factory=HypothesisConfig)
    global_fit: GlobalFitConfig = field(default_factory=GlobalFitConfig)
    joints: JointConfig = field(default_factory=JointConfig)
    denoise: DenoiseConfig = field(default_factory=DenoiseConfig)
    articulation: bool = True  # ablation: False fits every link as a free rigid body
    prediction: str = "centroid"  # "hold" | "centroid" | "velocity" (see Tracker.predict)
    carried: tuple[str, ...] = ()  # links not fitted: they ride rigidly on their parent
    # (link, cap) below icp.max_iterations: a hand's ~60 noisy points jitter about its fit long after
    # it stopped improving.
    link_max_iterations: tuple[tuple[str, int], ...] = (("l_hand", 5), ("r_hand", 5))
    segment_max_dist_m: float = 0.12  # segmentation (model and global fitting): farther points are no link's
    min_points: int = 300  # fewer input points: hold the pose and flag the frame degraded
    compiled: bool = True  # the compiled kernels; False runs their numpy reference (same fits, slower)

    def __post_init__(self) -> None:
        if self.prediction not in PREDICTIONS:
            raise ValueError(f"prediction must be hold, centroid or velocity, got {self.prediction!r}")
        if any(cap < 1 for _, cap in self.link_max_iterations):
            raise ValueError("every link_max_iterations cap must be >= 1")
