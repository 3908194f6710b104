"""The (n, c)-clustered k-d tree of Lien & Bajcsy (Sec. 3.3) and the helpers it needs.

Target points are binned into cells by the direction of their normal (geographic latitude/longitude of
the unit normal) and by their colour (hue, saturation); one k-d tree over 3-D positions is built per
non-empty cell. A query point only searches its own cell and the cells within `neighbour_rings` bins
in every attribute. Because the cell of a query point depends only on its own (fixed) normal and
colour, each point always searches the same subset of the target across ICP iterations, which is what
keeps ICP's monotone convergence (Theorem 3.1).

Cell coordinates, per point, are (lat, lon, hue, sat) bin indices:
- lat in [0, normal_lat_bins): latitude asin(n_z) in [-pi/2, pi/2], uniform in angle, clamped at the
  poles (no wrap);
- lon in [0, normal_lon_bins): longitude atan2(n_y, n_x), uniform in angle, wraps around;
- sat in [0, sat_bins): bin 0 is "grey" (saturation < min_saturation), bins 1..sat_bins-1 split
  [min_saturation, 1] uniformly, so the default sat_bins=2 means grey / coloured;
- hue in [0, hue_bins): uniform on the hue circle, wraps around; grey points have no meaningful hue
  and always get hue bin 0.
Two cells are neighbours when |dlat| <= r, circular |dlon| <= r, |dsat| <= r and, unless one of them
is grey, circular |dhue| <= r (r = neighbour_rings). A grey cell therefore neighbours every hue of the
saturation bins within r, which lets faded colours still match their greyish counterparts.

Known limitation: near the poles longitude bins are geometrically narrow, so two similar normals close
to +-z may fall in non-neighbouring longitude bins; use neighbour_rings >= normal_lon_bins / 2 or fewer
longitude bins if that matters.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from skelcomp_core.jit import kernel

F64 = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
U8 = npt.NDArray[np.uint8]


@dataclass(frozen=True)
class ClusterConfig:
    """Binning of normals and colours for the (n, c)-clustered k-d tree."""

    normal_lat_bins: int = 4  # latitude bins of the unit normal (geographic coordinates)
    normal_lon_bins: int = 8  # longitude bins
    hue_bins: int = 6
    sat_bins: int = 2  # bin 0 = grey (hue-less), bins 1.. split [min_saturation, 1]
    neighbour_rings: int = 1  # search own cell plus cells within this many bins in each attribute
    min_saturation: float = 0.15  # below it, hue is meaningless: one "grey" hue bin

    def __post_init__(self) -> None:
        for name in ("normal_lat_bins", "normal_lon_bins", "hue_bins"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.sat_bins < 2:
            raise ValueError(f"sat_bins must be >= 2 (grey + at least one coloured bin), got {self.sat_bins}")
        if self.neighbour_rings < 0:
            raise ValueError(f"neighbour_rings must be >= 0, got {self.neighbour_rings}")
        if not 0.0 <= self.min_saturation < 1.0:
            raise ValueError(f"min_saturation must be in [0, 1), got {self.min_saturation}")

    @property
    def n_cells(self) -> int:
        return self.normal_lat_bins * self.normal_lon_bins * self.hue_bins * self.sat_bins


@functools.cache
def compatibility_table(cfg: ClusterConfig) -> npt.NDArray[np.bool_]:
    """(C, C) bool over flat cell ids: may a point of cell a match a point of cell b. Built once per
    configuration, it turns the per-candidate neighbour test into one fancy index."""
    lat, lon, hue, sat = np.unravel_index(
        np.arange(cfg.n_cells), (cfg.normal_lat_bins, cfg.normal_lon_bins, cfg.hue_bins, cfg.sat_bins)
    )
    coords = np.stack([lat, lon, hue, sat], axis=1).astype(np.int64)
    table: npt.NDArray[np.bool_] = neighbour_mask(coords, coords, cfg)
    table.setflags(write=False)
    return table


def _as_points(points: npt.ArrayLike, name: str) -> F64:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name} must be (N, 3), got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{name} must be finite")
    return p


def _as_colors(colors: npt.ArrayLike, n: int) -> U8:
    c = np.asarray(colors)
    if c.shape != (n, 3):
        raise ValueError(f"colors must be ({n}, 3), got shape {c.shape}")
    if c.dtype != np.uint8:
        if not np.issubdtype(c.dtype, np.integer) or (c.size and (c.min() < 0 or c.max() > 255)):
            raise ValueError("colors must be uint8 RGB (or integers in [0, 255])")
        c = c.astype(np.uint8)
    return c


def estimate_normals(points: F64, k: int = 12, viewpoints: F64 | None = None) -> F64:
    """Unit normals by PCA of each point's k nearest neighbours (itself included).

    points: (N, 3) float64, any frame, metres. viewpoints: (N, 3) position of the camera that saw each
    point, same frame; the normal is flipped to face it (the sensor only sees surfaces facing it).
    Without viewpoints normals are flipped to point away from the cloud centroid, right for roughly
    convex shapes such as limbs. Returns (N, 3) float64 unit normals, same frame.
    """
    p = _as_points(points, "points")
    n = p.shape[0]
    if k < 3:
        raise ValueError(f"k must be >= 3 for a plane fit, got {k}")
    if n == 0:
        return np.zeros((0, 3))
    if n < 3:
        raise ValueError(f"need at least 3 points to estimate normals, got {n}")
    kk = min(k, n)
    _, nbr = cKDTree(p).query(p, k=kk)
    local = p[nbr]  # (N, k, 3)
    centred = local - local.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", centred, centred)
    # eigh sorts eigenvalues ascending: column 0 is the direction of least spread, the plane normal.
    _, vecs = np.linalg.eigh(cov)
    normals: F64 = vecs[:, :, 0]
    if viewpoints is not None:
        vp = _as_points(viewpoints, "viewpoints")
        if vp.shape != p.shape:
            raise ValueError(f"viewpoints must be {p.shape}, got {vp.shape}")
        towards = vp - p
    else:
        towards = p - p.mean(axis=0)
    flip = np.einsum("ij,ij->i", normals, towards) < 0
    normals[flip] *= -1.0
    out: F64 = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    return out


def rgb_to_hs(colors: U8) -> tuple[F64, F64]:
    """HSV hue and saturation of (N, 3) uint8 RGB colours.

    Returns hue (N,) in [0, 1) (0 = red, 1/3 = green, 2/3 = blue) and saturation (N,) in [0, 1]
    (max - min) / max, both float64. Greys (max == min) get hue 0 and saturation 0.
    """
    c = np.asarray(colors)
    if c.ndim != 2 or c.shape[1] != 3:
        raise ValueError(f"colors must be (N, 3), got shape {c.shape}")
    rgb = c.astype(np.float64) / 255.0
    r, g, b = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    cmax = rgb.max(axis=1)
    cmin = rgb.min(axis=1)
    delta = cmax - cmin
    chroma = delta > 0
    safe = np.where(chroma, delta, 1.0)  # avoid 0/0 for greys; their hue is overwritten below
    h = np.where(
        cmax == r,
        ((g - b) / safe) % 6.0,
        np.where(cmax == g, (b - r) / safe + 2.0, (r - g) / safe + 4.0),
    )
    hue = np.where(chroma, h / 6.0, 0.0)
    hue = np.where(hue >= 1.0, 0.0, hue)  # float rounding of (x % 6) / 6 can give exactly 1
    sat = np.where(cmax > 0, delta / np.where(cmax > 0, cmax, 1.0), 0.0)
    return hue.astype(np.float64), sat.astype(np.float64)


def cell_coordinates(normals: F64, colors: U8, cfg: ClusterConfig) -> IntArray:
    """(N, 4) int64 (lat, lon, hue, sat) bin indices of points with (N, 3) normals and uint8 RGB colours.

    Normals need not be unit length (they are normalised) but must be non-zero.
    """
    nrm = np.asarray(normals, dtype=np.float64)
    if nrm.ndim != 2 or nrm.shape[1] != 3:
        raise ValueError(f"normals must be (N, 3), got shape {nrm.shape}")
    length = np.linalg.norm(nrm, axis=1)
    if not np.all(np.isfinite(length)) or np.any(length <= 0):
        raise ValueError("normals must be finite and non-zero")
    u = nrm / length[:, None]
    col = _as_colors(colors, nrm.shape[0])

    lat = np.arcsin(np.clip(u[:, 2], -1.0, 1.0))  # [-pi/2, pi/2]
    lat_bin = np.minimum(np.floor((lat + np.pi / 2) / np.pi * cfg.normal_lat_bins), cfg.normal_lat_bins - 1)
    lon = np.arctan2(u[:, 1], u[:, 0])  # (-pi, pi]
    lon_bin = np.floor((lon + np.pi) / (2 * np.pi) * cfg.normal_lon_bins) % cfg.normal_lon_bins

    hue, sat = rgb_to_hs(col)
    grey = sat < cfg.min_saturation
    n_col = cfg.sat_bins - 1
    sat_col = np.minimum(np.floor((sat - cfg.min_saturation) / (1.0 - cfg.min_saturation) * n_col), n_col - 1)
    sat_bin = np.where(grey, 0, 1 + np.maximum(sat_col, 0))
    hue_bin = np.where(grey, 0, np.floor(hue * cfg.hue_bins) % cfg.hue_bins)
    return np.stack([lat_bin, lon_bin, hue_bin, sat_bin], axis=1).astype(np.int64)


def cell_ids(normals: F64, colors: U8, cfg: ClusterConfig) -> IntArray:
    """(N,) int64 flat cell ids of points with (N, 3) non-zero normals and uint8 RGB colours: the
    compiled `cell_coordinates` followed by `flat_cell_id`, in one pass (same ids, tested)."""
    nrm = np.ascontiguousarray(normals, dtype=np.float64)
    if nrm.ndim != 2 or nrm.shape[1] != 3:
        raise ValueError(f"normals must be (N, 3), got shape {nrm.shape}")
    col = np.ascontiguousarray(_as_colors(colors, nrm.shape[0]))
    out, bad = _cell_ids(
        nrm, colour_cells(col, cfg), cfg.normal_lat_bins, cfg.normal_lon_bins, colour_count(cfg),
        normal_bounds(cfg),
    )  # fmt: skip
    if bad:
        raise ValueError("normals must be finite and non-zero")
    return out


def colour_count(cfg: ClusterConfig) -> int:
    """How many colour cells (hue x saturation) each normal cell has."""
    return cfg.hue_bins * cfg.sat_bins


def colour_cells(colors: U8, cfg: ClusterConfig) -> IntArray:
    """(N,) the colour part hue * sat_bins + sat of the flat cell ids of (N, 3) uint8 RGB colours
    (a flat id is normal_cell * colour_count + colour_cell). A model's colours never change, so
    the tracker computes this once and only the normal part per pose."""
    col = np.ascontiguousarray(_as_colors(colors, len(colors)))
    return _colour_cells(col, cfg.hue_bins, cfg.sat_bins, cfg.min_saturation)


@kernel
def _colour_cells(col: U8, n_hue: int, n_sat: int, min_sat: float) -> IntArray:
    n = col.shape[0]
    out = np.empty(n, np.int64)
    n_col = n_sat - 1
    for i in range(n):
        r, g, b = col[i, 0] / 255.0, col[i, 1] / 255.0, col[i, 2] / 255.0
        cmax = max(r, g, b)
        delta = cmax - min(r, g, b)
        hue = 0.0
        if delta > 0:
            if cmax == r:
                h = ((g - b) / delta) % 6.0
            elif cmax == g:
                h = (b - r) / delta + 2.0
            else:
                h = (r - g) / delta + 4.0
            hue = h / 6.0
            if hue >= 1.0:
                hue = 0.0
        sat = delta / cmax if cmax > 0 else 0.0
        if sat < min_sat:
            out[i] = 0
        else:
            sat_col = min(np.floor((sat - min_sat) / (1.0 - min_sat) * n_col), n_col - 1)
            sat_bin = 1 + int(max(sat_col, 0.0))
            out[i] = int(np.floor(hue * n_hue) % n_hue) * n_sat + sat_bin
    return out


@functools.cache
def normal_bounds(cfg: ClusterConfig) -> F64:
    """The bin edges `normal_cell` compares a unit normal with instead of taking its latitude and
    longitude: (n_lat - 1) values of n_z at the latitude edges, then (n_lon - 1) cosines of the
    longitude edges."""
    k_lat = np.arange(1, cfg.normal_lat_bins)
    k_lon = np.arange(1, cfg.normal_lon_bins)
    lat = np.sin(-np.pi / 2 + np.pi * k_lat / cfg.normal_lat_bins)
    lon = np.cos(-np.pi + 2 * np.pi * k_lon / cfg.normal_lon_bins)
    edges = np.concatenate([lat, lon])
    # sin and cos of multiples of pi/2 come out ~1e-16 off zero: snap them, so an axis-aligned normal
    # bins as its exact angle does.
    out: F64 = np.where(np.abs(edges) < 1e-12, 0.0, edges)
    out.setflags(write=False)
    return out


@kernel
def normal_cell(x: float, y: float, z: float, n_lat: int, n_lon: int, bounds: F64) -> int:
    """lat * n_lon + lon of a normal (any non-zero length), as `cell_coordinates` bins it (its
    latitude asin(n_z) and longitude atan2(n_y, n_x), by comparisons with `normal_bounds` instead of
    the inverse functions); -1 for a zero or non-finite normal."""
    length = np.sqrt(x * x + y * y + z * z)
    if not 0 < length < np.inf:
        return -1
    # Compared unnormalized: z / length >= edge where z >= edge * length.
    lat = 0
    for k in range(n_lat - 1):
        if bounds[k] * length <= z:
            lat += 1
    # The longitude edges phi_k = -pi + 2 pi k / n_lon: on the upper half (y >= 0, phi in [0, pi])
    # phi >= phi_k where cos(phi) <= cos(phi_k) for the edges in [0, pi]; on the lower half (phi in
    # (-pi, 0)) where cos(phi) >= cos(phi_k) for the edges in [-pi, 0]. cos(phi) = x / r.
    r = np.sqrt(x * x + y * y)
    if r == 0:
        x, r = 1.0, 1.0  # atan2(0, 0) = 0
    upper = y > 0 or (y == 0 and not np.signbit(y))
    lon = 0
    for k in range(1, n_lon):
        edge_upper = 2 * k >= n_lon  # phi_k >= 0
        ck = bounds[n_lat - 1 + k - 1] * r
        if upper:
            if not edge_upper or x <= ck:
                lon += 1
        elif not edge_upper and x >= ck:
            lon += 1
    if upper and x == -r:
        lon = 0  # phi = pi exactly: floor gives n_lon, which wraps to 0
    return lat * n_lon + lon % n_lon


@kernel
def _cell_ids(
    nrm: F64, colour: IntArray, n_lat: int, n_lon: int, n_colour: int, bounds: F64
) -> tuple[IntArray, bool]:
    n = nrm.shape[0]
    out = np.empty(n, np.int64)
    for i in range(n):
        c = normal_cell(nrm[i, 0], nrm[i, 1], nrm[i, 2], n_lat, n_lon, bounds)
        if c < 0:
            return out, True
        out[i] = c * n_colour + colour[i]
    return out, False


def flat_cell_id(coords: IntArray, cfg: ClusterConfig) -> IntArray:
    """(N,) flat ids of (N, 4) (lat, lon, hue, sat) cell coordinates, in [0, cfg.n_cells)."""
    lat, lon, hue, sat = coords[:, 0], coords[:, 1], coords[:, 2], coords[:, 3]
    out: IntArray = ((lat * cfg.normal_lon_bins + lon) * cfg.hue_bins + hue) * cfg.sat_bins + sat
    return out


def _circular_distance(a: IntArray, b: IntArray, n: int) -> IntArray:
    d = np.abs(a - b) % n
    out: IntArray = np.minimum(d, n - d)
    return out


def neighbour_mask(query_cells: IntArray, cells: IntArray, cfg: ClusterConfig) -> npt.NDArray[np.bool_]:
    """(G, C) bool: which of the (C, 4) `cells` a point in each of the (G, 4) `query_cells` may match."""
    return compatible(query_cells[:, None, :], cells[None, :, :], cfg)


def compatible(q: IntArray, c: IntArray, cfg: ClusterConfig) -> npt.NDArray[np.bool_]:
    """Elementwise over broadcastable (..., 4) cell coordinates: may a point in cell q match cell c?"""
    r = cfg.neighbour_rings
    ok_lat = np.abs(q[..., 0] - c[..., 0]) <= r
    ok_lon = _circular_distance(q[..., 1], c[..., 1], cfg.normal_lon_bins) <= r
    ok_hue = _circular_distance(q[..., 2], c[..., 2], cfg.hue_bins) <= r
    ok_hue |= (q[..., 3] == 0) | (c[..., 3] == 0)  # grey has no hue: it matches any hue
    ok_sat = np.abs(q[..., 3] - c[..., 3]) <= r
    out: npt.NDArray[np.bool_] = ok_lat & ok_lon & ok_hue & ok_sat
    return out


def _query_prelude(points: F64, normals: F64, max_dist_m: float) -> tuple[F64, int, float, F64, IntArray]:
    """Checked query points, their count, scipy's distance bound and an all-miss result to fill."""
    q = _as_points(points, "points")
    m = q.shape[0]
    ub = _upper_bound(max_dist_m)
    if np.asarray(normals).shape != (m, 3):
        raise ValueError(f"normals must be ({m}, 3), got shape {np.asarray(normals).shape}")
    dist, idx = _empty_result(m)
    return q, m, ub, dist, idx


def _empty_result(m: int) -> tuple[F64, IntArray]:
    return np.full(m, np.inf), np.full(m, -1, dtype=np.int64)


def _upper_bound(max_dist_m: float) -> float:
    if np.isnan(max_dist_m) or max_dist_m < 0:
        raise ValueError(f"max_dist_m must be >= 0, got {max_dist_m}")
    # scipy's bound is exclusive; nudge it so a neighbour at exactly max_dist_m is found, then
    # enforce the inclusive bound ourselves.
    return float(np.nextafter(max_dist_m, np.inf))


class PlainKDTree:
    """One k-d tree over all target positions; the ablation baseline with NCKDTree's query signature."""

    def __init__(self, points: F64) -> None:
        """points: (N, 3) float64 target positions, any frame, metres."""
        self.points = _as_points(points, "points")
        self._tree: Any = cKDTree(self.points) if len(self.points) else None

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def query(
        self,
        points: F64,
        normals: F64 | None = None,
        colors: U8 | None = None,
        max_dist_m: float = np.inf,
    ) -> tuple[F64, IntArray]:
        """Nearest target point of each (M, 3) query point (same frame); normals/colors are ignored.

        Returns dist (M,) float64 metres and index (M,) int64 into the target points; inf / -1 where
        nothing lies within max_dist_m (inclusive).
        """
        q = _as_points(points, "points")
        ub = _upper_bound(max_dist_m)
        if len(q) == 0 or self._tree is None:
            return _empty_result(len(q))
        d, j = self._tree.query(q, k=1, distance_upper_bound=ub)
        dist = np.asarray(d, dtype=np.float64)
        idx = np.asarray(j, dtype=np.int64)
        miss = ~(dist <= max_dist_m)
        dist[miss] = np.inf
        idx[miss] = -1
        return dist, idx

    def candidates(
        self,
        points: F64,
        k: int,
        bound_m: float,
        query_cells: IntArray | None = None,
        targets: npt.NDArray[np.bool_] | None = None,
    ) -> Candidates:
        """The k nearest target points within bound_m of each query point; those among `targets`
        (default: all) are allowed."""
        return _candidates(self._tree, len(self.points), points, k, bound_m, None, targets)


class NCKDTree:
    """(n, c)-clustered k-d tree over target points (Lien & Bajcsy Sec. 3.3, Fig. 3)."""

    def __init__(
        self,
        points: F64,
        normals: F64,
        colors: U8,
        cfg: ClusterConfig | None = None,
        cells: IntArray | None = None,
    ) -> None:
        """points, normals: (N, 3) float64, same frame (metres / unit vectors); colors: (N, 3) uint8 RGB.

        `cells` may pass the points' (N, 4) cell coordinates when the caller already has them (a
        tracker bins each frame once and builds many trees over subsets of it).
        """
        self.cfg = cfg if cfg is not None else ClusterConfig()
        self.points = _as_points(points, "points")
        n = self.points.shape[0]
        if np.asarray(normals).shape != (n, 3):
            raise ValueError(f"normals must be ({n}, 3), got shape {np.asarray(normals).shape}")
        if cells is not None and np.asarray(cells).shape != (n, 4):
            raise ValueError(f"cells must be ({n}, 4), got shape {np.asarray(cells).shape}")
        self.cells: IntArray = (
            cell_coordinates(normals, _as_colors(colors, n), self.cfg)
            if cells is None
            else np.asarray(cells, dtype=np.int64)
        )
        self._flat: IntArray = flat_cell_id(self.cells, self.cfg)
        self._groups: tuple[IntArray, list[IntArray]] | None = None  # built on first exact query
        self._trees_cache: list[Any] | None = None  # per-cell trees, built on first exact query
        # One tree over all points serves the fast path of `query`: k nearest candidates, filtered by
        # cell; only points whose k candidates are all in forbidden cells fall back to the per-cell
        # trees. The result is the same exact cell-restricted nearest neighbour.
        self._all: Any = cKDTree(self.points) if n else None

    @staticmethod
    def plain(points: F64) -> PlainKDTree:
        """Ablation: a single k-d tree that ignores normals and colours."""
        return PlainKDTree(points)

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def _cell_groups(self) -> tuple[IntArray, list[IntArray]]:
        """(C, 4) coordinates of the non-empty cells and each one's member indices (ascending)."""
        if self._groups is None:
            uniq, first, inv = np.unique(self._flat, return_index=True, return_inverse=True)
            # Original indices grouped by cell: a stable sort keeps each group in ascending order.
            order = np.argsort(inv, kind="stable")
            bounds = np.searchsorted(inv[order], np.arange(len(uniq) + 1))
            members = [order[bounds[c] : bounds[c + 1]].astype(np.int64) for c in range(len(uniq))]
            self._groups = (self.cells[first], members)
        return self._groups

    @property
    def _members(self) -> list[IntArray]:
        return self._cell_groups()[1]

    @property
    def _cell_coords(self) -> IntArray:
        return self._cell_groups()[0]

    @property
    def _trees(self) -> list[Any]:
        if self._trees_cache is None:
            self._trees_cache = [cKDTree(self.points[m]) for m in self._members]
        return self._trees_cache

    @property
    def n_nonempty_cells(self) -> int:
        return len(self._members)

    def query(
        self,
        points: F64,
        normals: F64,
        colors: U8,
        max_dist_m: float = np.inf,
        candidates: int = 8,
        exact: bool = True,
        query_cells: IntArray | None = None,
    ) -> tuple[F64, IntArray]:
        """Nearest target point among the cells neighbouring each query point's own cell.

        points, normals: (M, 3) float64 in the target's frame; colors: (M, 3) uint8 RGB. Returns dist
        (M,) float64 metres and index (M,) int64 into the original target points; inf / -1 where no
        allowed target point lies within max_dist_m (inclusive). One vectorized k-nearest query
        (k = `candidates`) answers almost every point; the rest go to `query_cells` when `exact`,
        or count as unmatched otherwise (what a real-time tracker wants: a point whose nearest
        candidates all face elsewhere or have another colour is an outlier anyway).
        """
        q, m, _, dist, idx = _query_prelude(points, normals, max_dist_m)
        if m == 0 or self._all is None:
            return dist, idx
        qcells = (
            cell_coordinates(normals, _as_colors(colors, m), self.cfg) if query_cells is None else query_cells
        )
        c = self.candidates(q, max(1, candidates), max_dist_m, qcells)
        first = np.argmax(c.ok, axis=1)
        has = c.ok[np.arange(m), first]
        rows = np.flatnonzero(has)
        dist[rows] = c.dist[rows, first[rows]]
        idx[rows] = c.idx[rows, first[rows]]
        # No allowed candidate, yet all k were in range: an allowed point may lie further out.
        unresolved = np.flatnonzero(~has & (c.idx[:, -1] >= 0))
        if unresolved.size and exact:
            du, iu = self.query_cells(
                q[unresolved], np.asarray(normals)[unresolved], _as_colors(colors, m)[unresolved], max_dist_m
            )
            dist[unresolved] = du
            idx[unresolved] = iu
        miss = ~(dist <= max_dist_m)
        dist[miss] = np.inf
        idx[miss] = -1
        return dist, idx

    def candidates(
        self,
        points: F64,
        k: int,
        bound_m: float,
        query_cells: IntArray | None = None,
        targets: npt.NDArray[np.bool_] | None = None,
    ) -> Candidates:
        """The k nearest target points within bound_m of each query point, and which of them may be
        matched: in a cell neighbouring the query's (`query_cells`: (M, 4) cell coordinates of the
        queries) and among `targets` (default: all)."""
        if query_cells is None:
            raise ValueError("NCKDTree.candidates needs the query points' cells")
        allowed = (compatibility_table(self.cfg), flat_cell_id(query_cells, self.cfg), self._flat)
        return _candidates(self._all, len(self.points), points, k, bound_m, allowed, targets)

    def query_cells(
        self, points: F64, normals: F64, colors: U8, max_dist_m: float = np.inf
    ) -> tuple[F64, IntArray]:
        """Nearest target point among the cells neighbouring each query point's own cell.

        points, normals: (M, 3) float64 in the target's frame; colors: (M, 3) uint8 RGB. Returns dist
        (M,) float64 metres and index (M,) int64 into the original target points; inf / -1 where no
        allowed target point lies within max_dist_m (inclusive).
        """
        q, m, ub, dist, idx = _query_prelude(points, normals, max_dist_m)
        if m == 0 or not self._trees:
            return dist, idx
        qcells = cell_coordinates(normals, _as_colors(colors, m), self.cfg)
        quniq, qfirst, qinv = np.unique(
            flat_cell_id(qcells, self.cfg), return_index=True, return_inverse=True
        )
        order = np.argsort(qinv, kind="stable")
        bounds = np.searchsorted(qinv[order], np.arange(len(quniq) + 1))
        allowed = neighbour_mask(qcells[qfirst], self._cell_coords, self.cfg)  # (G, C)

        # Loop over query cells and their neighbour cells; each tree is queried with a whole group.
        for g in range(len(quniq)):
            members = order[bounds[g] : bounds[g + 1]]
            qp = q[members]
            best_d = np.full(len(members), np.inf)
            best_i = np.full(len(members), -1, dtype=np.int64)
            for c in np.flatnonzero(allowed[g]):
                d, j = self._trees[c].query(qp, k=1, distance_upper_bound=ub)
                better = d < best_d  # misses come back as inf, never better
                best_d[better] = d[better]
                best_i[better] = self._members[c][j[better]]
            dist[members] = best_d
            idx[members] = best_i
        miss = ~(dist <= max_dist_m)
        dist[miss] = np.inf
        idx[miss] = -1
        return dist, idx


@dataclass(frozen=True)
class Candidates:
    """k nearest target points of M query points: distances (M, k) (inf past the bound), indices
    (M, k) into the targets (-1 past the bound) and whether each may be matched (M, k)."""

    dist: F64
    idx: IntArray
    ok: npt.NDArray[np.bool_]


def _candidates(
    tree: Any,
    n: int,
    points: F64,
    k: int,
    bound_m: float,
    allowed: tuple[npt.NDArray[np.bool_], IntArray, IntArray] | None,
    targets: npt.NDArray[np.bool_] | None = None,
) -> Candidates:
    m = len(points)
    if m == 0 or tree is None or n == 0:
        return Candidates(np.full((m, k), np.inf), np.full((m, k), -1, np.int64), np.zeros((m, k), bool))
    kk = min(k, n)
    d, j = tree.query(points, k=kk, distance_upper_bound=_upper_bound(bound_m))
    d = np.asarray(d, dtype=np.float64).reshape(m, kk)
    j = np.asarray(j, dtype=np.int64).reshape(m, kk)
    if kk < k:  # fewer targets than k: pad with misses
        d = np.hstack([d, np.full((m, k - kk), np.inf)])
        j = np.hstack([j, np.full((m, k - kk), n, np.int64)])
    valid = j < n
    j = np.where(valid, j, -1)
    ok = valid.copy()
    if allowed is not None:
        table, qflat, tflat = allowed
        ok &= table[qflat[:, None], tflat[np.maximum(j, 0)]]
    if targets is not None:
        ok &= targets[np.maximum(j, 0)]
    return Candidates(d, j, ok)


_FAR = 1e3  # metres: where a missing cache candidate is put


class NeighbourCache:
    """Nearest allowed target of query points that move a little between calls (ICP iterations).

    `bind` asks the tree once for each point's k nearest candidates within max_dist_m + margin_m of
    where it is now, and keeps the allowed ones. `query` then answers from that cache wherever that
    is provably the tree's answer: a target outside the cache lies at least r_k - |x - x0| from the
    point's new position x (x0 where it was bound, r_k its k-th candidate's distance from x0, or the
    search bound when fewer were found), so the best cached candidate is the nearest allowed one
    whenever it is closer than that, and "nothing within max_dist_m" is certain when max_dist_m is.
    Rows that fail the test are bound again where they are now. The answer is the nearest allowed
    target among the k nearest, the same rule as `NCKDTree.query(..., exact=False)` with k
    candidates, at the cost of a gather per call instead of a tree search.

    With refresh_m > 0 a row that fails the test is bound again only once it has moved more than
    refresh_m from where it was bound; until then its answer is the nearest allowed one of the
    candidates it was bound to (no longer always the tree's: a trimmed outlier whose allowed target
    lies past its cached candidates no longer costs a tree search every iteration).
    """

    def __init__(
        self, tree: NCKDTree | PlainKDTree, k: int, max_dist_m: float, margin_m: float, refresh_m: float = 0.0
    ) -> None:
        if k < 1 or max_dist_m <= 0 or margin_m < 0 or refresh_m < 0:
            raise ValueError("need k >= 1, max_dist_m > 0, margin_m >= 0 and refresh_m >= 0")
        self.tree, self.k, self.max_dist_m, self.margin_m = tree, k, max_dist_m, margin_m
        self.refresh_m = refresh_m
        self.targets = tree.points
        self.rebinds = 0  # rows bound again because they moved too far (for diagnostics)

    def bind(
        self, points: F64, query_cells: IntArray | None = None, targets: npt.NDArray[np.bool_] | None = None
    ) -> None:
        """Cache candidates for (N, 3) query points at their current positions; only the tree's
        points in `targets` (default: all) may be matched."""
        self._cells = query_cells
        self._targets = targets
        x = np.array(points, dtype=np.float64)
        self._anchor = x
        (self._cand, self._rel, self._rel_sq, self._reach), _ = self._candidates_at(np.arange(len(x)), x)

    def _candidates_at(
        self, rows: IntArray, x: F64
    ) -> tuple[tuple[IntArray, F64, F64, F64], tuple[F64, IntArray]]:
        """The cache entries of `rows` bound at positions x (M, 3): candidate indices (M, k), their
        coordinates relative to x (M, k, 3) and squared lengths (M, k), and the reach (M,) within
        which every target is among them; and the rows' answers at x, as `query` gives them."""
        bound = self.max_dist_m + self.margin_m
        cells = None if self._cells is None else self._cells[rows]
        c = self.tree.candidates(x, self.k, bound, cells, self._targets)
        cand = np.where(c.ok, c.idx, -1)
        # A missing candidate sits far away (_FAR): never the nearest within max_dist_m.
        rel = np.where(c.ok[:, :, None], self.targets[np.maximum(cand, 0)] - x[:, None, :], _FAR)
        rel_sq = np.einsum("mki,mki->mk", rel, rel)
        reach = np.where(np.isfinite(c.dist[:, -1]), c.dist[:, -1], bound)
        best = np.argmin(rel_sq, axis=1)
        r = np.arange(len(x))
        return (cand, rel, rel_sq, reach), (np.sqrt(rel_sq[r, best]), cand[r, best])

    def _bind_rows(self, rows: IntArray, x: F64) -> tuple[F64, IntArray]:
        """Bind `rows` again at positions x (M, 3); returns their answers there."""
        (cand, rel, rel_sq, reach), answer = self._candidates_at(rows, x)
        self._anchor[rows] = x
        self._cand[rows] = cand
        self._rel[rows] = rel
        self._rel_sq[rows] = rel_sq
        self._reach[rows] = reach
        return answer

    def query(self, points: F64, rows: IntArray | None = None) -> tuple[F64, IntArray]:
        """Nearest allowed target of each (M, 3) point, the cached query points `rows` (default: all,
        in order) moved there. Returns dist (M,) metres and index (M,) into the targets; inf / -1 past
        max_dist_m."""
        x = np.asarray(points, dtype=np.float64)
        if rows is None:
            anchor, reach, rel, rel_sq, cand = self._anchor, self._reach, self._rel, self._rel_sq, self._cand
        else:
            anchor, reach = self._anchor[rows], self._reach[rows]
            rel, rel_sq, cand = self._rel[rows], self._rel_sq[rows], self._cand[rows]
        # |c - x|^2 = |c - x0|^2 - 2 (c - x0) . (x - x0) + |x - x0|^2, x0 the anchor: the last term is
        # the same for every candidate of a point, so it only enters the winner's distance.
        off = x - anchor
        moved2 = np.einsum("mi,mi->m", off, off)
        d2 = rel_sq - 2.0 * np.einsum("mki,mi->mk", rel, off)
        best = np.argmin(d2, axis=1)
        r = np.arange(len(x))
        dist = np.sqrt(np.maximum(d2[r, best] + moved2, 0.0))
        idx = cand[r, best]
        moved = np.sqrt(moved2)
        unsure = np.flatnonzero(
            (moved > self.refresh_m) & (np.minimum(dist, self.max_dist_m) > reach - moved)
        )
        if unsure.size:
            self.rebinds += unsure.size
            moved_rows = unsure if rows is None else rows[unsure]
            dist[unsure], idx[unsure] = self._bind_rows(moved_rows, x[unsure])
        miss = ~(dist <= self.max_dist_m)
        dist[miss] = np.inf
        idx[miss] = -1
        return dist, idx


def warm_up() -> None:
    """Compile (or load) this module's kernels on a tiny input."""
    cell_ids(np.array([[0.0, 0.0, 1.0]]), np.array([[10, 200, 30]], np.uint8), ClusterConfig())
