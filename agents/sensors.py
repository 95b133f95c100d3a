"""The simulated sensors an agent captures with (`make_sensor`), and the simulated world they capture.

The world is under one leaf (`world_for_leaf`, `skyfuse fly`) or under a
whole mission (`world_for_region`, `skyfuse agent`): every agent of a mission
must capture the same world, or registration has nothing common to align.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal, get_args

import numpy as np
import pydantic
from pydantic import BaseModel

from agents.errors import AgentError
from mapping.geo import LonLatAlt
from services.common import describe
from tst.model import ScanMapSingleNode

if TYPE_CHECKING:
    import shapely

    from agents.radar.filters import RadarPostFilterConfig
    from tst.model import Node

SensorKind = Literal["lidar", "camera", "radar"]
SENSOR_KINDS: tuple[str, ...] = get_args(SensorKind)


def make_sensor(kind: str, config: BaseModel | dict | None = None):
    """The simulated sensor of `kind` (agents.sim): `capture(world, trajectory, t0, t1, rng) -> SensorReturns`."""
    if kind == "lidar":
        from agents.sim.lidar import LidarConfig as Config
        from agents.sim.lidar import LineScanLidar as Sensor
    elif kind == "camera":
        from agents.sim.camera import CameraConfig as Config
        from agents.sim.camera import PhotogrammetryCamera as Sensor
    elif kind == "radar":
        from agents.sim.radar import FmcwRadar as Sensor
        from agents.sim.radar import RadarSensorConfig as Config
    else:
        raise AgentError(f"unknown sensor {kind!r}; choose one of {', '.join(SENSOR_KINDS)}")
    if isinstance(config, dict):
        try:
            config = Config(**config)
        except pydantic.ValidationError as exc:
            raise AgentError(f"bad {kind} config: {describe(exc, first_only=True)}") from None
    return Sensor(config)


def post_filter_mask(sensor, returns, altitude_agl_m: np.ndarray, config: RadarPostFilterConfig | None = None):
    """Which returns a sensor's own post-filter keeps: for the radar, the radar paper's (§3.4), else all of them.

    The radar's returns are taken back to its own frame (TI axes, through the
    mount) and gated there by `agents.radar.filters.post_filter_mask`: 0.5 m
    minimum range, 1.5 × `altitude_agl_m` (one per return; `height_above_ground`
    estimates it) maximum, the 25° cone about the boresight, then DBSCAN on
    what the gates kept.
    """
    if returns.sensor != "radar":
        return np.ones(len(returns), dtype=bool)
    from agents.radar.detections import RadarDetections
    from agents.radar.filters import post_filter_mask as radar_post_filter_mask

    xyz = sensor.config.mount.pose().inverse().apply(returns.points_body)
    detections = RadarDetections(xyz, returns.extra["velocity"], returns.intensity, returns.extra["frame"])
    return radar_post_filter_mask(detections, altitude_agl_m, config)


NADIR_CONE_DEG = 10.0  # returns this close to straight down measure the height above ground
HEIGHT_WINDOW_S = 0.25  # about ±2 radar frames: the ground under the radar changes little in that time


def height_above_ground(
    offsets_local: np.ndarray,
    times: np.ndarray,
    fallback_m: float | np.ndarray,
    *,
    nadir_cone_deg: float = NADIR_CONE_DEG,
    window_s: float = HEIGHT_WINDOW_S,
) -> np.ndarray:
    """The radar's height above the ground at each return's time, from its own near-nadir returns (N,).

    The radar paper's post-filter needs "the distance x meters above the
    ground" the drone is estimated at; a real agent has its own returns, not
    the world. `offsets_local` are the returns relative to the radar in a
    z-up frame (N×3, the estimated attitude applied): a return within
    `nadir_cone_deg` of straight down measures the height by its depth (−z).
    Each return gets the median depth of those within `window_s` of its time;
    where there are none, the median of all of them; with none at all,
    `fallback_m` (a scalar or one value per return). The median lets a roof
    or a stray return not pull the ground in.
    """
    offsets = np.asarray(offsets_local, dtype=np.float64).reshape(-1, 3)
    times = np.asarray(times, dtype=np.float64)
    height = np.array(np.broadcast_to(np.asarray(fallback_m, dtype=np.float64), times.shape))
    depth = -offsets[:, 2]
    nadir = depth >= np.linalg.norm(offsets, axis=1) * np.cos(np.radians(nadir_cone_deg))
    nadir &= depth > 0
    if not nadir.any():
        return height
    height[:] = np.median(depth[nadir])
    nadir_times, nadir_depth = times[nadir], depth[nadir]
    for t in np.unique(times):  # one time per radar frame: a few dozen per chunk
        close = np.abs(nadir_times - t) <= window_s
        if close.any():
            height[times == t] = np.median(nadir_depth[close])
    return height


def world_for_leaf(leaf: ScanMapSingleNode, home: LonLatAlt, *, seed: int = 0, margin_m: float = 80.0):
    """A simulated world (agents.sim.World.generate) under a leaf: its path and home, plus `margin_m` of swath.

    The origin is the south-west corner in the home's UTM zone, at the home's
    altitude (so the vehicle takes off from about the world's ground).
    """
    from mapping.geo import utm_crs_for_bounds

    lon0, lat0, alt0 = (float(v) for v in home)
    crs = utm_crs_for_bounds(lon0, lat0, lon0, lat0)
    lon = np.array([w.lon for w in leaf.params.path] + [lon0])
    lat = np.array([w.lat for w in leaf.params.path] + [lat0])
    return _world_around(lon, lat, crs, alt0, seed, margin_m)


def _world_around(lon: np.ndarray, lat: np.ndarray, crs, ground_alt_m: float, seed: int, margin_m: float):
    """World.generate over the points' bounds in `crs` plus `margin_m` (at least 240 × 160 m), its SW corner the
    origin, its ground at `ground_alt_m`; georeferenced in `crs` even when the corner falls in the next zone."""
    from agents.sim.world import World
    from mapping.geo import geodetic2utm, utm2lonlat

    x, y, _ = geodetic2utm(lon, lat, np.zeros_like(lon), crs)
    x0, y0 = float(np.min(x)) - margin_m, float(np.min(y)) - margin_m
    size = (max(float(np.max(x)) + margin_m - x0, 240.0), max(float(np.max(y)) + margin_m - y0, 160.0))
    corner_lon, corner_lat = utm2lonlat(x0, y0, crs)
    world = World.generate(seed, size, (float(corner_lon), float(corner_lat)), origin_alt_m=float(ground_alt_m))
    if world.crs == crs:
        return world
    return World(world.site, world.origin_lonlat_alt, world.reflectors, world.reflectivity, crs=crs)


def mission_region(plan: Node) -> shapely.Geometry:
    """The lon/lat region a plan covers: its root's `region` when it has one, else the union of its scan leaves'.

    A delegated plan's root is the scan's expansion (a `conc` of the parts,
    no region of its own); the parts together are the scanned region.
    """
    import shapely

    region = getattr(plan.params, "region", None)
    if region is not None:
        return region.to_shapely()
    parts = [n.params.region.to_shapely() for _, n in plan.walk() if n.kind == "scan-map-single"]
    if not parts:
        raise AgentError(f"plan {plan.label} has no region and no scan-map-single leaf")
    return shapely.union_all(parts)


def world_for_region(region: shapely.Geometry, ground_alt_m: float, *, seed: int = 0, margin_m: float = 80.0):
    """The simulated world (agents.sim.World.generate) under a lon/lat `region` plus `margin_m` of swath.

    It depends on the region, the seed and the ground's altitude only (not on
    any agent's home), so every agent of a mission builds the same one: give a
    mission's vehicles one home altitude, since the world's ground is there
    (`ground_alt_m`, metres AMSL, the vehicle's home altitude). The origin is
    the south-west corner; the CRS is the region's UTM zone, the one the plan
    was made in (`mapping.geo.utm_crs_for_bounds` of its bounds).
    """
    from mapping.geo import utm_crs_for_bounds

    lon_min, lat_min, lon_max, lat_max = (float(v) for v in region.bounds)
    crs = utm_crs_for_bounds(lon_min, lat_min, lon_max, lat_max)
    lon, lat = np.array([lon_min, lon_max, lon_min, lon_max]), np.array([lat_min, lat_min, lat_max, lat_max])
    return _world_around(lon, lat, crs, ground_alt_m, seed, margin_m)
