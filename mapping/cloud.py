"""A point cloud that always knows its frame.

xyz is either float64 world coordinates in the cloud's CRS, or float32
offsets from a stated local origin (float64, in the same CRS): UTM eastings
are ~1e5–1e6 m, and float32 alone would round them to decimetres. The CRS
travels with the cloud (DESIGN.md, Frames); a cloud with no CRS is allowed
only in memory, and whoever needs one says so with `require_crs`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pyproj

# Named per-point attributes and the dtype each is stored in.
ATTRIBUTE_DTYPES: dict[str, np.dtype] = {
    "intensity": np.dtype(np.float32),
    "snr": np.dtype(np.float32),  # dB
    "velocity": np.dtype(np.float32),  # radial, m/s, positive away from the sensor
    "time": np.dtype(np.float64),  # seconds, POSIX or sensor clock
    "sensor": np.dtype(np.uint8),  # index into SENSOR_CODES
    "variance": np.dtype(np.float32),  # vertical variance, in the CRS's vertical unit squared
    "sigma": np.dtype(np.float32),  # the sensor model's expected 1σ vertical error of the point, metres
    "classification": np.dtype(np.uint8),  # ASPRS LAS classes: 2 = ground
    "agent": np.dtype(np.uint16),  # index into the agent ids the cloud travels with (registration.fusion.FusedMap)
    "frame": np.dtype(np.int32),  # sensor frame number (radar); int32: Open3D's PLY writer has no uint32
    "return_number": np.dtype(np.uint8),  # LiDAR pulse return, 1 = first
    "number_of_returns": np.dtype(np.uint8),  # returns of that pulse
    "red": np.dtype(np.uint16),  # colour, 16 bits per channel as LAS stores it
    "green": np.dtype(np.uint16),
    "blue": np.dtype(np.uint16),
}
SENSOR_CODES = ("unknown", "lidar", "camera", "radar")
GROUND_CLASS = 2


class CloudError(ValueError):
    """A cloud that cannot be used as asked: wrong shape, no CRS, unknown attribute."""


@dataclass(frozen=True)
class Units:
    """Metres per unit of a CRS's horizontal and vertical axes."""

    horizontal_m: float
    vertical_m: float

    def horizontal(self, metres: float) -> float:
        """A horizontal length given in metres, in the CRS's unit."""
        return metres / self.horizontal_m

    def vertical(self, metres: float) -> float:
        """A vertical length given in metres, in the CRS's unit."""
        return metres / self.vertical_m


def crs_units(crs: pyproj.CRS) -> Units:
    """The metres per unit of `crs`'s axes: autzen_trim's LCC is in (international) feet, UTM in metres.

    A geographic CRS has no metric horizontal unit and is refused; a CRS with
    no vertical axis is taken to measure heights in its horizontal unit.
    """
    if crs.is_geocentric:
        factor = crs.axis_info[0].unit_conversion_factor
        return Units(factor, factor)
    horizontal = vertical = None
    for axis in crs.axis_info:
        if axis.direction in ("east", "north", "west", "south"):
            if axis.unit_name in ("degree", "radian", "grad"):
                raise CloudError(f"CRS {crs.name!r} is geographic (unit {axis.unit_name}); project it first")
            horizontal = horizontal or axis.unit_conversion_factor
        elif axis.direction in ("up", "down"):
            vertical = vertical or axis.unit_conversion_factor
    if horizontal is None:
        raise CloudError(f"CRS {crs.name!r} has no horizontal axes")
    return Units(horizontal, vertical or horizontal)


@dataclass
class PointCloud:
    """N points with named attributes, in `crs`, optionally as float32 offsets from `origin`."""

    xyz: np.ndarray
    crs: pyproj.CRS | None = None
    origin: np.ndarray | None = None
    attributes: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        xyz = np.asarray(self.xyz)
        if xyz.ndim != 2 or xyz.shape[1] != 3:
            raise CloudError(f"xyz must be N×3, got shape {xyz.shape}")
        if self.origin is None:
            self.xyz = np.ascontiguousarray(xyz, dtype=np.float64)
        else:
            origin = np.asarray(self.origin, dtype=np.float64)
            if origin.size != 3:
                raise CloudError(f"origin must be 3 coordinates, got shape {origin.shape}")
            self.origin = origin.reshape(3)
            self.xyz = np.ascontiguousarray(xyz, dtype=np.float32)
        if self.crs is not None and not isinstance(self.crs, pyproj.CRS):
            try:
                self.crs = pyproj.CRS.from_user_input(self.crs)
            except pyproj.exceptions.CRSError as exc:
                raise CloudError(f"crs {self.crs!r} is not a CRS pyproj knows: {exc}") from exc
        attributes = {}
        for name, values in self.attributes.items():
            if name not in ATTRIBUTE_DTYPES:
                raise CloudError(f"unknown attribute {name!r}; known: {', '.join(ATTRIBUTE_DTYPES)}")
            values = np.asarray(values, dtype=ATTRIBUTE_DTYPES[name])
            if values.shape != (len(self.xyz),):
                raise CloudError(f"attribute {name!r} has shape {values.shape}, expected ({len(self.xyz)},)")
            attributes[name] = values
        self.attributes = attributes

    def __len__(self) -> int:
        return len(self.xyz)

    @property
    def world_xyz(self) -> np.ndarray:
        """float64 coordinates in the CRS."""
        if self.origin is None:
            return self.xyz
        return self.xyz.astype(np.float64) + self.origin

    def local_xyz(self, origin: np.ndarray) -> np.ndarray:
        """float64 offsets from `origin`: what kd-trees and registration should see."""
        return self.world_xyz - np.asarray(origin, dtype=np.float64)

    def to_local(self, origin: np.ndarray | None = None) -> PointCloud:
        """The same points as float32 offsets from `origin` (default: the minimum corner)."""
        world = self.world_xyz
        if origin is None:
            origin = world.min(axis=0) if len(world) else np.zeros(3)
        origin = np.asarray(origin, dtype=np.float64)
        return PointCloud(world - origin, self.crs, origin, dict(self.attributes))

    def to_world(self) -> PointCloud:
        """The same points as float64 coordinates in the CRS."""
        return PointCloud(self.world_xyz, self.crs, None, dict(self.attributes))

    def select(self, mask_or_index: np.ndarray) -> PointCloud:
        """The points picked by a boolean mask or an index array, with their attributes."""
        return PointCloud(
            self.xyz[mask_or_index],
            self.crs,
            self.origin,
            {name: values[mask_or_index] for name, values in self.attributes.items()},
        )

    def with_xyz(self, xyz: np.ndarray, crs: pyproj.CRS | None = None) -> PointCloud:
        """The same attributes on new float64 world coordinates (after a transform or reprojection)."""
        return PointCloud(xyz, crs if crs is not None else self.crs, None, dict(self.attributes))

    def require_crs(self, purpose: str) -> pyproj.CRS:
        """The CRS, or a CloudError saying what needed it."""
        if self.crs is None:
            raise CloudError(f"{purpose} needs the cloud's CRS, and this cloud has none")
        return self.crs

    @property
    def units(self) -> Units:
        """Metres per unit of the CRS's axes."""
        return crs_units(self.require_crs("unit conversion"))

    @staticmethod
    def concatenate(clouds: list[PointCloud]) -> PointCloud:
        """One cloud from several in the same CRS; attributes kept where every cloud has them."""
        if not clouds:
            raise CloudError("nothing to concatenate")
        crs = clouds[0].crs
        for cloud in clouds[1:]:
            if (cloud.crs is None) != (crs is None) or (crs is not None and not cloud.crs.equals(crs)):
                raise CloudError("clouds in different CRSs cannot be concatenated; reproject first")
        shared = set.intersection(*(set(c.attributes) for c in clouds))
        return PointCloud(
            np.concatenate([c.world_xyz for c in clouds]),
            crs,
            None,
            {name: np.concatenate([c.attributes[name] for c in clouds]) for name in sorted(shared)},
        )
