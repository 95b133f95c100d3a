"""The demo's judgement: per agent, its bias, the correction found and its residual, and the map against the truth.

Simulation knows the truth: each vehicle's GNSS bias is in its sitl config,
and the world every agent captured is `agents.sensors.world_for_region` of the
mission's region (its terrain, `World.ground_height`). So the summary can say
what no deployment could: how far each registration is from the right answer
(the correction should be minus the bias, east-north-up), and how far the
map's ground is from the world's.

- residual before registration: the bias itself (the chunk as published
  carries it whole); after: |correction − (−bias)|;
- coverage: the share of the free region (the goal's region minus its no-fly
  zones) whose `coverage_cell_m` cells hold at least one fused point;
- ground RMSE: the DEM's elevation against the world's terrain, over the
  observed cells of the free region (of the agent's part, per agent).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyproj
import shapely

from mapping.cloud import PointCloud
from mapping.geo import geometry_lonlat2utm
from services.bus.codec import Raster


@dataclass(frozen=True)
class Check:
    """One verdict. A check (the mission done, every product there) decides the exit code; a goal (issue 13's
    numbers: registration residuals, coverage, time) is measured and shown, met or not, and does not."""

    name: str
    ok: bool
    detail: str
    goal: bool = False

    def as_dict(self) -> dict:
        return {"name": self.name, "ok": self.ok, "detail": self.detail, "goal": self.goal}


def bias_enu(bias_ned_m) -> np.ndarray:
    """A NED bias (the sitl's `gnss_bias_m`) in east-north-up, the map CRS's axes."""
    north, east, down = (float(v) for v in bias_ned_m)
    return np.array([east, north, -down])


def residual_m(bias_enu_m: np.ndarray, correction_enu_m) -> float:
    """How far a correction is from the truth, which undoes the bias: |correction + bias|."""
    correction = np.zeros(3) if correction_enu_m is None else np.asarray(correction_enu_m, dtype=float)
    return float(np.linalg.norm(correction + bias_enu_m))


def free_region(region_lonlat: shapely.Geometry, no_fly_lonlat: list[shapely.Geometry], crs) -> shapely.Geometry:
    """The goal's region minus its no-fly zones, in `crs`."""
    free = region_lonlat.difference(shapely.union_all(no_fly_lonlat)) if no_fly_lonlat else region_lonlat
    return geometry_lonlat2utm(free, pyproj.CRS.from_user_input(crs))


def cell_centres(area: shapely.Geometry, cell_m: float) -> np.ndarray:
    """The centres (K×2) of the `cell_m` grid's cells over `area`'s bounds whose centre lies in `area`."""
    x_min, y_min, x_max, y_max = area.bounds
    xs = np.arange(np.floor(x_min / cell_m) * cell_m + cell_m / 2, x_max, cell_m)
    ys = np.arange(np.floor(y_min / cell_m) * cell_m + cell_m / 2, y_max, cell_m)
    x, y = np.meshgrid(xs, ys)
    inside = shapely.contains_xy(area, x, y)
    return np.column_stack([x[inside], y[inside]])


def occupied(xy: np.ndarray, points_xy: np.ndarray, cell_m: float) -> np.ndarray:
    """Which of the cells centred at `xy` hold at least one of `points_xy`."""
    if len(points_xy) == 0 or len(xy) == 0:
        return np.zeros(len(xy), dtype=bool)
    origin = xy.min(axis=0) - cell_m / 2  # a local origin: UTM numbers are large
    cells = np.floor((xy - origin) / cell_m).astype(np.int64)
    hit = np.floor((points_xy - origin) / cell_m).astype(np.int64)
    width = int(max(cells[:, 0].max(), 0)) + 1
    keep = (hit[:, 0] >= 0) & (hit[:, 1] >= 0) & (hit[:, 0] < width)
    taken = np.unique(hit[keep, 1] * width + hit[keep, 0])
    return np.isin(cells[:, 1] * width + cells[:, 0], taken)


def coverage(area: shapely.Geometry, cloud: PointCloud, cell_m: float) -> float:
    """The share of `area`'s cells (in the cloud's CRS) that hold at least one of the cloud's points."""
    xy = cell_centres(area, cell_m)
    if len(xy) == 0:
        return 0.0
    return float(occupied(xy, cloud.world_xyz[:, :2], cell_m).mean())


def covered_area_m2(cloud: PointCloud, cell_m: float) -> float:
    """The ground an agent's points fall on: its distinct `cell_m` cells, in m²."""
    if len(cloud) == 0:
        return 0.0
    xy = cloud.world_xyz[:, :2]
    cells = np.floor((xy - xy.min(axis=0)) / cell_m).astype(np.int64)
    keys = cells[:, 1] * (int(cells[:, 0].max()) + 1) + cells[:, 0]  # one integer per cell: a 1-D unique is fast
    return float(len(np.unique(keys)) * cell_m * cell_m)


def ground_errors(dem: Raster, world, area: shapely.Geometry) -> np.ndarray:
    """The DEM's elevation minus the world's terrain at the centres of its observed cells inside `area`."""
    west, px, _, north, _, py = dem.geotransform
    elevation = np.asarray(dem.bands["elevation"], dtype=np.float64)
    rows, cols = np.nonzero(np.isfinite(elevation))
    x = west + (cols + 0.5) * px
    y = north + (rows + 0.5) * py
    inside = shapely.contains_xy(area, x, y)
    x, y, z = x[inside], y[inside], elevation[rows[inside], cols[inside]]
    if len(z) == 0:
        return np.empty(0)
    ox, oy, oz = world.origin_utm
    return z - (world.ground_height(x - ox, y - oy) + oz)


def rmse(errors: np.ndarray) -> float | None:
    return float(np.sqrt(np.mean(np.square(errors)))) if len(errors) else None
