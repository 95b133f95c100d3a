"""A digital elevation model: ground points fused into a grid, holes filled, optionally smoothed.

The radar terrain paper (section 4) grid-averages the ground points and fits a
piecewise-linear surface through them; its conclusions propose a spatial
Gaussian filter instead of the plain grid average. `build_dem` does these
steps, in local float64 metres (`mapping.frame.MetricFrame`):

1. **Grid.** Square cells of `resolution_m`; row 0 is the NORTH edge and
   column 0 the WEST edge, as in a GeoTIFF, so a layer is written as is.
2. **Robust gate** (optional, `outlier_gate_sigmas`). A point farther from
   its cell's median than k robust standard deviations is dropped. The
   robust sigma is 1.4826 × MAD, but never below the point's own stated
   sigma, so a cell of a few agreeing points does not reject a good one.
   It is for radar clouds: a grid average has no defence against multipath
   ghosts.
3. **Fusion.** Per cell, the inverse-variance weighted mean: elevation =
   Σ(z/σ²) / Σ(1/σ²) and variance = 1 / Σ(1/σ²). This is the Kalman filter's
   measurement update for a static height, applied to every point at once
   (elevation_mapping fuses its cells the same way). With equal variances it
   is the paper's grid average. Counts come with it.
4. **Smoothing** (optional, `smoothing_sigma_cells`): the paper's proposed
   Gaussian filter, as a normalised convolution: G∗(wz) / G∗(w), with
   w = 1/σ² on observed cells and 0 elsewhere, so an empty cell adds nothing
   and NaNs never spread. Only observed cells take the smoothed value. The
   variance becomes that of the weighted average, Σg²w / (Σgw)², for
   independent cells. On a uniform field it drops by (Σₖ gₖ²)² ≈ 1/(4πσ²)
   (σ in cells): about 12× at σ = 1. That figure leaves out the bias that
   smoothing adds across kerbs and ridges.
5. **Hole filling** (`fill_holes`). Empty cells take the piecewise-linear
   interpolant of a Delaunay TIN over the observed cell centres. Their
   `filled` flag is set, and their variance is the barycentric propagation
   Σbᵢ²σᵢ². That variance counts measurement noise only, not the
   interpolation error. Cells outside the convex hull stay NaN, and so do
   cells farther from the nearest observed cell than the fill distance
   (`max_fill_distance_m`, else `max_fill_distance_cells` × resolution; 3 cells
   by default). Those cells are unknown, not flat: a TIN across a wide void
   invents a plane no sensor saw, and a robot would plan over it. Nav2's
   costmaps and grid_map keep unknown as its own state, and so does the DEM:
   NaN elevation, `filled` False, and so NaN traversability. Small holes (under
   a car, between scan lines) are within the distance and are still filled.

The fill does not triangulate the whole grid: qhull takes about 25 s for
1 M lattice points, and 10 M points at 0.5 m make 4 M cells. Two facts make
that unnecessary:

- **An empty cell between two observed cells lies on a TIN edge.** Say its
  north and south (or east and west) neighbours hold data. The circle that
  has those two as its diameter contains no other cell centre. So the
  segment between them is a Delaunay edge, and the cell's TIN value is
  their mean. When both pairs hold data, the tie is broken symmetrically,
  with the mean of the four. This covers about 97 % of the holes in a
  random scatter of points.
- **The other holes need only the observed cells around them.** A Delaunay
  triangle that covers a hole has an empty circumcircle. Bar ties, its
  corners therefore touch that hole's 8-connected component, or lie on the
  grid's border. One triangulation is built over those cells. Each of its
  triangles is then scanned over its bounding box in integer cell
  coordinates, so the inside test is exact and no BLAS call is made (see
  `_rasterise`).

Ties between cocircular cell centres are everywhere on a lattice, so "the"
TIN is not unique. The vertices are jittered by 10⁻⁵ cells so that qhull picks
one valid triangulation; barycentric weights come from the exact centres. On
a plane every choice gives the same surface, and tests/test_dem.py checks
the fill against scipy's griddata there.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy import ndimage
from scipy.spatial import Delaunay, QhullError

from mapping.frame import checked_metric_xyz

# A grid beyond this many cells is a unit or resolution mistake, not a terrain (10 km × 10 km at 1 m).
MAX_GRID_CELLS = 100_000_000
# Points per chunk where the DEM works through a large cloud piecewise, to bound its temporaries.
_CHUNK_POINTS = 2_000_000
# The robust sigma of a normal sample is 1.4826 × its median absolute deviation.
MAD_TO_SIGMA = 1.4826

Progress = Callable[[str], None]


class DEMConfig(BaseModel):
    """How points become a DEM; lengths are metres, variances m²."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    fill_holes: bool = Field(True, description="fill empty cells from a Delaunay TIN of the observed ones")
    max_fill_distance_cells: float | None = Field(
        3.0,
        gt=0,
        description="fill only empty cells within this many cells of an observed cell; farther ones stay "
        "unknown (NaN); None, with max_fill_distance_m None too: no limit",
    )
    max_fill_distance_m: float | None = Field(
        None, gt=0, description="the same limit in metres; when set it replaces max_fill_distance_cells"
    )
    smoothing_sigma_cells: float = Field(
        0.0, ge=0, description="Gaussian smoothing (normalised convolution), sigma in cells; 0 = off"
    )
    default_variance_m2: float = Field(
        0.03**2, gt=0, description="vertical variance of a point that states none (3 cm: survey LiDAR)"
    )
    outlier_gate_sigmas: float | None = Field(
        None, ge=1, description="drop points beyond k robust sigmas of their cell's median before fusion; None = off"
    )
    max_cells: int = Field(
        MAX_GRID_CELLS, ge=1, description="refuse a grid of more cells than this: a unit or resolution mistake"
    )

    def fill_distance_cells(self, resolution_m: float) -> float | None:
        """How far from an observed cell a hole is still filled, in cells; None: no limit."""
        if self.max_fill_distance_m is not None:
            return self.max_fill_distance_m / resolution_m
        return self.max_fill_distance_cells


@dataclass(frozen=True)
class Grid:
    """Square cells in local metres; row 0 is the north edge, column 0 the west edge (GeoTIFF order).

    (x0, y0) is the outer, north-west corner of cell (0, 0): cell (r, c) spans
    x in [x0 + c·res, x0 + (c+1)·res) and y in (y0 − (r+1)·res, y0 − r·res].
    """

    x0: float
    y0: float
    resolution: float
    nx: int
    ny: int

    @property
    def shape(self) -> tuple[int, int]:
        """(ny, nx), the shape of every layer."""
        return (self.ny, self.nx)

    @classmethod
    def covering(cls, x: np.ndarray, y: np.ndarray, resolution: float, max_cells: int = MAX_GRID_CELLS) -> Grid:
        """The smallest grid with edges on multiples of `resolution` that holds every (x, y).

        Raises GridSizeError, naming the cell count and the finest resolution
        that fits, when it would hold more than `max_cells` cells.
        """
        _check_resolution(resolution)
        if len(x) == 0:
            raise ValueError("no points: a grid cannot be sized from an empty cloud")
        bounds = (float(x.min()), float(y.min()), float(x.max()), float(y.max()))
        x0, y0, nx, ny = _grid_layout(bounds, resolution)
        if nx * ny > max_cells:
            width, height = bounds[2] - bounds[0], bounds[3] - bounds[1]
            raise GridSizeError(
                f"a DEM of {resolution:g} m cells over {width:,.0f} m × {height:,.0f} m would hold {nx * ny:,} cells "
                f"({ny:,} × {nx:,}), more than the limit of {max_cells:,} (dem.max_cells); the finest resolution "
                f"that fits is {finest_resolution(bounds, max_cells):g} m"
            )
        return cls(x0, y0, float(resolution), nx, ny)

    def cell_of(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rows, cols, inside) of points; rows and cols are -1 where `inside` is False."""
        # In place: two float arrays of the points' size, not six.
        col = np.subtract(np.asarray(x, dtype=np.float64), self.x0)
        col /= self.resolution
        np.floor(col, out=col)
        row = np.subtract(self.y0, np.asarray(y, dtype=np.float64))
        row /= self.resolution
        np.floor(row, out=row)
        inside = (col >= 0) & (col < self.nx) & (row >= 0) & (row < self.ny)  # NaN compares False
        outside = ~inside
        col[outside] = -1
        row[outside] = -1
        return row.astype(np.int64), col.astype(np.int64), inside

    def flat_cell_of(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(row × nx + col, inside) of points, as cell_of gives them, in chunks: no N-point float or second
        int64 temporaries; int32 ids when the grid has fewer than 2³¹ cells."""
        cell = np.empty(len(x), dtype=np.int32 if self.nx * self.ny < 2**31 else np.int64)
        inside = np.empty(len(x), dtype=bool)
        for start in range(0, len(x), _CHUNK_POINTS):
            part = slice(start, start + _CHUNK_POINTS)
            rows, cols, inside[part] = self.cell_of(x[part], y[part])
            rows *= self.nx
            rows += cols
            cell[part] = rows
        return cell, inside

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """x of each column's centre (nx,) and y of each row's centre (ny,), north first."""
        x = self.x0 + (np.arange(self.nx) + 0.5) * self.resolution
        y = self.y0 - (np.arange(self.ny) + 0.5) * self.resolution
        return x, y


class GridSizeError(ValueError):
    """A grid of more cells than the limit: a resolution too fine for the extent, or coordinates not in metres."""


def _grid_layout(bounds: tuple[float, float, float, float], resolution: float) -> tuple[float, float, int, int]:
    """(x0, y0, nx, ny) of the grid on multiples of `resolution` over (x_min, y_min, x_max, y_max)."""
    x_min, y_min, x_max, y_max = bounds
    x0 = float(np.floor(x_min / resolution) * resolution)
    y0 = float(np.ceil(y_max / resolution) * resolution)
    # The same arithmetic as Grid.cell_of, so the farthest point lands in the last cell, not past it
    # (2000 // 0.01 is 199999 in floating point, floor(2000 / 0.01) is 200000).
    return x0, y0, int(np.floor((x_max - x0) / resolution)) + 1, int(np.floor((y0 - y_min) / resolution)) + 1


def finest_resolution(bounds: tuple[float, float, float, float], max_cells: int) -> float:
    """The finest resolution, at two significant figures, whose covering grid holds at most `max_cells` cells."""
    width, height = bounds[2] - bounds[0], bounds[3] - bounds[1]
    # (w/r + 1)(h/r + 1) ≤ max bounds r from below; the grid's alignment can add a row and a column.
    guess = max(np.sqrt(width * height / max_cells), (width + height) / max_cells, 1e-9)
    while True:
        step = 10.0 ** (np.floor(np.log10(guess)) - 1)
        rounded = float(f"{np.ceil(guess / step) * step:.2g}")
        _, _, nx, ny = _grid_layout(bounds, rounded)
        if nx * ny <= max_cells:
            return rounded
        guess = rounded * 1.01


@dataclass
class DEM:
    """Layers of shape grid.shape, local metres.

    elevation and variance are NaN where a cell has no data and was not filled.
    count is the number of points fused (after the gate), 0 in filled cells.
    filled is True where the value came from the TIN, not from points.
    """

    elevation: np.ndarray  # float64, m
    variance: np.ndarray  # float64, m²
    count: np.ndarray  # int64
    filled: np.ndarray  # bool
    grid: Grid

    @property
    def observed(self) -> np.ndarray:
        """Cells holding at least one fused point."""
        return self.count > 0


def build_dem(
    xyz_m: np.ndarray,
    resolution_m: float,
    variance_m2: np.ndarray | None = None,
    config: DEMConfig | None = None,
    grid: Grid | None = None,
    progress: Progress | None = None,
) -> DEM:
    """The DEM of ground points `xyz_m` (N×3 local metres); see the module docstring for the steps.

    `variance_m2` is each point's vertical variance (NaN entries and a missing
    array take `config.default_variance_m2`). `grid`, if given, fixes the
    cells (its resolution must equal `resolution_m`), and points outside it are ignored. Without
    one, the grid covers the points. `progress`, if given, is told each step's
    name as it starts. 10 M points into 4 M cells take 2–3 s on two cores.
    """
    config = config or DEMConfig()
    progress = progress or (lambda step: None)
    xyz = checked_metric_xyz(xyz_m)
    if grid is not None and not np.isclose(grid.resolution, resolution_m, rtol=1e-9, atol=0):
        raise ValueError(f"resolution_m {resolution_m} disagrees with the given grid's resolution {grid.resolution}")
    variance = _checked_variance(variance_m2, len(xyz), config.default_variance_m2)
    if grid is None:
        grid = Grid.covering(xyz[:, 0], xyz[:, 1], resolution_m, config.max_cells)
    cell, inside = grid.flat_cell_of(xyz[:, 0], xyz[:, 1])
    if not inside.all():
        cell, xyz, variance = cell[inside], xyz[inside], variance[inside]
    # Heights relative to a reference keep Σ(z/σ²) well conditioned whatever the datum. The median
    # partitions z's own buffer (no copy of 30 M heights), which then takes the heights.
    z = np.array(xyz[:, 2])
    z_ref = float(np.median(z, overwrite_input=True)) if len(z) else 0.0
    np.subtract(xyz[:, 2], z_ref, out=z)

    if config.outlier_gate_sigmas is not None and len(z):
        progress("gating outliers against cell medians")
        keep = robust_gate(cell, z, variance, config.outlier_gate_sigmas)
        cell, z, variance = cell[keep], z[keep], variance[keep]

    progress(f"fusing {len(z):,} points into {grid.ny} × {grid.nx} cells")
    elevation, fused_variance, count = fuse_cells(cell, z, variance, grid.nx * grid.ny)
    del cell, z, variance, inside  # the points' arrays let go before the hole filling's own
    elevation, fused_variance, count = (a.reshape(grid.shape) for a in (elevation, fused_variance, count))

    if config.smoothing_sigma_cells > 0:
        progress(f"Gaussian smoothing, sigma {config.smoothing_sigma_cells:g} cells")
        elevation, fused_variance = gaussian_smooth(elevation, fused_variance, config.smoothing_sigma_cells)

    filled = np.zeros(grid.shape, dtype=bool)
    if config.fill_holes:
        progress("filling holes from the TIN")
        filled = fill_holes(elevation, fused_variance, count > 0, config.fill_distance_cells(grid.resolution))

    elevation += z_ref
    return DEM(elevation, fused_variance, count, filled, grid)


def fuse_cells(
    cell: np.ndarray, z: np.ndarray, variance: np.ndarray, cells: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse-variance (static Kalman) fusion per cell: mean, variance, count; NaN where empty.

    The weights chunk by chunk, summed in point order by np.add.at: np.bincount's sums exactly, without
    two N-point weight arrays (nor the int64 copy of the ids np.bincount makes of int32 ones).
    """
    information, weighted_z = np.zeros(cells), np.zeros(cells)
    count = np.zeros(cells, dtype=np.int64)
    for start in range(0, len(cell), _CHUNK_POINTS):
        part = slice(start, start + _CHUNK_POINTS)
        weight = 1.0 / variance[part]
        np.add.at(information, cell[part], weight)
        weight *= z[part]
        np.add.at(weighted_z, cell[part], weight)
        count += np.bincount(cell[part], minlength=cells)  # on all of an int32 `cell`, an int64 copy of it
    with np.errstate(divide="ignore", invalid="ignore"):
        elevation = weighted_z / information
        fused_variance = 1.0 / information
    empty = count == 0
    elevation[empty] = np.nan
    fused_variance[empty] = np.nan
    return elevation, fused_variance, count


def robust_gate(cell: np.ndarray, z: np.ndarray, variance: np.ndarray, sigmas: float) -> np.ndarray:
    """Keep mask: |z − cell median| ≤ sigmas × max(1.4826 × cell MAD, point sigma).

    With sigmas ≥ 1, at least half of each cell's points are within the
    scale (by the MAD's definition), so a cell never empties.
    """
    median = cell_median(cell, z)
    deviation = np.abs(z - median[cell])
    mad = cell_median(cell, deviation)
    scale = np.maximum(MAD_TO_SIGMA * mad[cell], np.sqrt(variance))
    return deviation <= sigmas * scale


def cell_median(cell: np.ndarray, values: np.ndarray) -> np.ndarray:
    """The median of `values` per cell index (NaN for cells with none), indexed by cell id.

    One argsort of the float key cell + (value scaled into [0, 0.5]) sorts by
    cell and then by value, ~4× faster than np.lexsort. Below 1e8 cells the
    key resolves the values to 1/3e7 of their range (3 µm over 100 m).
    """
    lo, span = values.min(), np.ptp(values)
    fraction = 0.5 * (values - lo) / span if span > 0 else np.zeros_like(values)
    order = np.argsort(cell + fraction)
    sorted_values = values[order]
    cells = int(cell.max()) + 1
    count = np.bincount(cell, minlength=cells)
    start = np.cumsum(count) - count
    has = count > 0
    median = np.full(cells, np.nan)
    low = start[has] + (count[has] - 1) // 2
    high = start[has] + count[has] // 2
    median[has] = 0.5 * (sorted_values[low] + sorted_values[high])
    return median


def gaussian_kernel(sigma_cells: float, truncate: float = 4.0) -> np.ndarray:
    """The normalised 1-D kernel scipy.ndimage.gaussian_filter uses for this sigma and truncate."""
    radius = int(truncate * sigma_cells + 0.5)
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    kernel = np.exp(-0.5 * (x / sigma_cells) ** 2)
    return kernel / kernel.sum()


def gaussian_smooth(elevation: np.ndarray, variance: np.ndarray, sigma_cells: float) -> tuple[np.ndarray, np.ndarray]:
    """Normalised Gaussian convolution of the observed cells, weighted by 1/variance.

    Returns the smoothed elevation and its variance, Σg²w / (Σgw)², on the
    observed cells; NaN elsewhere, as before.
    """
    observed = np.isfinite(elevation)
    weight = np.where(observed, 1.0 / np.where(observed, variance, 1.0), 0.0)
    weighted_z = np.where(observed, weight * np.nan_to_num(elevation), 0.0)
    options = dict(sigma=sigma_cells, mode="constant", cval=0.0, truncate=4.0)
    information = ndimage.gaussian_filter(weight, **options)
    smoothed = ndimage.gaussian_filter(weighted_z, **options)
    squared = gaussian_kernel(sigma_cells) ** 2  # the 2-D kernel is separable, so is its square
    spread = ndimage.correlate1d(weight, squared, axis=0, mode="constant")
    spread = ndimage.correlate1d(spread, squared, axis=1, mode="constant")
    out_z = np.full_like(elevation, np.nan)
    out_var = np.full_like(elevation, np.nan)
    out_z[observed] = smoothed[observed] / information[observed]
    out_var[observed] = spread[observed] / information[observed] ** 2
    return out_z, out_var


def fill_holes(
    elevation: np.ndarray, variance: np.ndarray, observed: np.ndarray, max_distance_cells: float | None = None
) -> np.ndarray:
    """Fill empty cells in place from the Delaunay TIN of the observed cells; returns the filled mask."""
    holes = ~observed
    filled = np.zeros_like(observed)
    if not holes.any() or observed.sum() < 2:
        return filled
    fillable = holes if max_distance_cells is None else holes & within_cells(observed, max_distance_cells)

    rows, cols = np.nonzero(fillable)
    value, spread, done = _fill_between_pairs(elevation, variance, observed, rows, cols)
    elevation[rows[done], cols[done]] = value[done]
    variance[rows[done], cols[done]] = spread[done]
    filled[rows[done], cols[done]] = True

    rest = ~done
    if rest.any():
        rows, cols = rows[rest], cols[rest]
        value, spread, inside = _fill_from_tin(elevation, variance, observed, holes, rows, cols)
        elevation[rows[inside], cols[inside]] = value[inside]
        variance[rows[inside], cols[inside]] = spread[inside]
        filled[rows[inside], cols[inside]] = True
    return filled


def within_cells(mask: np.ndarray, radius_cells: float) -> np.ndarray:
    """Cells whose centre lies within `radius_cells` (Euclidean) of the centre of a cell in `mask`.

    A small radius is a dilation by the disk of lattice offsets, 5–10× faster
    than the distance transform on a 4 M-cell grid; a large one is that transform.
    """
    if radius_cells > 16:
        return ndimage.distance_transform_edt(~mask) <= radius_cells
    r = int(np.floor(radius_cells))
    dr, dc = np.mgrid[-r : r + 1, -r : r + 1]
    return ndimage.binary_dilation(mask, structure=dr**2 + dc**2 <= radius_cells**2)


def _fill_between_pairs(
    elevation: np.ndarray, variance: np.ndarray, observed: np.ndarray, rows: np.ndarray, cols: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """TIN values of holes whose N–S or E–W neighbours are observed: the pair's mean (both pairs': their mean)."""
    ny, nx = observed.shape

    def neighbour(dr: int, dc: int):
        r, c = rows + dr, cols + dc
        ok = (r >= 0) & (r < ny) & (c >= 0) & (c < nx)
        r, c = np.clip(r, 0, ny - 1), np.clip(c, 0, nx - 1)
        ok &= observed[r, c]
        return ok, np.where(ok, elevation[r, c], 0.0), np.where(ok, variance[r, c], 0.0)

    (n_ok, n_z, n_v), (s_ok, s_z, s_v) = neighbour(-1, 0), neighbour(1, 0)
    (w_ok, w_z, w_v), (e_ok, e_z, e_v) = neighbour(0, -1), neighbour(0, 1)
    vertical, horizontal = n_ok & s_ok, w_ok & e_ok
    pairs = vertical.astype(np.float64) + horizontal
    done = pairs > 0
    with np.errstate(invalid="ignore", divide="ignore"):
        # b = 1/2 per vertex of each pair, averaged over the pairs present: b = 1/(2·pairs).
        value = (vertical * (n_z + s_z) + horizontal * (w_z + e_z)) / (2 * pairs)
        spread = (vertical * (n_v + s_v) + horizontal * (w_v + e_v)) / (2 * pairs) ** 2
    return value, spread, done


def _fill_from_tin(
    elevation: np.ndarray,
    variance: np.ndarray,
    observed: np.ndarray,
    holes: np.ndarray,
    rows: np.ndarray,
    cols: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """TIN values at hole cells (rows, cols) from a Delaunay triangulation of the observed cells around their holes."""
    components, _ = ndimage.label(holes, structure=np.ones((3, 3), dtype=bool))
    needed = np.zeros(components.max() + 1, dtype=bool)
    needed[components[rows, cols]] = True
    needed[0] = False
    around = ndimage.binary_dilation(needed[components], structure=np.ones((3, 3), dtype=bool))
    border = np.zeros_like(observed)
    border[[0, -1], :] = border[:, [0, -1]] = True
    v_rows, v_cols = np.nonzero(observed & (around | border))
    n = len(rows)
    value, spread, inside = np.full(n, np.nan), np.full(n, np.nan), np.zeros(n, dtype=bool)
    lattice = np.column_stack([v_cols, v_rows]).astype(np.int64)
    # Lattice points are cocircular everywhere; a tiny fixed jitter lets qhull pick one valid TIN.
    jitter = np.random.default_rng(0).uniform(-1e-5, 1e-5, size=lattice.shape)
    try:
        simplices = Delaunay(lattice + jitter).simplices
    except (QhullError, ValueError):  # fewer than 3 points, or all on one line: no triangle covers anything
        return value, spread, inside
    triangle, bary = _rasterise(lattice, simplices, rows, cols, observed.shape)
    found = triangle >= 0
    corners = simplices[triangle[found]]
    value[found] = (bary[found] * elevation[v_rows[corners], v_cols[corners]]).sum(axis=1)
    spread[found] = (bary[found] ** 2 * variance[v_rows[corners], v_cols[corners]]).sum(axis=1)
    inside[found] = True
    return value, spread, inside


def _rasterise(
    lattice: np.ndarray,
    simplices: np.ndarray,
    rows: np.ndarray,
    cols: np.ndarray,
    shape: tuple[int, int],
    chunk_cells: int = 4_000_000,
) -> tuple[np.ndarray, np.ndarray]:
    """The triangle holding each query cell (-1 if none) and its barycentric coordinates, exactly.

    Each triangle is scanned over its bounding box in integer lattice
    coordinates, so the inside test is exact. A jitter of 1e-5 cells cannot
    flip a lattice triangle (twice its area is an integer, at least 1), so
    only the slivers it made collapse, and they are skipped: their points lie
    on edges of the neighbouring triangles. Triangles whose box holds no
    query are skipped through a summed-area table. This replaces scipy's
    find_simplex, whose per-simplex LAPACK transforms crawl when OpenBLAS
    threads compete for the cores.
    """
    n = len(rows)
    query_id = np.zeros(shape, dtype=np.int64)
    query_id[rows, cols] = np.arange(1, n + 1)
    table = np.zeros((shape[0] + 1, shape[1] + 1), dtype=np.int64)
    table[1:, 1:] = (query_id > 0).cumsum(axis=0).cumsum(axis=1)
    corner = lattice[simplices]  # (m, 3, 2) as (col, row)
    c0, c1 = corner[:, :, 0].min(axis=1), corner[:, :, 0].max(axis=1)
    r0, r1 = corner[:, :, 1].min(axis=1), corner[:, :, 1].max(axis=1)
    queries_in_box = table[r1 + 1, c1 + 1] - table[r0, c1 + 1] - table[r1 + 1, c0] + table[r0, c0]
    a, b, c = corner[:, 0], corner[:, 1], corner[:, 2]
    det = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    candidates = np.flatnonzero((queries_in_box > 0) & (det != 0))

    triangle = np.full(n, -1, dtype=np.int64)
    bary = np.zeros((n, 3))
    width, height = c1 - c0 + 1, r1 - r0 + 1
    sizes = width[candidates] * height[candidates]
    bounds = np.searchsorted(np.cumsum(sizes), np.arange(chunk_cells, sizes.sum() + chunk_cells, chunk_cells))
    for chunk in np.split(candidates, bounds[:-1] + 1):
        if len(chunk) == 0:
            continue
        size = width[chunk] * height[chunk]
        t = np.repeat(chunk, size)
        offset = np.arange(size.sum()) - np.repeat(np.cumsum(size) - size, size)
        x = c0[t] + offset % width[t]
        y = r0[t] + offset // width[t]
        q = query_id[y, x] - 1
        keep = q >= 0
        t, x, y, q = t[keep], x[keep], y[keep], q[keep]
        dx, dy = x - a[t, 0], y - a[t, 1]
        u = dx * (c[t, 1] - a[t, 1]) - dy * (c[t, 0] - a[t, 0])  # det × barycentric of b
        v = (b[t, 0] - a[t, 0]) * dy - (b[t, 1] - a[t, 1]) * dx  # det × barycentric of c
        d = det[t]
        s = np.sign(d)
        hit = (u * s >= 0) & (v * s >= 0) & ((d - u - v) * s >= 0)
        t, q, u, v, d = t[hit], q[hit], u[hit], v[hit], d[hit]
        q, first = np.unique(q, return_index=True)  # a cell on a shared edge takes either triangle
        fresh = triangle[q] < 0
        q, first = q[fresh], first[fresh]
        triangle[q] = t[first]
        bu, bv = u[first] / d[first], v[first] / d[first]
        bary[q] = np.column_stack([1.0 - bu - bv, bu, bv])
    return triangle, bary


def _check_resolution(resolution: float) -> None:
    if not (np.isfinite(resolution) and resolution > 0):
        raise ValueError(f"resolution_m must be a positive number of metres, got {resolution}")


def _checked_variance(variance_m2: np.ndarray | None, n: int, default: float) -> np.ndarray:
    if variance_m2 is None:
        return np.full(n, default)
    variance = np.asarray(variance_m2, dtype=np.float64)
    if variance.shape != (n,):
        raise ValueError(f"variance_m2 must have one value per point, shape ({n},), got {variance.shape}")
    if np.isnan(variance).any():  # otherwise no copy of the caller's array
        variance = np.where(np.isnan(variance), default, variance)
    bad = ~(np.isfinite(variance) & (variance > 0))
    if bad.any():
        raise ValueError(
            f"variance_m2 must be positive and finite; {int(bad.sum())} points are not (first: {variance[bad][0]})"
        )
    return variance
