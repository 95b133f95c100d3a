"""Traversability in [0, 1] from a DEM's slope, step height and roughness.

This follows the traversability filters of ETH's traversability_estimation
on grid_map (Wermelinger et al. 2016, "Navigation planning for legged robots
in challenging terrain", IROS). Each cell is scored over a window of
`window_cells` × `window_cells` cells around it:

- **slope**: the tilt of the least-squares plane through the window's
  cells, atan(|∇z|);
- **step**: the largest height difference in the window, max z − min z;
- **roughness**: the standard deviation of the cells' residuals to that
  plane. Given the cells' variances, the part that measurement noise
  explains is removed first: E[residual²] = σ²(n − 3)/n for a plane fitted
  to n noisy cells. Without that, a noisy radar DEM looks rough everywhere.

Each value v with critical value c scores s = 1 − v / c, clipped to [0, 1].
The cell's traversability is the weighted mean Σ wₖsₖ / Σ wₖ, and it is 0
when any value reaches its critical value. Cells flagged in `object_mask`
(a non-ground point stood above the ground there) are 0. The result is NaN
where the DEM has no elevation, or where the window holds too few cells to
fit a plane (fewer than 3, or all on one line). NaN is "unknown", a state of
its own as in Nav2's costmaps and grid_map, not a low score: the DEM leaves a
cell without elevation when no point lies within its fill distance
(`DEMConfig.max_fill_distance_cells`, 3 cells), so a void is never scored as
the plane a TIN would draw across it.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator
from scipy import ndimage


class TraversabilityConfig(BaseModel):
    """Critical values and weights; lengths in metres, the slope in degrees."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    max_slope_deg: float = Field(30.0, gt=0, lt=90, description="slope at which a cell becomes non-traversable")
    max_step_m: float = Field(0.3, gt=0, description="height difference within the window that blocks")
    max_roughness_m: float = Field(0.1, gt=0, description="residual standard deviation to the plane that blocks")
    window_cells: int = Field(3, ge=3, description="odd side of the square window, in cells")
    slope_weight: float = Field(0.5, ge=0)
    step_weight: float = Field(0.25, ge=0)
    roughness_weight: float = Field(0.25, ge=0)

    @field_validator("window_cells")
    @classmethod
    def _odd(cls, value: int) -> int:
        if value % 2 == 0:
            raise ValueError(f"window_cells must be odd so the window centres on its cell, got {value}")
        return value

    @model_validator(mode="after")
    def _some_weight(self) -> TraversabilityConfig:
        if self.slope_weight + self.step_weight + self.roughness_weight <= 0:
            raise ValueError("at least one of slope_weight, step_weight and roughness_weight must be positive")
        return self


def traversability(
    elevation: np.ndarray,
    resolution_m: float,
    config: TraversabilityConfig | None = None,
    variance: np.ndarray | None = None,
    object_mask: np.ndarray | None = None,
) -> np.ndarray:
    """The traversability of each cell of `elevation` (2-D, metres); see the module docstring."""
    config = config or TraversabilityConfig()
    z = np.asarray(elevation, dtype=np.float64)
    if z.ndim != 2:
        raise ValueError(f"elevation must be a 2-D grid, got shape {z.shape}")
    if not (np.isfinite(resolution_m) and resolution_m > 0):
        raise ValueError(f"resolution_m must be a positive number of metres, got {resolution_m}")
    for name, layer in (("variance", variance), ("object_mask", object_mask)):
        if layer is not None and np.shape(layer) != z.shape:
            raise ValueError(f"{name} has shape {np.shape(layer)}, the elevation {z.shape}")

    slope, step, roughness = terrain_measures(z, resolution_m, config.window_cells, variance)
    scores = [
        (config.slope_weight, slope, config.max_slope_deg),
        (config.step_weight, step, config.max_step_m),
        (config.roughness_weight, roughness, config.max_roughness_m),
    ]
    total = sum(weight for weight, _, _ in scores)
    score = sum(weight * np.clip(1.0 - value / critical, 0.0, 1.0) for weight, value, critical in scores) / total
    blocked = np.zeros(z.shape, dtype=bool)
    for _, value, critical in scores:
        blocked |= value >= critical  # NaN compares False; NaN already propagates through score
    score = np.where(blocked, 0.0, score)
    if object_mask is not None:
        score = np.where(np.asarray(object_mask, dtype=bool), 0.0, score)
    return score


def terrain_measures(
    elevation: np.ndarray, resolution_m: float, window_cells: int = 3, variance: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Slope (degrees), step (m) and roughness (m) per cell over a square window; NaN where unknown.

    The plane fit uses window sums computed by correlation, so it costs a few
    passes over the grid whatever the window: Σ1, Σx, Σy, Σx², Σxy, Σy² of
    the observed cells, and Σz, Σxz, Σyz, Σz², with (x, y) the offsets in
    metres from the window's centre.
    """
    known = np.isfinite(elevation)
    # Heights relative to their mean keep the moment sums well conditioned.
    z = np.where(known, elevation - (np.nanmean(elevation) if known.any() else 0.0), 0.0)
    m = known.astype(np.float64)
    half = window_cells // 2
    offsets = np.arange(-half, half + 1) * resolution_m
    dy, dx = np.meshgrid(-offsets, offsets, indexing="ij")  # row index grows southwards: y = −row

    def window_sum(values: np.ndarray, kernel: np.ndarray) -> np.ndarray:
        return ndimage.correlate(values, kernel, mode="constant", cval=0.0)

    ones = np.ones_like(dx)
    n = window_sum(m, ones)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_x, mean_y, mean_z = (window_sum(v, k) / n for v, k in ((m, dx), (m, dy), (z, ones)))
        cxx = window_sum(m, dx * dx) / n - mean_x**2
        cyy = window_sum(m, dy * dy) / n - mean_y**2
        cxy = window_sum(m, dx * dy) / n - mean_x * mean_y
        cxz = window_sum(z, dx) / n - mean_x * mean_z
        cyz = window_sum(z, dy) / n - mean_y * mean_z
        czz = window_sum(z * z, ones) / n - mean_z**2
        det = cxx * cyy - cxy**2
        fit = known & (n >= 3) & (det > 1e-9 * resolution_m**4)
        a = np.where(fit, (cyy * cxz - cxy * cyz) / det, np.nan)  # dz/dx
        b = np.where(fit, (cxx * cyz - cxy * cxz) / det, np.nan)  # dz/dy
        residual = czz - a * cxz - b * cyz  # mean squared residual to the plane
        if variance is not None:
            noise = window_sum(np.where(known, np.nan_to_num(variance), 0.0), ones) / n
            residual = residual - noise * (n - 3) / n
        roughness = np.sqrt(np.clip(residual, 0.0, None))
    slope = np.degrees(np.arctan(np.hypot(a, b)))

    footprint = np.ones((window_cells, window_cells), dtype=bool)
    highest = ndimage.maximum_filter(np.where(known, z, -np.inf), footprint=footprint, mode="constant", cval=-np.inf)
    lowest = ndimage.minimum_filter(np.where(known, z, np.inf), footprint=footprint, mode="constant", cval=np.inf)
    step = np.where(fit, highest - lowest, np.nan)
    return slope, step, np.where(fit, roughness, np.nan)
