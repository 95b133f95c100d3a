"""The local metric frame the terrain and filter algorithms work in.

World coordinates are large (UTM eastings ~1e5–1e6) and sometimes in feet
(autzen_trim). Algorithms see float64 metres relative to a local origin, so
their thresholds are metres whatever the CRS; the frame maps results back.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyproj

from mapping.cloud import PointCloud, Units, crs_units


@dataclass(frozen=True)
class MetricFrame:
    """x_metric = (x_world - origin) * metres_per_unit, axis by axis."""

    origin: np.ndarray  # (3,) float64, world coordinates in the CRS
    units: Units
    crs: pyproj.CRS | None

    @classmethod
    def for_cloud(cls, cloud: PointCloud, origin: np.ndarray | None = None) -> MetricFrame:
        """A frame at the cloud's minimum corner (or `origin`), in its CRS's units; metres if it has none."""
        world = cloud.world_xyz
        if origin is None:
            origin = world.min(axis=0) if len(world) else np.zeros(3)
        units = crs_units(cloud.crs) if cloud.crs is not None else Units(1.0, 1.0)
        return cls(np.asarray(origin, dtype=np.float64), units, cloud.crs)

    @property
    def scale(self) -> np.ndarray:
        return np.array([self.units.horizontal_m, self.units.horizontal_m, self.units.vertical_m])

    def to_metric(self, world_xyz: np.ndarray) -> np.ndarray:
        """World coordinates (N×3, CRS units) to local metres."""
        metric = np.subtract(np.asarray(world_xyz, dtype=np.float64), self.origin)
        metric *= self.scale  # in place: one N×3 array, not two
        return metric

    def to_world(self, metric_xyz: np.ndarray) -> np.ndarray:
        """Local metres (N×3) to world coordinates in the CRS's units."""
        return np.asarray(metric_xyz, dtype=np.float64) / self.scale + self.origin


def checked_metric_xyz(xyz_m: np.ndarray, name: str = "xyz_m") -> np.ndarray:
    """`xyz_m` as a contiguous float64 N×3 array of local metres, or a ValueError naming the problem."""
    xyz = np.asarray(xyz_m, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"{name} must be an N×3 array of local metres, got shape {xyz.shape}")
    if not np.isfinite(xyz).all():
        bad = int((~np.isfinite(xyz)).any(axis=1).sum())
        raise ValueError(f"{name} holds {bad} points with NaN or infinite coordinates")
    return np.ascontiguousarray(xyz)
