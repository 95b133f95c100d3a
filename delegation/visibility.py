"""Shortest paths among polygonal obstacles on a visibility graph (Lozano-Pérez & Wesley 1979).

A shortest path in the plane around polygons bends only at their convex
corners, so the graph's nodes are those corners and its edges the straight
segments between them that miss every obstacle.
"""

from __future__ import annotations

import functools

import numpy as np
import shapely
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra, shortest_path

_MAX_HOPS = 4096  # points whose hops `length` remembers


class VisibilityGraph:
    """Shortest paths around polygons: straight segments between their convex corners."""

    def __init__(self, obstacle, node_zone):
        self.obstacle = obstacle
        shapely.prepare(obstacle)
        self.nodes = convex_corners(node_zone)
        n = len(self.nodes)
        i, j = np.triu_indices(n, 1)
        free = self._visible(self.nodes[i], self.nodes[j])
        self.i, self.j = i[free], j[free]
        self.w = np.linalg.norm(self.nodes[self.i] - self.nodes[self.j], axis=1)
        self._between = None  # corner-to-corner distances, solved on the first `length` call
        self._hops = {}  # point → its distances to the corners in sight (inf where hidden), for `length`

    def _visible(self, a, b, obstacle=None):
        if len(a) == 0:
            return np.zeros(0, dtype=bool)
        obstacle = self.obstacle if obstacle is None else obstacle
        return ~shapely.intersects(shapely.linestrings(np.stack([a, b], axis=1)), obstacle)

    def shortest(self, a, b, near=None):
        """Corner points of the shortest path from a to b (both included), or None.

        ``near`` is the obstacle the first and last hops must miss, when a and b
        themselves are closer to the zones than the graph's obstacle allows.
        """
        n = len(self.nodes)
        ends = np.array([a, b])
        if self._visible(ends[:1], ends[1:])[0]:
            return ends
        ia = np.repeat([n, n + 1], n)
        ib = np.tile(np.arange(n), 2)
        ok = self._visible(ends[ia - n], self.nodes[ib], near)
        rows = np.concatenate([self.i, ia[ok]])
        cols = np.concatenate([self.j, ib[ok]])
        w = np.concatenate([self.w, np.linalg.norm(ends[ia[ok] - n] - self.nodes[ib[ok]], axis=1)])
        graph = csr_matrix((w + 1e-12, (rows, cols)), shape=(n + 2, n + 2))
        dist, pred = dijkstra(graph, directed=False, indices=n, return_predecessors=True)
        if not np.isfinite(dist[n + 1]):
            return None
        path, k = [n + 1], n + 1
        while k != n:
            k = pred[k]
            path.append(k)
        points = np.vstack([self.nodes, ends])
        return points[path[::-1]]

    def length(self, a, b) -> float:
        """Length of the shortest path from a to b; inf when there is none.

        All pairs of corners are solved once, so each call is two vectorised visibility
        tests and a sum: for callers that need many lengths and no path.
        """
        ends = np.array([a, b], dtype=float)
        if self._visible(ends[:1], ends[1:])[0]:
            return float(np.linalg.norm(ends[1] - ends[0]))
        n = len(self.nodes)
        if self._between is None:
            graph = csr_matrix((self.w + 1e-12, (self.i, self.j)), shape=(n, n))
            self._between = shortest_path(graph, directed=False)
        hops = [self._hops_from(e) for e in ends]
        return float(np.min(hops[0][:, None] + self._between + hops[1][None, :], initial=np.inf))

    def _hops_from(self, point) -> np.ndarray:
        """Distances from ``point`` to the corners it sees; remembered, since bidders ask from the same starts."""
        key = point.tobytes()
        if key not in self._hops:
            if len(self._hops) >= _MAX_HOPS:
                self._hops.clear()
            n = len(self.nodes)
            seen = self._visible(np.repeat(point[None], n, axis=0), self.nodes)
            self._hops[key] = np.where(seen, np.linalg.norm(self.nodes - point, axis=1), np.inf)
        return self._hops[key]


def convex_corners(zone) -> np.ndarray:
    """Vertices of the polygons' rings where the boundary turns left once oriented (outer
    rings counter-clockwise, holes clockwise): the only corners a shortest path wraps."""
    corners = []
    for ring in shapely.get_rings(shapely.get_parts(shapely.orient_polygons(zone))):
        xy = np.asarray(ring.coords)[:-1]
        if len(xy) < 3:
            continue
        d_in = xy - np.roll(xy, 1, axis=0)
        d_out = np.roll(xy, -1, axis=0) - xy
        turn = d_in[:, 0] * d_out[:, 1] - d_in[:, 1] * d_out[:, 0]
        corners.append(xy[turn > 0.0])
    return np.vstack(corners) if corners else np.zeros((0, 2))


_TOUCH = 1e-3  # m: a way round may run along a zone's edge, and end on it
_COARSE = 1.0  # m: a bid's way round may cut the zone's rounded corners by this much


def way_round_length(a, b, zone) -> float:
    """Length of the shortest way from a to b that does not enter ``zone``, for quick estimates.

    Straight when the segment misses the zone; the distance stays straight too when there
    is no way round (an end inside the zone). The zone's rounded corners are coarsened
    by a metre: an estimate, asked by every bidder for every part.
    """
    straight = float(np.hypot(b[0] - a[0], b[1] - a[1]))
    if zone is None or zone.is_empty:
        return straight
    x0, y0, x1, y1 = zone.bounds
    if max(a[0], b[0]) < x0 or min(a[0], b[0]) > x1 or max(a[1], b[1]) < y0 or min(a[1], b[1]) > y1:
        return straight
    way = _graph_round(shapely.to_wkb(zone)).length(a, b)
    return way if np.isfinite(way) else straight


@functools.lru_cache(maxsize=16)
def _graph_round(zone_wkb: bytes) -> VisibilityGraph:
    """One graph per zone: bids ask for many ways round the same zones."""
    zone = shapely.from_wkb(zone_wkb).simplify(_COARSE)
    return VisibilityGraph(zone.buffer(-_TOUCH), zone.buffer(_TOUCH, join_style="mitre"))
