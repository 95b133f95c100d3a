"""A map version as the two ROS 2 messages a robot reads: nav_msgs/OccupancyGrid and sensor_msgs/PointCloud2.

The `map` frame: metres east, north and up from a local origin in the map's
CRS, `MapFrame`. The origin is the south-west corner of the map's grid
rounded down to a multiple of 10 km (in UTM: easting and northing both
multiples of 10 000, height 0), so x and y stay within tens of km: float32
points keep millimetres there, and RViz renders them without the jitter that
UTM's 10⁵–10⁶ m coordinates give it. A robot gets CRS coordinates back as
map-frame coordinates plus the origin (divided by the CRS's metres per unit
where it is not metric, e.g. US feet).

The grid is the traversability band with Nav2's costs: 0 free .. 100
blocked as round(100·(1 − traversability)), −1 where it is unknown (NaN);
row 0 is the south edge (ROS's grid grows from its origin at the lower-left
cell corner), so the north-up raster is flipped. The cloud is x, y, z (and
intensity when the cloud has it) as float32 in the same frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pyproj

from mapping.cloud import PointCloud, crs_units
from services.bus.codec import Raster
from services.map_versions import raster_bounds
from services.ros2.cdr import CdrWriter
from services.ros2.graph import RosType

# Jazzy's RIHS01 type hashes (REP-2011), as rosidl generates them; tests/test_ros2_maps.py checks them against
# rosbags' Jazzy typestore, whose hash of std_msgs/msg/String equals the one in rmw_zenoh's docs/design.md.
OCCUPANCY_GRID = RosType(
    "nav_msgs/msg/OccupancyGrid", "RIHS01_8d348150c12913a31ee0ec170fbf25089e4745d17035792a1ba94d6f0bc0cfc7"
)
POINT_CLOUD2 = RosType(
    "sensor_msgs/msg/PointCloud2", "RIHS01_9198cabf7da3796ae6fe19c4cb3bdd3525492988c70522628af5daa124bae2b5"
)

MAP_FRAME_ID = "map"
ORIGIN_STEP_M = 10_000.0
FLOAT32 = 7  # sensor_msgs/PointField.FLOAT32
UNKNOWN_COST, FREE_COST, BLOCKED_COST = -1, 0, 100


@dataclass(frozen=True)
class MapFrame:
    """The ROS `map` frame: metres east, north, up from `origin` (easting, northing, height in `crs`)."""

    crs: pyproj.CRS
    origin: tuple[float, float, float]
    horizontal_m: float  # metres per CRS unit
    vertical_m: float

    @classmethod
    def for_grid(cls, raster: Raster, step_m: float = ORIGIN_STEP_M) -> MapFrame:
        """The frame whose origin is `raster`'s south-west corner rounded down to a multiple of `step_m`."""
        units = crs_units(raster.crs)
        west, south, _, _ = raster_bounds(raster)
        step = units.horizontal(step_m)
        origin = (math.floor(west / step) * step, math.floor(south / step) * step, 0.0)
        return cls(raster.crs, origin, units.horizontal_m, units.vertical_m)

    def to_map(self, xyz: np.ndarray) -> np.ndarray:
        """N×3 coordinates in the CRS as float64 metres in this frame."""
        scale = np.array([self.horizontal_m, self.horizontal_m, self.vertical_m])
        return (np.asarray(xyz, dtype=np.float64) - np.array(self.origin)) * scale

    def check(self, crs: pyproj.CRS | None, what: str) -> None:
        if crs is None or not crs.equals(self.crs):
            name = "no CRS" if crs is None else crs.name
            raise ValueError(f"the {what} is in {name}, the ROS map frame in {self.crs.name}")


def occupancy(traversability: np.ndarray) -> np.ndarray:
    """Nav2's cost per cell of a traversability band (1 free .. 0 blocked, NaN unknown), as int8."""
    known = np.isfinite(traversability)
    free = np.clip(np.where(known, traversability, 0.0), 0.0, 1.0)
    cost = np.rint(BLOCKED_COST * (1.0 - free)).astype(np.int8)
    return np.where(known, cost, np.int8(UNKNOWN_COST)).astype(np.int8)


def occupancy_grid(raster: Raster, frame: MapFrame, stamp_ns: int) -> bytes:
    """The CDR bytes of a nav_msgs/msg/OccupancyGrid of `raster`'s traversability band in `frame`."""
    frame.check(raster.crs, "grid")
    west, width_px, row_rotation, north, column_rotation, neg_height_px = raster.geotransform
    if row_rotation or column_rotation or not math.isclose(width_px, -neg_height_px, rel_tol=1e-9):
        raise ValueError(
            f"an occupancy grid has square north-up cells; the raster's geotransform is {raster.geotransform}"
        )
    rows, columns = raster.shape
    south = north + rows * neg_height_px
    x, y, _ = frame.to_map(np.array([[west, south, 0.0]]))[0]
    cells = occupancy(raster.bands["traversability"])[::-1]  # row 0 south, as ROS's grid grows from its origin
    out = CdrWriter()
    _header(out, stamp_ns)
    _time(out, stamp_ns)  # info.map_load_time
    out.float32(width_px * frame.horizontal_m).uint32(columns).uint32(rows)
    for value in (x, y, 0.0, 0.0, 0.0, 0.0, 1.0):  # origin: position, then the identity quaternion x, y, z, w
        out.float64(value)
    return out.byte_sequence(cells.reshape(-1)).bytes()


def point_cloud2(cloud: PointCloud, frame: MapFrame, stamp_ns: int) -> bytes:
    """The CDR bytes of a sensor_msgs/msg/PointCloud2 of `cloud`: one row of x, y, z[, intensity] float32."""
    if len(cloud):
        frame.check(cloud.crs, "cloud")
    names = ["x", "y", "z"] + (["intensity"] if "intensity" in cloud.attributes else [])
    points = np.empty(len(cloud), dtype=np.dtype([(name, "<f4") for name in names]))
    xyz = frame.to_map(cloud.world_xyz)
    for axis, name in enumerate("xyz"):
        points[name] = xyz[:, axis]
    if "intensity" in names:
        points["intensity"] = cloud.attributes["intensity"]
    step = points.dtype.itemsize
    out = CdrWriter()
    _header(out, stamp_ns)
    out.uint32(1).uint32(len(points))  # height, width: an unordered cloud is one row
    out.sequence_length(len(names))
    for k, name in enumerate(names):
        out.string(name).uint32(4 * k).uint8(FLOAT32).uint32(1)
    out.boolean(False).uint32(step).uint32(step * len(points))  # is_bigendian, point_step, row_step
    out.byte_sequence(points.view(np.uint8))
    dense = bool(np.isfinite(xyz).all())
    return out.boolean(dense).bytes()


def _time(out: CdrWriter, stamp_ns: int) -> None:
    out.int32(stamp_ns // 1_000_000_000).uint32(stamp_ns % 1_000_000_000)


def _header(out: CdrWriter, stamp_ns: int) -> None:
    _time(out, stamp_ns)
    out.string(MAP_FRAME_ID)
