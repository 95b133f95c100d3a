"""Region partitioning for multi-UAV coverage.

Method: a *balanced additively weighted geodesic Voronoi partition on a grid*,
a discrete semi-discrete optimal-transport scheme in the spirit of DARP
(Kapoutsis, Chatzichristofis & Kosmatopoulos, "DARP: Divide Areas Algorithm
for Optimal Multi-Robot Coverage Path Planning", J. Intell. Robot. Syst. 86,
2017). A planar region in metres is split into ``n`` connected, compact parts
whose areas are proportional to the agents' weights (sweep rates):

1. **Grid.** Square cells of side ``h`` are laid over the bounding box so that
   the region holds about ``clamp(n * cells_per_part, min_cells, max_cells)``
   cells. Blocks of cells, then cells, whose closed square lies in the region's
   interior are found with a prepared predicate; only boundary cells are
   intersected with the region, so every cell carries its exact clipped area.
   A cell that the region cuts apart (a thin wall through it) contributes one
   node per piece.
2. **Graph.** 8-neighbour grid graph with edge lengths ``h`` and ``h*sqrt(2)``.
   Two nodes beside a boundary share an edge only if their common side has
   positive length inside the region on both sides, so thin walls and holes
   block it; a diagonal only if the 2x2 block around it is 4-connected, so it
   never cuts a wall's corner. The graph must be connected.
3. **Sites.** Area-weighted k-means (k-means++ seeding, Arthur & Vassilvitskii
   2007) of the cell centres, snapped to distinct cells and matched to the
   agents by the Hungarian method (Kuhn 1955) on start-to-site distance, so
   each part grows around a site near its agent's start.
4. **Assignment.** Cell ``j`` goes to ``argmin_i D_i(j) - w_i``, with ``D_i``
   the geodesic (graph) distance from site ``i`` and ``w`` additive weights,
   computed by one multi-source Dijkstra from virtual nodes joined to each
   site by an edge of length ``max(w) - w_i + h``. Key property: *additively
   weighted geodesic Voronoi cells are connected*, because a cell's
   predecessor on the shortest path from its site is assigned to the same
   site (the Dijkstra forest is the partition). Parts are thus 8-connected;
   cells that hang on their part only by a corner are handed to the
   4-adjacent part they share most sides with, so every part is 4-connected
   and its polygon a single ``Polygon``.
5. **Balancing.** ``w`` solves the semi-discrete transport dual, whose gradient
   is ``T - A(w)`` (targets minus part areas), by damped Newton steps
   (Kitagawa, Merigot & Thibert, J. Eur. Math. Soc. 21, 2019). The Jacobian is
   modelled by the interface lengths ``l_ik`` between parts,
   ``dA_i/dw_k = -c l_ik`` and ``dA_i/dw_i = c sum_k l_ik``: raising ``w_i``
   pushes every boundary of part ``i`` outwards. Its diagonal alone gives the
   update ``w_i += (T_i - A_i) / (c L_i)``; the full interface Laplacian also
   couples neighbours and converges in a few steps. The best ``w`` is kept.
6. **Lloyd.** Steps 4-5 are repeated ``lloyd_iterations`` times after moving
   each site to the cell of its part nearest the part's area-weighted
   centroid (Lloyd 1982), which keeps parts compact. Before each round the
   agents are re-matched (Hungarian) to the balanced parts by start-to-part
   distance, since balancing can let a heavy agent's part swallow a light
   agent's start.
7. **Exchange.** Grid distances tie along whole rows and diagonals, so areas
   move in jumps that no single ``w`` resolves. The remaining residual is
   routed over the part adjacency graph as a Laplacian flow, and each flow is
   met by moving the boundary cells with the smallest Voronoi margin
   ``(D_i - w_i) - (D_k - w_k)``, ties going to the cell Euclidean-nearer to
   the receiving site: the weighted Voronoi refined at cell resolution.
8. **Polygons.** Each part is the union of its full grid squares intersected
   with the region (pieces of cut cells are already clipped). The squares tile
   the bounding box, so parts never overlap and their union is the region. A
   part that still comes out in pieces keeps its largest; the others join the
   neighbouring part they share most boundary with.
9. **Overlap.** Each part is grown by ``part_overlap_m`` into its
   neighbours, within the region (``scan_parts``): neighbouring agents then
   map a common band, on which registration aligns their clouds (issue 12).
   The balance and compactness figures are those of the tiling.

The result carries its own quality figures: area errors and Polsby-Popper
compactness ``4 pi A / P^2`` (Polsby & Popper, Yale Law Policy Rev. 9, 1991).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import shapely
from pydantic import BaseModel, ConfigDict, Field, model_validator
from scipy.optimize import linear_sum_assignment
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.spatial import cKDTree

__all__ = ["PartitionConfig", "PartitionError", "PartitionResult", "overlapping_parts", "partition_region"]

_BLOCK = 8  # cells per side of the coarse blocks used to classify the grid
_SIDE_SAMPLES = 8  # points probed along a shared side for a passage
_DENSE_SAMPLES = 256  # probes where the first pass left the graph split
_PROBE_OFFSET = 1e-4  # probes step this fraction of h off the side; thinner walls are ignored
_MIN_CELL_AREA = 1e-9  # cells clipped below this fraction of h^2 are dropped
_KMEANS_STEPS = 8  # Lloyd steps of the initial k-means
_KMEANS_SAMPLE = 64  # cells per site fed to k-means; the Lloyd rounds refine the sites anyway
_JACOBIAN_SCALE = 0.75  # c above: a shared boundary moves ~d/|grad(D_i - D_k)|, with |grad| in (1, 2]
_LOOSE_TOLERANCE = 0.05  # Lloyd rounds before the last only place sites: rough balance will do
_MAX_HALVINGS = 5  # Newton step halvings before balancing is declared stalled
_EXCHANGE_PASSES = 24  # boundary-cell exchange passes after the last round
_EXCHANGE_PATIENCE = 4  # passes without improvement before the exchange stops
_MIN_EXCHANGE = 0.25  # smallest flow, in cells, still worth moving a cell for
_STRAY_PASSES = 8  # stray components are merged in at most this many passes
# Two parts grown by 15 m share a 30 m band; registration erodes 6 m off its edges and needs walls and roofs in it
# to pin a horizontal shift (registration.incremental): measured in the README, registration on the bus.
PART_OVERLAP_M = 15.0


class PartitionError(ValueError):
    """The region, weights or starts cannot be partitioned; the message says why."""


class PartitionConfig(BaseModel):
    """Grid resolution and stopping rules of :func:`partition_region`."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    cells_per_part: int = Field(600, ge=1, description="grid resolution target per part")
    max_cells: int = Field(60_000, ge=1, description="upper bound on grid cells")
    min_cells: int = Field(4_000, ge=1, description="lower bound on grid cells")
    cells_smallest_part: int = Field(300, ge=1, description="grid resolution target for the smallest part")
    anchor_share: float = Field(0.25, ge=0, description="parts below this × 1/n grow from the cell nearest their start")
    anchor_max_error: float = Field(
        0.01, gt=0, description="anchored partitions less balanced than this are redone unanchored"
    )
    balance_tolerance: float = Field(0.002, gt=0, description="relative area error that stops balancing")
    max_balance_iterations: int = Field(400, ge=1, description="assignments per balancing run")
    lloyd_iterations: int = Field(4, ge=0, description="site re-centring rounds")
    part_overlap_m: float = Field(
        PART_OVERLAP_M,
        ge=0,
        description="each part grows this far into its neighbours (within the region), so neighbouring agents "
        "map a common band that registration aligns them on",
    )

    @model_validator(mode="after")
    def _cell_bounds_ordered(self) -> PartitionConfig:
        if self.min_cells > self.max_cells:
            raise ValueError(f"min_cells ({self.min_cells}) exceeds max_cells ({self.max_cells})")
        return self


@dataclass(frozen=True)
class PartitionResult:
    """Parts of a region, one per agent in input order, with their quality figures."""

    parts: list[shapely.Polygon]
    target_areas: np.ndarray  # m^2, region area shared in proportion to the weights
    areas: np.ndarray  # m^2, of the returned polygons
    area_errors: np.ndarray  # (areas - target) / target
    compactness: np.ndarray  # Polsby-Popper 4 pi A / P^2 per part
    cell_size: float  # m, grid cell side
    iterations: int  # balancing iterations: assignments plus exchange passes, all rounds
    sites: np.ndarray  # (n, 2) m, a point of the cell each part grew from; inside its part
    n_cells: int  # graph nodes: grid cells covering the region, cut cells counted per piece
    # Each part grown by part_overlap_m into its neighbours, within the region: what its agent scans. The parts
    # above tile the region; these overlap, so neighbouring agents map a common band. The figures are the tiles'.
    scan_parts: list[shapely.Polygon] = dataclasses.field(default_factory=list)

    @property
    def max_area_error(self) -> float:
        """Largest relative area error over the parts."""
        return float(np.max(np.abs(self.area_errors)))

    @property
    def min_compactness(self) -> float:
        """Polsby-Popper score of the least compact part."""
        return float(np.min(self.compactness))


def partition_region(
    region: shapely.Polygon | shapely.MultiPolygon,
    weights: Sequence[float],
    starts: np.ndarray,
    config: PartitionConfig | None = None,
) -> PartitionResult:
    """Split ``region`` (metres) into connected parts with areas proportional to ``weights``.

    ``starts`` holds the agents' start positions, ``(n, 2)`` in the region's
    CRS; they may lie outside it. Part ``i`` belongs to agent ``i``. Raises
    :class:`PartitionError` for an unusable region or inconsistent agents.
    """
    cfg = config or PartitionConfig()
    polygon = _validate_region(region)
    agent_weights, starts = _validate_agents(weights, starts)
    n = len(agent_weights)

    grid = _build_grid(polygon, n, float(agent_weights.min() / agent_weights.sum()), cfg)
    if n > grid.size:
        raise PartitionError(f"more parts ({n}) than grid cells ({grid.size}); request fewer parts or raise max_cells")
    graph = _build_graph(grid, polygon)
    fractions = agent_weights / agent_weights.sum()
    # A small share fits beside its agent's start without crowding anyone, so it grows
    # from the region cell nearest that start and stays there; the rest are spread by k-means.
    # Many anchored parts crowding one stretch of boundary can defeat balancing: then the
    # partition is made again with every site spread.
    anchored = fractions < cfg.anchor_share / n
    result = _partition_with(polygon, grid, graph, fractions, starts, anchored, cfg)
    if anchored.any() and result.max_area_error > cfg.anchor_max_error:
        result = _partition_with(polygon, grid, graph, fractions, starts, np.zeros(n, bool), cfg)
    return dataclasses.replace(result, scan_parts=overlapping_parts(result.parts, polygon, cfg.part_overlap_m))


def overlapping_parts(parts: Sequence[shapely.Polygon], region: shapely.Polygon, overlap_m: float) -> list:
    """Each of `parts` (a tiling of `region`) grown by `overlap_m` into its neighbours, never out of the region.

    The growth is a mitred buffer (a grid part's square corners stay square)
    cut to the region; where the region is concave the buffer can reach
    across a notch into ground not next to the part, so only the piece that
    holds the part is kept.
    """
    if overlap_m <= 0:
        return list(parts)
    grown = []
    for part in parts:
        reach = shapely.intersection(shapely.buffer(part, overlap_m, join_style="mitre"), region)
        pieces = _polygons_of(reach)
        grown.append(max(pieces, key=lambda piece: shapely.area(shapely.intersection(piece, part))))
    return grown


def _partition_with(polygon, grid, graph, fractions, starts, anchored, cfg) -> PartitionResult:
    sites = _initial_sites(grid, starts, anchored)
    # Balance against the gridded area so that residuals sum to zero.
    labels, sites, iterations = _balanced_partition(
        grid, graph, sites, fractions * grid.area.sum(), starts, anchored, cfg
    )
    parts = _part_polygons(grid, labels, polygon)
    return _result(parts, fractions * polygon.area, grid, grid.anchors[sites], iterations)


# --- validation -------------------------------------------------------------


def _validate_region(region) -> shapely.Polygon:
    if not isinstance(region, (shapely.Polygon, shapely.MultiPolygon)):
        raise PartitionError(f"region must be a shapely Polygon or MultiPolygon, got {type(region).__name__}")
    if region.is_empty:
        raise PartitionError("region is empty")
    if not region.is_valid:
        raise PartitionError(f"region is invalid: {shapely.is_valid_reason(region)}")
    if isinstance(region, shapely.MultiPolygon):
        if len(region.geoms) > 1:
            raise PartitionError(
                f"region consists of {len(region.geoms)} disconnected pieces; "
                "partition each piece separately (one goal per piece)"
            )
        region = region.geoms[0]
    if not (region.area > 0 and math.isfinite(region.area)):
        raise PartitionError("region has zero area")
    return region


def _validate_agents(weights, starts) -> tuple[np.ndarray, np.ndarray]:
    w = np.asarray(weights, dtype=float).reshape(-1)
    if w.size == 0:
        raise PartitionError("no parts requested: weights is empty (n == 0)")
    if not np.all(np.isfinite(w)):
        raise PartitionError("weights must be finite")
    if np.any(w <= 0):
        raise PartitionError("weights must be positive")
    p = np.asarray(starts, dtype=float)
    if p.ndim != 2 or p.shape[1] != 2:
        raise PartitionError(f"starts must have shape (n, 2), got {p.shape}")
    if len(p) != len(w):
        raise PartitionError(f"len(weights) = {len(w)} but len(starts) = {len(p)}; give one start per weight")
    if not np.all(np.isfinite(p)):
        raise PartitionError("starts must be finite")
    return w, p


# --- 1. grid ----------------------------------------------------------------


@dataclass(frozen=True)
class _Grid:
    """Graph nodes on a square grid: whole cells, or the pieces of a cell that the region cuts apart.

    Nodes are sorted by cell key ``iy * nx + ix``; a cut cell holds consecutive
    nodes, one per piece. A node's *square* is its whole grid cell.
    """

    h: float
    xs: np.ndarray  # x of the grid lines
    ys: np.ndarray  # y of the grid lines
    ix: np.ndarray  # cell column of each node
    iy: np.ndarray  # cell row of each node
    area: np.ndarray  # area of the node inside the region, m^2
    inner: np.ndarray  # the closed square lies in the region's interior
    count: np.ndarray  # nodes in the node's cell (> 1: the cell is cut apart)
    pieces: np.ndarray  # node geometry for nodes of cut cells, else None
    centres: np.ndarray  # (m, 2) centroid of the node
    anchors: np.ndarray  # (m, 2) a point inside the node

    @property
    def size(self) -> int:
        return len(self.ix)

    def squares(self, nodes: np.ndarray) -> np.ndarray:
        """Whole grid squares; neighbours share the same floats, so they tile exactly."""
        ix, iy = self.ix[nodes], self.iy[nodes]
        return shapely.box(self.xs[ix], self.ys[iy], self.xs[ix + 1], self.ys[iy + 1])

    def neighbour(self, dx: int, dy: int) -> np.ndarray:
        """First node of the cell at offset ``(dx, dy)`` from each node's cell, -1 if none."""
        nx, ny = len(self.xs) - 1, len(self.ys) - 1
        ix, iy = self.ix + dx, self.iy + dy
        inside = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
        keys = self.iy * nx + self.ix
        query = np.where(inside, iy * nx + ix, -1)
        pos = np.minimum(np.searchsorted(keys, query), len(keys) - 1)
        return np.where(inside & (keys[pos] == query), pos, -1)

    def first(self) -> np.ndarray:
        """Whether each node is the first of its cell."""
        keys = self.iy * (len(self.xs) - 1) + self.ix
        return np.r_[True, keys[1:] != keys[:-1]]


def _build_grid(region: shapely.Polygon, n: int, smallest_share: float, cfg: PartitionConfig) -> _Grid:
    # Enough cells for every part on average, and for the smallest part on its own:
    # a radar multicopter's share can be 1/50 of a fixed-wing's.
    wanted = max(n * cfg.cells_per_part, cfg.cells_smallest_part / smallest_share)
    target = int(min(max(wanted, cfg.min_cells), cfg.max_cells))
    h = math.sqrt(region.area / target)
    minx, miny, maxx, maxy = region.bounds
    nbx = max(1, math.ceil((maxx - minx) / (_BLOCK * h)))
    nby = max(1, math.ceil((maxy - miny) / (_BLOCK * h)))
    xs = minx + h * np.arange(nbx * _BLOCK + 1)
    ys = miny + h * np.arange(nby * _BLOCK + 1)

    # Two levels: whole blocks are classified first, so per-cell predicates and
    # overlays only run near the region's boundary.
    shapely.prepare(region)
    by, bx = np.divmod(np.arange(nbx * nby), nbx)
    blocks = shapely.box(xs[bx * _BLOCK], ys[by * _BLOCK], xs[(bx + 1) * _BLOCK], ys[(by + 1) * _BLOCK])
    full = shapely.contains_properly(region, blocks)
    touched = np.flatnonzero(shapely.intersects(region, blocks) & ~full)
    off = np.arange(_BLOCK)

    def cells_of(ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ix = bx[ids, None, None] * _BLOCK + off[None, None, :]
        iy = by[ids, None, None] * _BLOCK + off[None, :, None]
        return tuple(a.ravel() for a in np.broadcast_arrays(ix, iy))

    fx, fy = cells_of(np.flatnonzero(full))
    tx, ty = cells_of(touched)
    owner = np.repeat(np.arange(len(touched)), _BLOCK * _BLOCK)
    boxes = shapely.box(xs[tx], ys[ty], xs[tx + 1], ys[ty + 1])
    inner_t = shapely.contains_properly(region, boxes)
    # Clip a boundary cell by its block's share of the region rather than the
    # whole region, so the overlay sees only a few vertices. A cell may come out
    # in pieces (a thin wall through it): each piece becomes a node.
    edge = np.flatnonzero(~inner_t)
    block_clip = shapely.intersection(blocks[touched], region)
    clip = shapely.intersection(boxes[edge], block_clip[owner[edge]])
    pieces, cell = shapely.get_parts(clip, return_index=True)
    piece_area = shapely.area(pieces)
    keep = (shapely.get_type_id(pieces) == 3) & (piece_area > _MIN_CELL_AREA * h * h)
    pieces, piece_area, cell = pieces[keep], piece_area[keep], edge[cell[keep]]

    wx, wy = np.concatenate([fx, tx[inner_t]]), np.concatenate([fy, ty[inner_t]])
    ix, iy = np.concatenate([wx, tx[cell]]), np.concatenate([wy, ty[cell]])
    area = np.concatenate([(xs[wx + 1] - xs[wx]) * (ys[wy + 1] - ys[wy]), piece_area])
    inner = np.r_[np.ones(len(wx), bool), np.zeros(len(pieces), bool)]
    square_centre = np.column_stack([0.5 * (xs[wx] + xs[wx + 1]), 0.5 * (ys[wy] + ys[wy + 1])])
    centres = np.concatenate([square_centre, shapely.get_coordinates(shapely.centroid(pieces))])
    anchors = np.concatenate([square_centre, shapely.get_coordinates(shapely.point_on_surface(pieces))])
    geoms = np.concatenate([np.full(len(wx), None, dtype=object), pieces])

    keys = iy * (len(xs) - 1) + ix
    order = np.argsort(keys, kind="stable")
    _, cell_of, per_cell = np.unique(keys[order], return_inverse=True, return_counts=True)
    count = per_cell[cell_of]
    geoms = np.where(count > 1, geoms[order], None)
    return _Grid(
        h, xs, ys, ix[order], iy[order], area[order], inner[order], count, geoms, centres[order], anchors[order]
    )


# --- 2. graph ---------------------------------------------------------------


@dataclass(frozen=True)
class _Graph:
    """Node graph: sides (4-neighbour edges) and diagonals, each listed once."""

    side_u: np.ndarray
    side_v: np.ndarray
    diag_u: np.ndarray
    diag_v: np.ndarray
    h: float
    right: np.ndarray  # first node of each grid neighbour cell, -1 if none
    left: np.ndarray
    up: np.ndarray
    down: np.ndarray

    def edges(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Both directions of every edge, with its length."""
        side, diag = np.full(len(self.side_u), self.h), np.full(len(self.diag_u), self.h * math.sqrt(2.0))
        u = np.concatenate([self.side_u, self.side_v, self.diag_u, self.diag_v])
        v = np.concatenate([self.side_v, self.side_u, self.diag_v, self.diag_u])
        return u, v, np.concatenate([side, side, diag, diag])


def _build_graph(grid: _Grid, region: shapely.Polygon) -> _Graph:
    first = grid.first()
    right, up = grid.neighbour(1, 0), grid.neighbour(0, 1)
    single = grid.count == 1
    sides_u, sides_v, joined = [], [], []
    for nb, vertical in ((right, True), (up, False)):
        a = np.flatnonzero(first & (nb >= 0))
        b = nb[a]
        easy = grid.inner[a] & grid.inner[b]
        u, v = _probe_sides(grid, region, a[~easy], b[~easy], vertical, _SIDE_SAMPLES)
        sides_u += [a[easy], u]
        sides_v += [b[easy], v]
        # Sides between two uncut cells, for the diagonal test below.
        ok = np.zeros(grid.size, bool)
        ok[a[easy]] = True
        ok[u[single[u] & single[v]]] = True
        joined.append(ok)
    right_ok, up_ok = joined

    # Diagonals of the 2x2 block anchored at node a: a-d and r-u, kept only if
    # all four sides of the block are edges (so no wall corner is cut).
    a = np.arange(grid.size)
    r, u = np.maximum(right, 0), np.maximum(up, 0)
    block = right_ok & up_ok & up_ok[r] & right_ok[u]
    diag_u = np.concatenate([a[block], right[block]])
    diag_v = np.concatenate([right[u][block], up[block]])
    graph = _Graph(
        np.concatenate(sides_u),
        np.concatenate(sides_v),
        diag_u,
        diag_v,
        grid.h,
        right,
        grid.neighbour(-1, 0),
        up,
        grid.neighbour(0, -1),
    )
    return _connect(graph, grid, region)


def _probe_sides(
    grid: _Grid, region: shapely.Polygon, a: np.ndarray, b: np.ndarray, vertical: bool, samples: int
) -> tuple[np.ndarray, np.ndarray]:
    """Node pairs of cells ``a`` and ``b`` (right or upper neighbour) that meet along their shared side.

    Points along the side are stepped a hair into each cell and located in
    its nodes: two nodes meet where both points are inside the region. This is
    robust where region edges run along grid lines, where an exact
    line-on-boundary overlay is not.
    """
    t = (np.arange(samples) + 0.5) / samples * grid.h
    step = _PROBE_OFFSET * grid.h
    ix, iy = grid.ix[a], grid.iy[a]
    if vertical:
        along = grid.ys[iy, None] + t
        across = np.repeat(grid.xs[ix + 1, None], samples, axis=1)
        pa, pb = (across - step, along), (across + step, along)
    else:
        along = grid.xs[ix, None] + t
        across = np.repeat(grid.ys[iy + 1, None], samples, axis=1)
        pa, pb = (along, across - step), (along, across + step)
    na = _locate(grid, region, np.repeat(a, samples), pa[0].ravel(), pa[1].ravel())
    nb = _locate(grid, region, np.repeat(b, samples), pb[0].ravel(), pb[1].ravel())
    hit = (na >= 0) & (nb >= 0)
    pair = np.unique(na[hit].astype(np.int64) * grid.size + nb[hit])
    return np.divmod(pair, grid.size)


def _locate(grid: _Grid, region: shapely.Polygon, first: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Node of cell ``first`` (its first node) containing each point, -1 if outside the region."""
    out = np.full(len(first), -1)
    count = grid.count[first]
    whole = count == 1
    inside = grid.inner[first] | shapely.contains_xy(region, x, y)
    out[whole & inside] = first[whole & inside]
    cut = np.flatnonzero(~whole)
    if len(cut):
        # Test each point against every piece of its cell (cut cells are rare).
        point = np.repeat(cut, count[cut])
        node = first[point] + np.arange(len(point)) - np.repeat(np.cumsum(count[cut]) - count[cut], count[cut])
        hit = shapely.contains_xy(grid.pieces[node], x[point], y[point])
        out[point[hit]] = node[hit]
    return out


def _connect(graph: _Graph, grid: _Grid, region: shapely.Polygon) -> _Graph:
    """Join grid components split by passages narrower than the side probes.

    A valid Polygon has a connected interior, so a split graph means that a
    passage slipped between probe points: sides across components are probed
    again densely, and only if that fails joined by plain grid adjacency.
    """
    for samples in (_DENSE_SAMPLES, 0):
        n_comp, comp = _components(grid.size, graph.side_u, graph.side_v)
        if n_comp == 1:
            return graph
        u, v = [graph.side_u], [graph.side_v]
        for nb, vertical in ((graph.right, True), (graph.up, False)):
            a, b = _cell_pairs(grid, nb)
            cross = comp[a] != comp[b]
            if samples:
                first_a, first_b = a - _offset_in_cell(grid, a), b - _offset_in_cell(grid, b)
                pu, pv = _probe_sides(grid, region, first_a[cross], first_b[cross], vertical, samples)
                u.append(pu)
                v.append(pv)
            else:
                u.append(a[cross])
                v.append(b[cross])
        graph = dataclasses.replace(graph, side_u=np.concatenate(u), side_v=np.concatenate(v))
    n_comp, _ = _components(grid.size, graph.side_u, graph.side_v)
    if n_comp > 1:
        raise PartitionError(
            f"region is not connected at the grid scale ({n_comp} components at cell size {grid.h:.3g} m)"
        )
    return graph


def _offset_in_cell(grid: _Grid, nodes: np.ndarray) -> np.ndarray:
    """Position of each node among its cell's nodes."""
    first = np.flatnonzero(grid.first())
    return nodes - first[np.searchsorted(first, nodes, side="right") - 1]


def _cell_pairs(grid: _Grid, nb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All node pairs of grid-adjacent cells (each node with every node of the neighbour cell)."""
    a = np.flatnonzero(nb >= 0)
    b0 = nb[a]
    k = grid.count[b0]
    a = np.repeat(a, k)
    b = np.repeat(b0, k) + np.arange(len(a)) - np.repeat(np.cumsum(k) - k, k)
    return a, b


def _components(m: int, u: np.ndarray, v: np.ndarray) -> tuple[int, np.ndarray]:
    adjacency = sp.csr_matrix((np.ones(len(u), np.int8), (u, v)), shape=(m, m))
    return connected_components(adjacency, directed=False)


# --- 3. sites ---------------------------------------------------------------


def _initial_sites(grid: _Grid, starts: np.ndarray, anchored: np.ndarray) -> np.ndarray:
    """Anchored agents: the free cell nearest the start. Others: k-means sites matched by the Hungarian method."""
    centres = grid.centres
    n = len(starts)
    sites = np.full(n, -1)
    used = np.zeros(grid.size, bool)
    tree = cKDTree(centres)

    def claim(i: int, candidates: np.ndarray) -> None:
        free = candidates[~used[candidates]]
        sites[i] = free[0] if len(free) else np.flatnonzero(~used)[0]
        used[sites[i]] = True

    k = min(grid.size, 16)
    for i in np.flatnonzero(anchored):  # per anchored agent; there are few
        claim(i, np.asarray(tree.query(starts[i], k=k)[1]).ravel())
    spread = np.flatnonzero(~anchored)
    if len(spread):
        rng = np.random.default_rng(0)  # fixed seed: the same input gives the same partition
        sample = np.sort(rng.permutation(grid.size)[: _KMEANS_SAMPLE * len(spread)])
        seeds = _kmeans(centres[sample], grid.area[sample], len(spread), rng)
        nearest = np.asarray(tree.query(seeds, k=k)[1]).reshape(len(spread), -1)
        seeded = np.full(len(spread), -1)
        for row, i in enumerate(spread):  # per site, not per cell; collisions are rare
            claim(i, nearest[row])
            seeded[row] = sites[i]
        cost = np.linalg.norm(starts[spread][:, None, :] - centres[seeded][None, :, :], axis=2)
        agent, site = linear_sum_assignment(cost)
        sites[spread[agent]] = seeded[site]
    return sites


def _kmeans(points: np.ndarray, mass: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """Weighted k-means: k-means++ seeding, then Lloyd steps with a k-d tree."""

    def draw(p: np.ndarray) -> int:
        c = np.cumsum(p)
        return int(min(np.searchsorted(c, rng.random() * c[-1], side="right"), len(p) - 1))

    chosen = [draw(mass)]
    d2 = np.sum((points - points[chosen[0]]) ** 2, axis=1)
    for _ in range(k - 1):  # per site; each step is one vectorised pass
        chosen.append(draw(mass * d2))
        d2 = np.minimum(d2, np.sum((points - points[chosen[-1]]) ** 2, axis=1))
    centres = points[chosen].copy()
    for _ in range(_KMEANS_STEPS):
        _, label = cKDTree(centres).query(points)
        total = np.bincount(label, weights=mass, minlength=k)
        moved = total > 0
        for axis in range(2):
            centres[moved, axis] = np.bincount(label, weights=mass * points[:, axis], minlength=k)[moved] / total[moved]
    return centres


# --- 4.-5. assignment and balancing ---------------------------------------------


@dataclass(frozen=True)
class _State:
    w: np.ndarray
    labels: np.ndarray
    dist: np.ndarray  # min_i D_i(j) - w_i, up to a constant
    areas: np.ndarray
    residual: np.ndarray  # targets - areas
    error: float  # max relative area error
    nonempty: bool


class _Voronoi:
    """Additively weighted geodesic Voronoi assignment for fixed sites.

    Virtual node ``m + i`` has a single edge, to site ``i``, of length
    ``max(w) - w_i + h`` (positive, since csgraph drops zero-length edges). A
    multi-source Dijkstra from the virtual nodes then reports as each cell's
    source the site minimising ``D_i(j) - w_i``.
    """

    def __init__(self, grid: _Grid, graph: _Graph, sites: np.ndarray, targets: np.ndarray):
        m, n = grid.size, len(sites)
        self.virtual = m + np.arange(n)
        u, v, length = graph.edges()
        rows, cols = np.concatenate([u, self.virtual]), np.concatenate([v, sites])
        self.csr = sp.csr_matrix((np.concatenate([length, np.ones(n)]), (rows, cols)), shape=(m + n, m + n))
        self.slots = self.csr.indptr[m : m + n]  # data index of each virtual edge
        self.grid, self.graph, self.sites, self.targets = grid, graph, sites, targets

    def __call__(self, w: np.ndarray) -> _State:
        m = self.grid.size
        self.csr.data[self.slots] = w.max() - w + self.grid.h
        dist, pred, src = dijkstra(self.csr, indices=self.virtual, min_only=True, return_predecessors=True)
        labels = src[:m] - m
        if _has_corner_cells(labels, pred[:m], self.grid, self.graph):
            labels = _merge_strays(labels, self.sites, self.graph)
        return self.state(w, labels, dist[:m])

    def state(self, w: np.ndarray, labels: np.ndarray, dist: np.ndarray) -> _State:
        areas = np.bincount(labels, weights=self.grid.area, minlength=len(self.sites))
        residual = self.targets - areas
        error = float(np.max(np.abs(residual) / self.targets))
        return _State(w, labels, dist, areas, residual, error, bool(np.all(areas > 0)))

    def newton_step(self, state: _State) -> np.ndarray:
        """Solve ``J dw = T - A`` with the interface-length Jacobian."""
        interface = _interface_counts(state.labels, self.graph, len(self.sites)) * self.grid.h
        return _solve_laplacian(_JACOBIAN_SCALE * interface, state.residual)


def _interface_counts(labels: np.ndarray, graph: _Graph, n: int) -> np.ndarray:
    """Symmetric ``(n, n)`` count of grid sides shared by each pair of parts."""
    lu, lv = labels[graph.side_u], labels[graph.side_v]
    cut = lu != lv
    counts = np.bincount(lu[cut] * n + lv[cut], minlength=n * n).reshape(n, n)
    return (counts + counts.T).astype(float)


def _solve_laplacian(weights: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Zero-mean solution of ``L x = rhs`` for the graph Laplacian of ``weights``.

    ``L`` is singular along constants; as ``rhs`` sums to zero, adding a
    rank-one ``11^T`` term picks the solution with zero mean.
    """
    n = len(rhs)
    lap = np.diag(weights.sum(axis=1)) - weights
    scale = max(float(np.mean(np.diag(lap))), 1.0)
    return np.linalg.solve(lap + scale / n, rhs - rhs.mean())


def _has_corner_cells(labels: np.ndarray, pred: np.ndarray, grid: _Grid, graph: _Graph) -> bool:
    """Whether some cell may be joined to its part only through a corner.

    By induction along the Dijkstra forest a cell is 4-connected to its site
    when its predecessor is a side neighbour, or a diagonal one with a
    same-part cell at either orthogonal corner of the step.
    """
    cells = np.arange(grid.size)
    root = (pred < 0) | (pred >= grid.size)  # sites hang off virtual nodes
    p = np.where(root, cells, pred)
    step = np.flatnonzero((grid.ix[p] != grid.ix) & (grid.iy[p] != grid.iy))
    if len(step) == 0:
        return False
    # Both corners of a diagonal step exist: diagonals need 4-connected blocks.
    c1 = np.where(grid.ix[p[step]] > grid.ix[step], graph.right[step], graph.left[step])
    c2 = np.where(grid.iy[p[step]] > grid.iy[step], graph.up[step], graph.down[step])
    own = labels[step]
    return not np.all((labels[c1] == own) | (labels[c2] == own))


def _merge_strays(labels: np.ndarray, sites: np.ndarray, graph: _Graph) -> np.ndarray:
    """Hand each 4-component not holding its part's site to the part it shares most sides with."""
    u, v = graph.side_u, graph.side_v
    n, m = len(sites), len(labels)
    labels = labels.copy()
    a, b = np.concatenate([u, v]), np.concatenate([v, u])
    for _ in range(_STRAY_PASSES):  # a stray may first join another stray; chains are short
        same = labels[u] == labels[v]
        n_comp, comp = _components(m, u[same], v[same])
        home = np.zeros(n_comp, bool)
        home[comp[sites]] = True
        stray = ~home[comp]
        if not stray.any():
            break
        sel = stray[a] & (labels[a] != labels[b])
        pair = comp[a[sel]].astype(np.int64) * n + labels[b[sel]]
        pair, counts = np.unique(pair, return_counts=True)
        component, part = np.divmod(pair, n)
        order = np.lexsort((-counts, component))  # most shared sides first
        first = order[np.r_[True, component[order][1:] != component[order][:-1]]]
        target = np.full(n_comp, -1)
        target[component[first]] = part[first]
        move = stray & (target[comp] >= 0)
        labels[move] = target[comp[move]]
    return labels


def _balance(voronoi: _Voronoi, w0: np.ndarray, tol: float, budget: int) -> tuple[_State, int]:
    """Damped Newton on the transport dual; returns the best state and the assignments used."""
    state = voronoi(w0)
    used = 1
    if not state.nonempty:  # a warm start from moved sites may starve a part
        state, used = voronoi(np.zeros_like(w0)), used + 1
    best, tau = state, 1.0
    while state.error > tol and used < budget:
        step = voronoi.newton_step(state)
        accepted = None
        while used < budget and tau >= 2.0**-_MAX_HALVINGS:
            trial = voronoi(state.w + tau * step)
            used += 1
            if trial.nonempty and trial.error < best.error:
                best = trial
            if trial.nonempty and np.linalg.norm(trial.residual) < np.linalg.norm(state.residual):
                accepted = trial
                break
            tau /= 2
        if accepted is None:
            break  # stalled at grid resolution; the exchange takes over
        state, tau = accepted, min(1.0, 2 * tau)
    return best, used


# --- 6.-7. Lloyd rounds and boundary exchange ---------------------------------


def _balanced_partition(
    grid: _Grid,
    graph: _Graph,
    sites: np.ndarray,
    targets: np.ndarray,
    starts: np.ndarray,
    anchored: np.ndarray,
    cfg: PartitionConfig,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Lloyd rounds of balanced Voronoi partitions, then the exchange; returns labels, sites, iterations."""
    w = np.zeros(len(sites))
    used = 0
    for round_ in range(cfg.lloyd_iterations + 1):
        voronoi = _Voronoi(grid, graph, sites, targets)
        last = round_ == cfg.lloyd_iterations
        tol = cfg.balance_tolerance if last else max(cfg.balance_tolerance, _LOOSE_TOLERANCE)
        best, k = _balance(voronoi, w, tol, cfg.max_balance_iterations)
        used += k
        if not last:
            perm = np.arange(len(sites))
            spread = np.flatnonzero(~anchored)  # anchored parts keep their agent and their site
            perm[spread] = spread[_match_parts(best.labels, grid, starts, spread)]
            moved = _lloyd_sites(best.labels, grid)[perm]
            sites, w = np.where(anchored, sites, moved), best.w[perm]
    labels, k = _exchange(voronoi, best, cfg.balance_tolerance)
    return labels, sites, used + k


def _match_parts(labels: np.ndarray, grid: _Grid, starts: np.ndarray, agents: np.ndarray) -> np.ndarray:
    """Part for each of ``agents`` (as positions in ``agents``), by the Hungarian method on start-to-part distance.

    Balancing reshapes parts (a heavy agent's part can swallow a light agent's
    start), so agents are re-matched to the balanced parts before each Lloyd
    round; a small bonus for the current owner keeps ties stable.
    """
    n = len(starts)
    order = np.argsort(labels, kind="stable")
    bounds = np.searchsorted(labels[order], np.arange(n + 1))
    centres = grid.centres
    m = len(agents)
    cost = np.empty((m, m))
    for col, p in enumerate(agents):  # per part: one k-d tree query for all starts
        cost[:, col], _ = cKDTree(centres[order[bounds[p] : bounds[p + 1]]]).query(starts[agents])
    cost[np.arange(m), np.arange(m)] -= 1e-3 * grid.h
    _, part = linear_sum_assignment(cost)
    return part


def _lloyd_sites(labels: np.ndarray, grid: _Grid) -> np.ndarray:
    """Each part's cell nearest to the part's area-weighted centroid."""
    n = int(labels.max()) + 1
    centres = grid.centres
    mass = np.bincount(labels, weights=grid.area, minlength=n)
    centroid = np.column_stack(
        [np.bincount(labels, weights=grid.area * centres[:, k], minlength=n) / mass for k in range(2)]
    )
    d2 = np.sum((centres - centroid[labels]) ** 2, axis=1)
    order = np.lexsort((d2, labels))
    return order[np.r_[True, labels[order][1:] != labels[order][:-1]]]


def _exchange(voronoi: _Voronoi, state: _State, tol: float) -> tuple[np.ndarray, int]:
    """Meet the residual by moving boundary cells in Voronoi-margin order.

    Each pass routes the residual as a Laplacian flow over the part adjacency
    graph and moves, for every flow ``k -> i``, the cells of ``k`` beside ``i``
    that are closest to switching: smallest ``dist_i - dist_k`` with ``dist_i``
    relaxed through the side neighbour in ``i``. Cells move only beside their
    new part, and strays are merged back, so parts stay 4-connected.
    """
    grid, graph, sites = voronoi.grid, voronoi.graph, voronoi.sites
    n, h = len(sites), grid.h
    centres, site_xy = grid.centres, grid.centres[sites]
    is_site = np.zeros(grid.size, bool)
    is_site[sites] = True
    a_all = np.concatenate([graph.side_u, graph.side_v])
    b_all = np.concatenate([graph.side_v, graph.side_u])
    labels, dist = state.labels, state.dist
    best = current = state
    passes = stale = 0
    while best.error > tol and passes < _EXCHANGE_PASSES:
        counts = _interface_counts(labels, graph, n)
        potential = _solve_laplacian(counts, current.residual)
        flow = counts * (potential[None, :] - potential[:, None])  # area k -> i, net inflow = residual

        k, i = labels[a_all], labels[b_all]
        cand = (k != i) & ~is_site[a_all]
        cand[cand] &= flow[k[cand], i[cand]] > 0
        a, b, k, i = a_all[cand], b_all[cand], k[cand], i[cand]
        if len(a) == 0:
            break
        margin = np.round((dist[b] + h - dist[a]) / h, 6)  # rounded so ties stay ties
        tie = np.linalg.norm(centres[a] - site_xy[i], axis=1) - np.linalg.norm(centres[a] - site_xy[k], axis=1)

        # One candidate per (cell, receiving part), then rank within each flow.
        order = np.lexsort((tie, margin, i, a))
        order = order[np.r_[True, (a[order][1:] != a[order][:-1]) | (i[order][1:] != i[order][:-1])]]
        pair = k[order] * n + i[order]
        order = order[np.lexsort((tie[order], margin[order], pair))]
        pair = k[order] * n + i[order]
        cell_area = grid.area[a[order]]
        before = np.cumsum(cell_area) - cell_area
        start = np.r_[True, pair[1:] != pair[:-1]]
        before -= before[np.maximum.accumulate(np.where(start, np.arange(len(pair)), 0))]
        want = flow[k[order], i[order]]
        take = before + cell_area / 2 <= want
        if not take.any():  # every flow is under half a cell: round the larger ones up
            take = (before == 0) & (want >= _MIN_EXCHANGE * cell_area)
        order = order[take]
        # A cell wanted by two parts goes to the one it is closest to joining.
        order = order[np.lexsort((tie[order], margin[order]))]
        _, first = np.unique(a[order], return_index=True)
        order = order[first]
        if len(order) == 0:
            break
        labels, dist = labels.copy(), dist.copy()  # earlier states keep theirs
        labels[a[order]] = i[order]
        dist[a[order]] = dist[b[order]] + h
        labels = _merge_strays(labels, sites, graph)
        passes += 1
        current = voronoi.state(state.w, labels, dist)
        if current.nonempty and current.error < best.error:
            best, stale = current, 0
        else:
            stale += 1
            if stale == _EXCHANGE_PATIENCE:
                break  # oscillating at one-cell resolution
    return best.labels, passes


# --- 8. polygons ------------------------------------------------------------


def _part_polygons(grid: _Grid, labels: np.ndarray, region: shapely.Polygon) -> list[shapely.Polygon]:
    n = int(labels.max()) + 1
    order = np.argsort(labels, kind="stable")
    bounds = np.searchsorted(labels[order], np.arange(n + 1))
    parts = []
    for i in range(n):  # per part; each union is one vectorised GEOS call
        nodes = order[bounds[i] : bounds[i + 1]]
        whole, cut = nodes[grid.count[nodes] == 1], nodes[grid.count[nodes] > 1]
        part = shapely.coverage_union_all(grid.squares(whole))
        if not grid.inner[whole].all():
            part = shapely.intersection(part, region)
        if len(cut):  # pieces of cells cut by a thin wall are already clipped
            part = shapely.union(part, shapely.union_all(grid.pieces[cut]))
        parts.append(part)
    parts = _single_polygons(parts, grid.h)
    # Drop the collinear vertices left at every cell corner. They lie exactly on
    # axis-parallel edges, so removing them leaves the tiling unchanged.
    return list(shapely.simplify(np.array(parts, dtype=object), 0.0))


def _single_polygons(parts: list, h: float) -> list[shapely.Polygon]:
    """Keep each part's largest piece; give the others to the neighbour they touch most."""
    parts = list(parts)
    for _ in range(4):
        changed = False
        for i in range(len(parts)):
            pieces = sorted(_polygons_of(parts[i]), key=lambda g: -g.area)
            if len(pieces) <= 1:
                parts[i] = pieces[0] if pieces else parts[i]
                continue
            parts[i] = pieces[0]
            for piece in pieces[1:]:
                # Shared boundary length ~ overlap with a thin buffer of the piece.
                halo = shapely.buffer(piece, 1e-3 * h)
                shared = shapely.area(shapely.intersection(halo, np.array(parts, dtype=object)))
                shared[i] = -1.0
                k = int(np.argmax(shared))
                parts[k] = shapely.union(parts[k], piece)
                changed = True
        if not changed:
            break
    # Numerically a merge can leave a sliver gap; what is left is negligible.
    return [p if isinstance(p, shapely.Polygon) else max(_polygons_of(p), key=lambda g: g.area) for p in parts]


def _polygons_of(geom) -> list[shapely.Polygon]:
    return [g for g in shapely.get_parts(geom) if isinstance(g, shapely.Polygon) and not g.is_empty]


def _result(parts, target_areas, grid, sites, iterations) -> PartitionResult:
    geoms = np.array(parts, dtype=object)
    areas = shapely.area(geoms)
    perimeter = shapely.length(geoms)
    return PartitionResult(
        parts=parts,
        target_areas=target_areas,
        areas=areas,
        area_errors=(areas - target_areas) / target_areas,
        compactness=4.0 * math.pi * areas / perimeter**2,
        cell_size=grid.h,
        iterations=iterations,
        sites=sites,
        n_cells=grid.size,
    )
