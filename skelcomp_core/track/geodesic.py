"""Geodesic extrema of a body's point cloud: where its hands, feet and head end.

A body's extremities are the points farthest from its torso *along its surface*, whatever the pose
(Plagemann et al. 2010, "Real-time identification and localization of body parts from depth
images"; Schwarz et al. 2012). The cloud is thinned to a voxel grid, its voxels linked to their
near neighbours into a graph, and the extrema found one at a time: each is the node farthest, by
shortest path, from the torso's centre and from every extremum found before it (AGEX, accumulative
geodesic extrema). A limb's shortest path back to the centre, each node moved to the mean of the
nodes around it, runs along the limb's axis (`centreline`).

Limbs that touch the body (a hand on a hip) shortcut the graph: then that extremity is not found,
and an elbow or a knee may be found in its place. Callers keep only what they can check.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.spatial import cKDTree

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]


def voxel_means(points_m: F64, size_m: float) -> F64:
    """(V, 3) the mean of the points in each occupied voxel of edge `size_m`."""
    key = np.floor(points_m / size_m).astype(np.int64)
    _, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.ravel()
    n = int(inv.max()) + 1
    sums = np.zeros((n, 3))
    np.add.at(sums, inv, points_m)
    out: F64 = sums / np.bincount(inv, minlength=n)[:, None]
    return out


def neighbour_graph(tree: cKDTree, k: int, max_edge_m: float) -> csr_matrix:
    """Symmetric sparse graph linking each of the tree's points to its k nearest within max_edge_m
    (edge = metres)."""
    nodes_m = tree.data
    dist, idx = tree.query(nodes_m, k=k + 1, distance_upper_bound=max_edge_m)
    rows = np.repeat(np.arange(len(nodes_m)), k)
    d, j = dist[:, 1:].ravel(), idx[:, 1:].ravel()
    ok = np.isfinite(d)
    g = coo_matrix((d[ok], (rows[ok], j[ok])), shape=(len(nodes_m), len(nodes_m))).tocsr()
    out: csr_matrix = g.maximum(g.T).tocsr()
    return out


@dataclass(frozen=True)
class Extrema:
    """A cloud's surface graph and its geodesic extrema."""

    nodes_m: F64  # (V, 3) the graph's nodes (voxel means of the largest connected part)
    tree: cKDTree  # over nodes_m
    centre: int  # the node nearest the nodes' mean: the torso
    extrema: I64  # (E,) node indices, in the order found
    distance_m: F64  # (V,) geodesic distance from the centre
    predecessor: I64  # (V,) the shortest-path tree from the centre (-9999 at the root)

    def path(self, node: int) -> I64:
        """Nodes from `node` back to the centre along the shortest path."""
        out = [int(node)]
        while out[-1] != self.centre and self.predecessor[out[-1]] >= 0:
            out.append(int(self.predecessor[out[-1]]))
        return np.asarray(out, dtype=np.int64)

    def centreline(self, node: int, radius_m: float) -> F64:
        """(P, 3) the path from `node` to the centre, each node moved to the mean of the nodes
        within radius_m of it: a limb's path on its surface pulled onto its axis."""
        path = self.nodes_m[self.path(node)]
        groups = self.tree.query_ball_point(path, radius_m)
        return np.stack([self.nodes_m[g].mean(axis=0) for g in groups])


def geodesic_extrema(
    points_m: F64, count: int = 5, voxel_m: float = 0.025, k: int = 10, max_edge_m: float = 0.05
) -> Extrema:
    """The first `count` accumulative geodesic extrema of a cloud (metres, any frame)."""
    nodes = voxel_means(np.asarray(points_m, dtype=np.float64), voxel_m)
    tree = cKDTree(nodes)
    g = neighbour_graph(tree, k, max_edge_m)
    _, part = connected_components(g, directed=False)
    keep = np.flatnonzero(part == np.bincount(part).argmax())
    if len(keep) < len(nodes):
        nodes = nodes[keep]
        tree = cKDTree(nodes)
        g = neighbour_graph(tree, k, max_edge_m)
    centre = int(tree.query(nodes.mean(axis=0))[1])
    dist, pred = dijkstra(g, indices=centre, return_predecessors=True)
    nearest = dist.copy()
    found: list[int] = []
    for _ in range(min(count, len(nodes) - 1)):
        e = int(np.argmax(np.where(np.isfinite(nearest), nearest, -1.0)))
        found.append(e)
        nearest = np.minimum(nearest, dijkstra(g, indices=e))
    return Extrema(nodes, tree, centre, np.asarray(found, dtype=np.int64), dist, pred.astype(np.int64))


def point_at_distance(line_m: F64, origin_m: F64, length_m: float) -> F64:
    """The first point along polyline `line_m` at straight-line distance `length_m` from origin_m
    (on the segment that crosses that distance; the line's last vertex if it never gets that far)."""
    d = np.linalg.norm(line_m - origin_m, axis=1)
    beyond = np.flatnonzero(d >= length_m)
    if len(beyond) == 0:
        out: F64 = line_m[-1].copy()
        return out
    k = int(beyond[0])
    if k == 0:
        start: F64 = line_m[0].copy()
        return start
    # Solve |a + t (b - a) - origin| = length for t in [0, 1]: the segment crosses the sphere.
    a, ab = line_m[k - 1] - origin_m, line_m[k] - line_m[k - 1]
    qa, qb, qc = float(ab @ ab), 2.0 * float(a @ ab), float(a @ a) - length_m**2
    t = (-qb + np.sqrt(max(qb * qb - 4.0 * qa * qc, 0.0))) / (2.0 * qa) if qa > 0 else 0.0
    crossing: F64 = line_m[k - 1] + min(max(t, 0.0), 1.0) * ab
    return crossing
