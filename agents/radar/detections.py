"""RadarDetections: the point list both radar paths produce (on-chip UART and host-side raw chain)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mapping.cloud import SENSOR_CODES, PointCloud

_RADAR = SENSOR_CODES.index("radar")


@dataclass(frozen=True, eq=False)
class RadarDetections:
    """N detected points in the radar frame (TI's: x right, y boresight, z up), metres.

    velocity is radial, m/s, positive away from the radar; snr_db is NaN
    where the source gives none; frame is the radar's frame number.
    """

    xyz: np.ndarray  # (N, 3) float64
    velocity: np.ndarray  # (N,) float64
    snr_db: np.ndarray  # (N,) float64
    frame: np.ndarray  # (N,) int64

    def __post_init__(self) -> None:
        xyz = np.asarray(self.xyz, dtype=np.float64)
        if xyz.ndim != 2 or xyz.shape[1] != 3:
            raise ValueError(f"RadarDetections.xyz must be N×3, got shape {xyz.shape}")
        n = len(xyz)
        columns = {
            "velocity": np.asarray(self.velocity, dtype=np.float64),
            "snr_db": np.asarray(self.snr_db, dtype=np.float64),
            "frame": np.asarray(self.frame, dtype=np.int64),
        }
        for name, values in columns.items():
            if values.shape != (n,):
                raise ValueError(f"RadarDetections.{name} has shape {values.shape}, expected ({n},)")
        object.__setattr__(self, "xyz", xyz)
        for name, values in columns.items():
            object.__setattr__(self, name, values)

    def __len__(self) -> int:
        return len(self.xyz)

    @staticmethod
    def empty() -> RadarDetections:
        return RadarDetections(np.empty((0, 3)), np.empty(0), np.empty(0), np.empty(0, dtype=np.int64))

    @staticmethod
    def concatenate(parts: Sequence[RadarDetections]) -> RadarDetections:
        if not parts:
            return RadarDetections.empty()
        return RadarDetections(
            np.concatenate([p.xyz for p in parts]),
            np.concatenate([p.velocity for p in parts]),
            np.concatenate([p.snr_db for p in parts]),
            np.concatenate([p.frame for p in parts]),
        )

    def to_point_cloud(self) -> PointCloud:
        """A sensor-frame PointCloud (crs None) with velocity, snr, frame and sensor = radar."""
        n = len(self)
        return PointCloud(
            self.xyz,
            attributes={
                "velocity": self.velocity,
                "snr": self.snr_db,
                "frame": self.frame,
                "sensor": np.full(n, _RADAR, dtype=np.uint8),
            },
        )
