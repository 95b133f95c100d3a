"""Each point's vertical noise, from the cloud itself, for clouds that do not carry it.

A photogrammetric cloud's noise grows with range (σ_depth ∝ r², so across a
camera's swath and between flight heights), and a LiDAR's is nearly constant:
one figure for the whole cloud fits neither. `estimate_point_sigma` measures it
where the points are:

1. cells sized so that a typical one holds ~`points_per_cell` points;
2. per cell, the least-squares plane z = a + b·dx + c·dy (one batched 3 × 3
   solve from bincount sums), so that a slope is not taken for noise;
3. the robust spread of the residuals, 1.4826 × MAD, corrected for the three
   fitted parameters (√(n / (n − 3)));
4. a 5 × 5-cell median of those, so that the few cells astride a kerb, a wall
   or a roof edge (whose residuals are the step, not noise) take their
   neighbours' value; cells with too few points take the nearest estimate;
5. at most twice the noise floor around the cell (the quietest quarter of
   its ~10 m block, median over 3 × 3 blocks): a crown or a roof is spread,
   not noise, and must not widen the ground band of the points on it.

Every point gets its cell's figure. On noise that grows across a swath the
estimate follows it to within ~15 % (tests/test_terrain_noise.py).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from mapping.frame import checked_metric_xyz
from mapping.terrain.dem import MAD_TO_SIGMA, cell_median

# A point's sigma is never taken below this: survey LiDAR's few millimetres of ranging noise.
MIN_SIGMA_M = 0.005


def estimate_point_sigma(xyz_m: np.ndarray, points_per_cell: int = 16, min_points: int = 6) -> np.ndarray:
    """The vertical 1σ noise of each point (N×3 local metres), in metres, from its neighbourhood's plane fit."""
    xyz = checked_metric_xyz(xyz_m)
    n = len(xyz)
    if n < min_points:
        return np.full(n, MIN_SIGMA_M)
    lo = xyz[:, :2].min(axis=0)
    occupied = np.unique(np.floor(xyz[:, :2] - lo).astype(np.int64) @ np.array([1, 1 << 31]))
    density = n / max(len(occupied), 1)  # points per m² where there are points
    cell_m = float(np.clip(np.sqrt(points_per_cell / density), 0.25, 10.0))
    ij = np.floor((xyz[:, :2] - lo) / cell_m).astype(np.int64)
    nx, ny = int(ij[:, 0].max()) + 1, int(ij[:, 1].max()) + 1
    cell = ij[:, 1] * nx + ij[:, 0]
    cells = nx * ny
    # Plane per cell, about the cell's centre: sums of the normal equations by bincount.
    dx = xyz[:, 0] - (lo[0] + (ij[:, 0] + 0.5) * cell_m)
    dy = xyz[:, 1] - (lo[1] + (ij[:, 1] + 0.5) * cell_m)
    z = xyz[:, 2]

    def total(weights=None):
        return np.bincount(cell, weights=weights, minlength=cells)

    count = total()
    a = np.empty((cells, 3, 3))
    a[:, 0, 0], a[:, 0, 1], a[:, 0, 2] = count, total(dx), total(dy)
    a[:, 1, 1], a[:, 1, 2], a[:, 2, 2] = total(dx * dx), total(dx * dy), total(dy * dy)
    a[:, 1, 0], a[:, 2, 0], a[:, 2, 1] = a[:, 0, 1], a[:, 0, 2], a[:, 1, 2]
    a += np.eye(3) * 1e-9 * np.maximum(count, 1)[:, None, None]  # empty and collinear cells stay solvable
    b = np.column_stack([total(z), total(dx * z), total(dy * z)])
    plane = np.linalg.solve(a, b[:, :, None])[:, :, 0]
    residual = z - (plane[cell, 0] + plane[cell, 1] * dx + plane[cell, 2] * dy)
    mad = np.full(cells, np.nan)
    mad[: int(cell.max()) + 1] = cell_median(cell, np.abs(residual - cell_median(cell, residual)[cell]))
    with np.errstate(invalid="ignore", divide="ignore"):
        sigma = MAD_TO_SIGMA * mad * np.sqrt(count / np.maximum(count - 3, 1))
    sigma[count < min_points] = np.nan

    grid = sigma.reshape(ny, nx)
    known = np.isfinite(grid)
    if not known.any():
        return np.full(n, MIN_SIGMA_M)
    nearest = ndimage.distance_transform_edt(~known, return_distances=False, return_indices=True)
    grid = ndimage.median_filter(grid[tuple(nearest)], size=5, mode="nearest")
    grid = np.minimum(grid, FLOOR_FACTOR * noise_floor(grid, cell_m))
    return np.maximum(grid.ravel()[cell], MIN_SIGMA_M)


# A cell's estimate is held to this many times the noise floor around it: a tree or a roof is spread,
# not noise, and sensor noise changes over tens of metres, not from one cell to the next.
FLOOR_FACTOR = 2.0


def noise_floor(grid: np.ndarray, cell_m: float, block_m: float = 10.0) -> np.ndarray:
    """The quietest quarter of each ~10 m block's cells, median-filtered over 3 × 3 blocks, back on the grid."""
    k = max(1, int(round(block_m / cell_m)))
    ny, nx = grid.shape
    by, bx = -(-ny // k), -(-nx // k)
    padded = np.full((by * k, bx * k), np.nan)
    padded[:ny, :nx] = grid
    blocks = padded.reshape(by, k, bx, k).transpose(0, 2, 1, 3).reshape(by, bx, k * k)
    floor = np.nanpercentile(blocks, 25, axis=2)
    floor = ndimage.median_filter(floor, size=3, mode="nearest")
    return np.repeat(np.repeat(floor, k, axis=0), k, axis=1)[:ny, :nx]
