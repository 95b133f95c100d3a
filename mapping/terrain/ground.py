"""Ground segmentation: which points of a cloud are bare earth.

Two methods, both on N×3 float64 local metres (`mapping.frame.MetricFrame`):

- `dbscan_ground`: the radar terrain paper's method (section 4): cluster the
  cloud with DBSCAN and take as ground the largest cluster whose centroid lies
  within 0.2 m of the ground level the drone sensed. It suits the sparse,
  flat-site radar clouds the paper flew, and it needs that sensed level.
- `smrf_ground`: the Simple Morphological Filter (SMRF) of Pingel, Clarke &
  McBride (2013), "An improved simple morphological filter for the terrain
  classification of airborne LIDAR data", ISPRS J. Photogramm. Remote Sens.
  77, 21–30. It is the robust filter for real aerial LiDAR: it needs no
  sensed level and copes with slopes, buildings and vegetation.

`ground_errors` scores a mask with the ISPRS filter-test definitions
(Sithole & Vosselman 2003): total, type I and type II error.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy import ndimage, sparse
from scipy.sparse.linalg import spsolve

from mapping.frame import checked_metric_xyz
from mapping.terrain.dem import MAX_GRID_CELLS, GridSizeError, finest_resolution


class SMRFConfig(BaseModel):
    """SMRF parameters; the defaults are the published ones (Pingel et al. 2013, PDAL filters.smrf), but for
    how empty cells are filled (`empty_cells`, see there).

    Lengths are metres and slopes rise over run.
    """

    model_config = ConfigDict(extra="forbid")

    cell_m: float = Field(1.0, gt=0, description="minimum-surface cell size")
    slope: float = Field(0.15, gt=0, description="terrain slope tolerated by the opening (rise/run)")
    window_m: float = Field(18.0, gt=0, description="largest opening radius; objects wider than twice this stay")
    threshold_m: float = Field(0.5, ge=0, description="elevation threshold above/below the provisional DEM")
    scalar: float = Field(1.25, ge=0, description="extra threshold per unit of DEM slope")
    # The paper's low-outlier step: the same filter on the inverted surface, slope 500 %,
    # window of one cell. False leaves low noise to a separate filter (PDAL runs filters.elm first).
    low_outliers: bool = True
    low_outlier_slope: float = Field(5.0, gt=0)
    low_outlier_window_m: float = Field(1.0, gt=0)
    # How the provisional DEM and its slope are read at each point; the paper found cubic splines best.
    interpolation: Literal["nearest", "linear", "cubic"] = "cubic"
    # How empty cells of the minimum surface are filled before the openings. The paper inpaints them
    # (springs), which draws a gentle ramp from a roof seen in strips (a radar's lanes) across the unseen
    # ground beside it: the openings then cut it a little per radius, never past the threshold, and the
    # roof stays ground. "nearest" gives each empty cell its nearest cell's z, which keeps a wall a step.
    empty_cells: Literal["nearest", "spring"] = "nearest"


@dataclass(frozen=True)
class GroundErrors:
    """ISPRS filter-test errors as fractions in [0, 1] (Sithole & Vosselman 2003).

    type_i: bare-earth points rejected as objects / bare-earth points.
    type_ii: object points accepted as ground / object points.
    total: misclassified points / all points.
    A rate whose denominator is empty (no bare earth, or no objects) is NaN.
    """

    total: float
    type_i: float
    type_ii: float
    n_ground: int
    n_object: int

    def __str__(self) -> str:
        return (
            f"total {100 * self.total:.2f} %, type I {100 * self.type_i:.2f} %, type II {100 * self.type_ii:.2f} % "
            f"({self.n_ground} bare earth, {self.n_object} object)"
        )


def ground_errors(predicted_ground: np.ndarray, true_ground: np.ndarray) -> GroundErrors:
    """Total, type I and type II error of a ground mask against the reference one."""
    predicted = np.asarray(predicted_ground, dtype=bool)
    truth = np.asarray(true_ground, dtype=bool)
    if predicted.shape != truth.shape or predicted.ndim != 1:
        raise ValueError(
            f"predicted and true ground must be equal-length 1-D masks, got {predicted.shape} and {truth.shape}"
        )
    if len(truth) == 0:
        raise ValueError("no points to score")
    n_ground = int(truth.sum())
    n_object = len(truth) - n_ground
    rejected = int((truth & ~predicted).sum())  # type I: bare earth called object
    accepted = int((~truth & predicted).sum())  # type II: object called ground
    return GroundErrors(
        total=(rejected + accepted) / len(truth),
        type_i=rejected / n_ground if n_ground else float("nan"),
        type_ii=accepted / n_object if n_object else float("nan"),
        n_ground=n_ground,
        n_object=n_object,
    )


# --- the radar paper's method ---------------------------------------------------------------


def dbscan_ground(
    xyz_m: np.ndarray,
    sensed_ground_z_m: float,
    eps_m: float = 0.5,
    min_points: int = 10,
    tolerance_m: float = 0.2,
) -> np.ndarray:
    """Ground mask by the radar terrain paper's rule (section 4, segmentation).

    DBSCAN (Ester et al. 1996, Open3D's `cluster_dbscan`) clusters the points;
    the ground is the largest cluster whose centroid z lies within
    `tolerance_m` (the paper's 0.2 m) of `sensed_ground_z_m`, the ground level
    measured by the drone's own sensors, in the same frame as `xyz_m`. The paper
    gives no eps or minimum cluster size; the defaults suit a grid-averaged
    radar cloud with decimetre spacing. Every other cluster, and DBSCAN noise,
    is not ground. Raises ValueError when no cluster qualifies.
    """
    import open3d as o3d

    xyz = checked_metric_xyz(xyz_m)
    if not np.isfinite(sensed_ground_z_m):
        raise ValueError(f"sensed_ground_z_m must be a finite height in metres, got {sensed_ground_z_m}")
    if eps_m <= 0 or min_points < 1 or tolerance_m < 0:
        raise ValueError(
            f"need eps_m > 0, min_points ≥ 1 and tolerance_m ≥ 0; got {eps_m}, {min_points}, {tolerance_m}"
        )
    if len(xyz) == 0:
        raise ValueError("the cloud is empty: no cluster can be the ground")

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    labels = np.asarray(cloud.cluster_dbscan(eps=eps_m, min_points=min_points, print_progress=False))
    clustered = labels >= 0
    if not clustered.any():
        raise ValueError(
            f"DBSCAN found no cluster in {len(xyz)} points (eps {eps_m} m, min_points {min_points}): all are noise"
        )
    sizes = np.bincount(labels[clustered])
    centroid_z = np.bincount(labels[clustered], weights=xyz[clustered, 2]) / np.maximum(sizes, 1)
    offsets = np.abs(centroid_z - sensed_ground_z_m)
    candidates = np.flatnonzero((offsets <= tolerance_m) & (sizes > 0))
    if len(candidates) == 0:
        nearest = int(np.argmin(np.where(sizes > 0, offsets, np.inf)))
        raise ValueError(
            f"no DBSCAN cluster has its centroid within {tolerance_m} m of the sensed ground level "
            f"{sensed_ground_z_m:.3f} m; the nearest of {int((sizes > 0).sum())} clusters has its centroid at "
            f"z = {centroid_z[nearest]:.3f} m ({int(sizes[nearest])} points, {offsets[nearest]:.3f} m away)"
        )
    ground_label = candidates[np.argmax(sizes[candidates])]
    return labels == ground_label


# --- SMRF -----------------------------------------------------------------------------------


def smrf_ground(
    xyz_m: np.ndarray,
    config: SMRFConfig | None = None,
    progress: Callable[[str], None] | None = None,
    threshold_m: np.ndarray | None = None,
) -> np.ndarray:
    """Ground mask by SMRF (Pingel, Clarke & McBride 2013); True = bare earth.

    The paper's steps, on a grid of `cell_m` cells:

    1. the minimum surface: the lowest z in each cell; empty cells take their
       nearest cell's z (`empty_cells="nearest"`, the default), or are inpainted
       with the spring metaphor as in the paper (`"spring"`, D'Errico's
       inpaint_nans method 4): each cell is tied to its eight neighbours by
       zero-length springs and the empty ones settle where the energy is
       lowest, a sparse linear system solved exactly. See SMRFConfig.empty_cells
       for why nearest is the default.
    2. low outliers, as the paper flags them: the same progressive filter on
       the inverted surface, slope 500 %, one-cell window. Unlike PDAL, the flagged
       cells are removed and re-inpainted before step 3, so that a pit does not
       drag the openings down around it (the role PDAL gives filters.elm).
    3. the progressive morphological filter: openings with disc structuring
       elements of radius 1, 2, … ceil(window_m / cell_m) cells, each applied to
       the previous opened surface; a cell is an object when the last surface
       minus the opened one exceeds slope × radius × cell_m.
    4. the provisional DEM: the minimum surface with object, low and empty
       cells removed, inpainted with springs (a smooth surface to classify against).
    5. classification: the DEM and its slope (gradient magnitude) are
       interpolated at every point (cubic spline by default, as the paper
       recommends; `scipy.ndimage.map_coordinates`) and a point is ground when
       |z − DEM| ≤ threshold_m + scalar × slope.

    `threshold_m`, if given, is the band per point instead of `config.threshold_m`
    (a noisy point judged by its own noise: terrain passes 3σ of each point).
    The optional net-cutting step for very large buildings is not implemented.
    `progress`, if given, is told the name of each step as it starts. Cost is
    O(points + (window/cell)² × cells): about 0.7 s for 1M points at 5 points/m².
    """
    config = config or SMRFConfig()
    progress = progress or (lambda step: None)
    xyz = checked_metric_xyz(xyz_m)
    if len(xyz) == 0:
        return np.zeros(0, dtype=bool)
    grid = _Grid.around(xyz, config.cell_m)
    reach = np.ceil(config.window_m / config.cell_m) + 2  # beyond the largest opening, nearest-filled
    progress(f"SMRF minimum surface ({grid.rows} × {grid.cols} cells)")
    zmin = grid.minimum_surface(xyz)
    empty = np.isnan(zmin)
    fill = nearest_fill if config.empty_cells == "nearest" else lambda grid: inpaint(grid, reach)
    surface = fill(zmin)

    low = np.zeros_like(empty)
    if config.low_outliers:
        progress("SMRF low outliers")
        low = progressive_filter(-surface, config.cell_m, config.low_outlier_slope, config.low_outlier_window_m)
        low &= ~empty
        if low.any():
            surface = fill(np.where(low, np.nan, zmin))

    progress("SMRF progressive opening")
    objects = progressive_filter(surface, config.cell_m, config.slope, config.window_m)

    unknown = empty | low | objects
    if unknown.all():
        return np.zeros(len(xyz), dtype=bool)
    progress("SMRF provisional DEM")
    dem = inpaint(np.where(unknown, np.nan, zmin), reach)

    progress("SMRF classification")
    band = config.threshold_m if threshold_m is None else np.asarray(threshold_m, dtype=np.float64)
    return _classify(xyz, grid, dem, config, band)


def nearest_fill(grid: np.ndarray) -> np.ndarray:
    """NaN cells take the value of their nearest non-NaN cell (Euclidean); a grid with none is returned as is."""
    unknown = np.isnan(grid)
    if not unknown.any() or unknown.all():
        return grid.copy()
    nearest = ndimage.distance_transform_edt(unknown, return_distances=False, return_indices=True)
    return grid[tuple(nearest)]


def progressive_filter(surface: np.ndarray, cell_m: float, slope: float, window_m: float) -> np.ndarray:
    """SMRF's object mask: openings with growing discs, slope-scaled thresholds.

    `surface` must be complete (no NaN). The radius grows by one cell from 1 to
    ceil(window_m / cell_m); each opening acts on the previous opened surface.
    """
    objects = np.zeros(surface.shape, dtype=bool)
    last = surface
    for radius in range(1, int(np.ceil(window_m / cell_m - 1e-9)) + 1):
        opened = disc_opening(last, radius)
        objects |= (last - opened) > slope * radius * cell_m
        last = opened
    return objects


def disc_opening(surface: np.ndarray, radius: int) -> np.ndarray:
    """Grey opening of a 2-D array by a disc of `radius` cells (x² + y² ≤ r²)."""
    return _disc_filter(_disc_filter(surface, radius, np.minimum), radius, np.maximum)


def _disc_filter(surface: np.ndarray, radius: int, reduce: np.ufunc) -> np.ndarray:
    """Erosion (np.minimum) or dilation (np.maximum) by a disc, as row segments.

    The disc is a stack of horizontal segments of half-width floor(sqrt(r² − dy²));
    a 1-D running min/max per segment width, shifted by dy, costs O(cells) each,
    so a disc of radius r costs O(r × cells) instead of O(r² × cells) for
    `ndimage.grey_erosion` with a disc footprint. Cells outside the grid are
    ignored (padded with ±inf).
    """
    if radius < 1:
        return surface.copy()
    fill = np.inf if reduce is np.minimum else -np.inf
    line = ndimage.minimum_filter1d if reduce is np.minimum else ndimage.maximum_filter1d
    rows = surface.shape[0]
    padded = np.pad(surface, ((radius, radius), (0, 0)), constant_values=fill)
    out = np.full(surface.shape, fill)
    half_widths = np.floor(np.sqrt(radius**2 - np.arange(-radius, radius + 1) ** 2) + 1e-9).astype(int)
    for half in np.unique(half_widths):
        filtered = line(padded, 2 * half + 1, axis=1, mode="constant", cval=fill)
        for dy in np.flatnonzero(half_widths == half):  # dy index 0..2r ↔ offset −r..r
            reduce(out, filtered[dy : dy + rows], out=out)
    return out


def inpaint(grid: np.ndarray, reach_cells: float | None = None) -> np.ndarray:
    """Fill NaN cells by the spring metaphor: each cell tied to its 8 neighbours by equal springs.

    The filled values minimise Σ (z_i − z_j)² over neighbouring pairs with the
    known cells held fixed (D'Errico 2004, inpaint_nans method 4), i.e. they
    solve a graph-Laplace equation, here one sparse direct solve over the
    unknown cells. A grid with no known cell is returned unchanged.

    With `reach_cells`, unknown cells farther than that from every known cell
    take the nearest known value and are held fixed: what lies beyond SMRF's
    window cannot change a point's class, and a survey's bounding box is
    mostly such cells (a flight's turns, the land beside a diagonal region),
    which made the direct solve the whole run's time and memory.
    """
    unknown = np.isnan(grid)
    if not unknown.any() or unknown.all():
        return grid.copy()
    if reach_cells is not None:
        distance, nearest = ndimage.distance_transform_edt(unknown, return_indices=True)
        far = distance > reach_cells
        if far.any():
            grid = np.where(far, grid[tuple(nearest)], grid)
            unknown &= ~far
            if not unknown.any():
                return grid
    rows, cols = grid.shape
    index = np.full(grid.shape, -1, dtype=np.int64)
    index[unknown] = np.arange(int(unknown.sum()))
    n = int(unknown.sum())
    known_values = np.where(unknown, 0.0, grid)

    degree = np.zeros(n)
    rhs = np.zeros(n)
    a_rows, a_cols = [], []
    for dr, dc in ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)):
        # Cells (r, c) whose neighbour (r + dr, c + dc) is inside the grid.
        here = (slice(max(0, -dr), rows - max(0, dr)), slice(max(0, -dc), cols - max(0, dc)))
        there = (slice(max(0, dr), rows - max(0, -dr)), slice(max(0, dc), cols - max(0, -dc)))
        me, other = index[here], index[there]
        mine = me >= 0
        degree += np.bincount(me[mine], minlength=n)
        other_unknown = mine & (other >= 0)
        a_rows.append(me[other_unknown])
        a_cols.append(other[other_unknown])
        other_known = mine & (other < 0)
        rhs += np.bincount(me[other_known], weights=known_values[there][other_known], minlength=n)
    off_rows, off_cols = np.concatenate(a_rows), np.concatenate(a_cols)
    matrix = sparse.csr_matrix(
        (
            np.concatenate([degree, -np.ones(len(off_rows))]),
            (np.concatenate([np.arange(n), off_rows]), np.concatenate([np.arange(n), off_cols])),
        ),
        shape=(n, n),
    )
    filled = grid.copy()
    filled[unknown] = spsolve(matrix.tocsc(), rhs)
    return filled


@dataclass(frozen=True)
class _Grid:
    """Cells of `cell_m` from (x0, y0); row = y, column = x; cell (r, c) spans [x0 + c·cell, x0 + (c+1)·cell)."""

    x0: float
    y0: float
    cell_m: float
    rows: int
    cols: int

    @classmethod
    def around(cls, xyz: np.ndarray, cell_m: float) -> _Grid:
        x0, y0 = xyz[:, 0].min(), xyz[:, 1].min()
        cols = int((xyz[:, 0].max() - x0) // cell_m) + 1
        rows = int((xyz[:, 1].max() - y0) // cell_m) + 1
        if rows * cols > MAX_GRID_CELLS:
            bounds = (float(x0), float(y0), float(xyz[:, 0].max()), float(xyz[:, 1].max()))
            raise GridSizeError(
                f"the ground filter's grid of {cell_m:g} m cells over {cols * cell_m:,.0f} m × {rows * cell_m:,.0f} m "
                f"would hold {rows * cols:,} cells ({rows:,} × {cols:,}), more than the limit of {MAX_GRID_CELLS:,}; "
                f"the finest smrf.cell_m that fits is {finest_resolution(bounds, MAX_GRID_CELLS):g} m "
                "(or split the cloud into tiles)"
            )
        return cls(float(x0), float(y0), float(cell_m), rows, cols)

    def cell_index(self, xyz: np.ndarray) -> np.ndarray:
        # In place: the same indices with two or three temporaries of the points' size, not eight.
        where = np.subtract(xyz[:, 0], self.x0)
        where //= self.cell_m
        col = where.astype(np.int64)
        np.subtract(xyz[:, 1], self.y0, out=where)
        where //= self.cell_m
        index = where.astype(np.int64)
        del where
        np.minimum(col, self.cols - 1, out=col)
        np.minimum(index, self.rows - 1, out=index)
        index *= self.cols
        index += col
        return index

    def minimum_surface(self, xyz: np.ndarray) -> np.ndarray:
        """The lowest z per cell; NaN where a cell holds no point."""
        zmin = np.full(self.rows * self.cols, np.inf)
        for start in range(0, len(xyz), _CLASSIFY_CHUNK_POINTS):  # chunks: a minimum is the same in any order
            part = xyz[start : start + _CLASSIFY_CHUNK_POINTS]
            np.minimum.at(zmin, self.cell_index(part), part[:, 2])
        zmin[np.isinf(zmin)] = np.nan
        return zmin.reshape(self.rows, self.cols)

    def fractional_index(self, xyz: np.ndarray) -> np.ndarray:
        """(row, col) of each point in cell units, cell centres at integers: for map_coordinates."""
        where = np.empty((2, len(xyz)))
        np.subtract(xyz[:, 1], self.y0, out=where[0])
        np.subtract(xyz[:, 0], self.x0, out=where[1])
        where /= self.cell_m
        where -= 0.5
        return where


def _classify(xyz: np.ndarray, grid: _Grid, dem: np.ndarray, config: SMRFConfig, band) -> np.ndarray:
    """SMRF step 5: ground where |z − DEM| ≤ threshold + scalar × slope, both read at the point."""
    slope = np.hypot(*_gradient(dem, grid.cell_m))
    order = {"nearest": 0, "linear": 1, "cubic": 3}[config.interpolation]
    # The points in chunks: a few chunk-sized temporaries instead of five arrays of every point (each
    # chunk's map_coordinates prefilters the small grid again, the same coefficients every time).
    ground = np.empty(len(xyz), dtype=bool)
    for start in range(0, len(xyz), _CLASSIFY_CHUNK_POINTS):
        part = slice(start, start + _CLASSIFY_CHUNK_POINTS)
        where = grid.fractional_index(xyz[part])
        surface_z = ndimage.map_coordinates(dem, where, order=order, mode="nearest")
        point_slope = ndimage.map_coordinates(slope, where, order=min(order, 1), mode="nearest")
        chunk_band = band if np.ndim(band) == 0 else band[part]
        ground[part] = np.abs(xyz[part, 2] - surface_z) <= chunk_band + config.scalar * point_slope
    return ground


_CLASSIFY_CHUNK_POINTS = 2_000_000


def _gradient(dem: np.ndarray, cell_m: float) -> tuple[np.ndarray, np.ndarray]:
    """dz/dy and dz/dx (central differences); zero along an axis only one cell long."""
    return tuple(np.gradient(dem, cell_m, axis=axis) if dem.shape[axis] > 1 else np.zeros_like(dem) for axis in (0, 1))
