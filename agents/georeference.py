"""Direct georeferencing (the paper's §3.2): body-frame returns at their own times, through a pose trajectory, into a CRS.

- `samples_to_local_trajectory` / `local_window`: the bridge's pose samples
  as a trajectory in a local frame, through their WGS84 positions.
- `georeference`: returns through a local-from-body trajectory into the
  world's CRS (`mapping.integrate.integrate_points`, eq. 9 of the radar paper).
- `capture_chunk`: the agent's capture path, a simulated sensor along the
  TRUE trajectory, its returns post-filtered (the radar's, §3.4 of the radar
  paper) and georeferenced with the ESTIMATED one.
- `CloudChunk`: one georeferenced piece of a leaf's cloud.

Frames. The simulated world's local frame is its origin's UTM grid moved to
the origin (`agents.sim.world.World`: local = UTM − origin_utm), z up. Poses
enter it through their WGS84 position (`World.lonlatalt_to_local`, exact) and
their ENU/FLU attitude; the grid and the local ENU axes differ by the grid
convergence, zero on the zone's central meridian and below 0.3° within 3° of
it, which is neglected for the attitude.
"""

from __future__ import annotations

import bisect
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import pyproj

from agents.errors import AgentError
from agents.sensors import height_above_ground, post_filter_mask
from mapping.cloud import PointCloud
from mapping.integrate import integrate_points
from mapping.pose import Pose, Trajectory

if TYPE_CHECKING:
    from agents.radar.filters import RadarPostFilterConfig


def samples_to_local_trajectory(samples: Iterable, to_local: Callable[[np.ndarray], np.ndarray]) -> Trajectory:
    """Pose samples (anything with time_s, lon_deg, lat_deg, alt_amsl_m, quaternion_enu_flu) in a local frame.

    Positions go through their WGS84 coordinates (`to_local`: lon, lat, alt N×3
    → local N×3), so the local frame need not be the samples' ENU about home;
    repeated times keep the latest sample.
    """
    samples = list(samples)
    if not samples:
        raise AgentError("no pose samples to make a trajectory of")
    times = np.array([s.time_s for s in samples], dtype=np.float64)
    order = np.argsort(times, kind="stable")
    keep = np.append(times[order][1:] != times[order][:-1], True)
    idx = order[keep]
    lla = np.array([[samples[i].lon_deg, samples[i].lat_deg, samples[i].alt_amsl_m] for i in idx])
    q = np.array([samples[i].quaternion_enu_flu for i in idx])
    return Trajectory(times[idx], q, to_local(lla))


def _sample_time(sample) -> float:
    return sample.time_s


def local_window(samples, t0: float, t1: float, to_local) -> Trajectory | None:
    """The samples within [t0, t1] (and one either side) as a local trajectory; None with fewer than two."""
    # The stream grows all flight and is in time order: bisect it rather than copy every time per chunk.
    lo = max(bisect.bisect_left(samples, t0, key=_sample_time) - 1, 0)
    hi = bisect.bisect_right(samples, t1, key=_sample_time) + 1
    picked = samples[lo:hi]
    if len({s.time_s for s in picked}) < 2:
        return None
    return samples_to_local_trajectory(picked, to_local)


def georeference(
    points_body: np.ndarray,
    times: np.ndarray,
    trajectory: Trajectory,
    origin: np.ndarray,
    crs: pyproj.CRS,
    attributes: dict[str, np.ndarray] | None = None,
) -> PointCloud:
    """Body-frame returns (N×3, FLU) at their own times, through `trajectory` (local-from-body), into `crs`.

    The paper's direct georeferencing (§3.2) as `mapping.integrate.integrate_points`
    does it (eq. 9 of the radar paper, per point, at its timestamp). The local
    frame is `crs` moved by `origin` (world = local + origin), so the cloud
    holds float64 coordinates in `crs`.
    """
    local = integrate_points(points_body, times, Pose.identity(), trajectory)
    return PointCloud(local + np.asarray(origin, dtype=np.float64), crs, None, dict(attributes or {}))


def capture_chunk(
    world,
    sensor,
    truth: Trajectory,
    poses: Trajectory,
    t0: float,
    t1: float,
    rng: np.random.Generator,
    *,
    radar_filter: RadarPostFilterConfig | None = None,
) -> tuple[PointCloud, Any] | None:
    """Capture [t0, t1) along the `truth` and georeference every return with `poses`: the agent's capture path.

    The sensor (`agents.sensors.make_sensor`) raycasts `world` along the true
    trajectory; its body-frame returns are georeferenced at their own
    timestamps through the estimated `poses` (both local-from-body, the world's
    local frame), into the world's CRS (`georeference`). Returns outside the
    poses' span are dropped, and so are those the sensor's post-filter drops
    (`agents.sensors.post_filter_mask`: the radar paper's, `radar_filter`, its
    defaults unless given), with the height above ground the radar measures
    itself at each return's time (`agents.sensors.height_above_ground`: its
    near-nadir returns through the estimated attitude; the estimated pose's
    height above take-off, the local z, only when it has none). Returns (cloud, the sensor's SensorReturns for the kept
    points' source), or None when nothing came back or the window is too short
    for a sensor frame (under 50 ms of truth).
    """
    if min(t1, truth.end) - t0 < 0.05:
        return None
    returns = sensor.capture(world, truth, t0, min(t1, truth.end), rng)
    inside = (returns.times >= poses.start) & (returns.times <= poses.end)
    if returns.sensor == "radar" and inside.any():
        chosen = np.flatnonzero(inside)
        radar = _subset(returns, chosen)
        rotation, position = poses.at(radar.times)
        lever = np.asarray(sensor.config.mount.xyz_m, dtype=np.float64)
        offsets = np.einsum("nij,nj->ni", rotation, radar.points_body - lever)  # from the radar, local axes
        height = height_above_ground(offsets, radar.times, np.maximum(position[:, 2], 0.0))
        kept = post_filter_mask(sensor, radar, height, radar_filter)
        inside[chosen[~kept]] = False
    if not inside.any():
        return None
    body = returns.to_point_cloud()
    attributes = {name: values[inside] for name, values in body.attributes.items()}
    cloud = georeference(
        returns.points_body[inside],
        returns.times[inside],
        poses,
        world.origin_utm,
        world.crs,
        attributes,
    )
    return cloud, returns


def _subset(returns, idx: np.ndarray):
    """The returns at `idx`, every per-point field with them."""
    from agents.sim.world import SensorReturns

    intensity = None if returns.intensity is None else returns.intensity[idx]
    extra = {name: values[idx] for name, values in returns.extra.items()}
    return SensorReturns(returns.points_body[idx], returns.times[idx], intensity, returns.sensor, extra)


@dataclass(frozen=True, eq=False)
class CloudChunk:
    """One piece of a leaf's cloud: returns captured over [t0, t1) (vehicle clock, s), georeferenced.

    `cloud` is in `crs` (the mission's UTM zone) with "time" and "sensor"
    attributes (and "intensity"/"snr" where the sensor gives one). `poses` are
    the estimated poses it was georeferenced with, in the local frame
    (crs − `origin`): the autopilot's or the INS/GNSS filter's, as
    `pose_source` says; `truth` the true ones the sensor flew (simulation only).
    """

    leaf_id: str
    seq: int
    sensor: str
    t0: float
    t1: float
    cloud: PointCloud
    poses: Trajectory
    origin: np.ndarray
    crs: pyproj.CRS
    truth: Trajectory | None = None
    pose_source: str = "autopilot"

    def __len__(self) -> int:
        return len(self.cloud)
