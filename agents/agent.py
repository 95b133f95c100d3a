"""An agent: a profile, a delegation module that bids, and an executor that flies `scan-map-single` leaves.

The collaborative reconstruction paper's agents (§3.1, Fig. 3) each run a
delegation module beside the platform's executor. Here:

- **Delegation.** `Agent.bid` / `Agent.accept` are the agent's
  `delegation.module.DelegationModule` (issue 2's cost model: a quick Can-do
  with an estimated completion time, then the exact coverage path).
- **Execution** (`Agent.fly`): a `scan-map-single` leaf's `params.path` (the
  winning bid's coverage waypoints, WGS84 with altitude above take-off), then
  its way home's bends `params.homing`, is flown through the MAVLink bridge
  (`agents.mavlink.bridge.MavlinkBridge`: upload, arm, take off, start, progress
  from MISSION_ITEM_REACHED; abort → RTL). From the first waypoint to the
  path's last (not on the way home), the sensor captures the world along the
  SITL's *true* trajectory (the bridge's `truth_poses()`, simulation only), and every return
  is georeferenced with the *estimated* pose interpolated at its own timestamp
  (`mapping.integrate`, the paper's direct georeferencing, §3.2). A vehicle
  whose estimate is biased therefore yields a cloud offset by that bias:
  exactly what registration removes later.
- **Pose source** (`AgentConfig.pose_source`). "autopilot" georeferences with
  the autopilot's estimate (GLOBAL_POSITION_INT + ATTITUDE_QUATERNION). "ins"
  runs the agent's own INS/GNSS filter (`agents.estimation`, the paper's 50 Hz
  predict / 20 Hz update) on the vehicle's raw HIGHRES_IMU and GPS_RAW_INT,
  recorded from the bridge's link during the flight: the pose for
  georeferencing when the autopilot provides none (see `InsPoses`).
- **Output.** `CloudChunk`s: a `mapping.cloud.PointCloud` in the mission's
  UTM CRS (the world's) with per-point time and sensor attributes, the
  estimated poses used (and, in simulation, the true ones), and the leaf id.

Frames. The simulated world's local frame is its origin's UTM grid moved to
the origin (`agents.sim.world.World`: local = UTM − origin_utm), z up. Poses
enter it through their WGS84 position (`World.lonlatalt_to_local`, exact) and
their ENU/FLU attitude; the grid and the local ENU axes differ by the grid
convergence, zero on the zone's central meridian and below 0.3° within 3° of
it, which is neglected for the attitude.

Time. Every timestamp is the vehicle's clock: MAVLink time_boot_ms / 1000,
which on `skyfuse sitl --speedup K` is simulated seconds (PoseSample.time_s).
Point times in the clouds are on that clock too.
"""

from __future__ import annotations

import bisect
import json
import logging
import queue
import threading
import time
import weakref
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, get_args

import numpy as np
import pydantic
import pyproj
from pydantic import BaseModel, ConfigDict, Field

from agents.estimation import EstimationError, InsGnssConfig, InsGnssStream
from agents.platforms import euler_from_quat_ned
from delegation.messages import Bid, CallForProposals, DelegateReply, DelegateRequest
from delegation.module import DelegationModule
from delegation.profiles import AgentProfile
from mapping.cloud import PointCloud
from mapping.integrate import integrate_points
from mapping.pose import Pose, Trajectory, quat_enu_flu_to_ned_frd
from tst.model import ScanMapSingleNode, node_from_dict

log = logging.getLogger(__name__)

SensorKind = Literal["lidar", "camera", "radar"]
SENSOR_KINDS: tuple[str, ...] = get_args(SensorKind)


class AgentError(ValueError):
    """Something the agent cannot do as asked: no world to capture in, a flight that failed, a bad sensor."""


class LeafError(AgentError):
    """A leaf the agent cannot fly: not a scan-map-single, no path, bad JSON."""


# ---------------------------------------------------------------------------
# Leaves


def load_leaf(source: str | Path | dict | Any, *, ref: str | None = None) -> ScanMapSingleNode:
    """The `scan-map-single` leaf in `source`: a JSON file, its text, a dict, or a parsed node.

    `source` may be the leaf itself or a plan tree holding leaves (what
    `skyfuse plan` writes as plan.json); in a tree, `ref` (the leaf's id, the
    first 8 hex of it, its name, or the agent it is allocated to) picks one, and
    without it the tree must hold exactly one leaf. A malformed leaf raises
    `LeafError` naming the problem.
    """
    data = _leaf_data(source)
    try:
        node = data if hasattr(data, "kind") and hasattr(data, "walk") else node_from_dict(data)
    except pydantic.ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"] if p != "root") or "the node"
        raise LeafError(f"not a valid TST node: {where}: {first['msg']}") from None
    leaves = [n for _, n in node.walk() if n.kind == "scan-map-single"]
    if ref is not None:
        chosen = [n for n in leaves if ref in (str(n.id), n.id.hex[:8], n.name, n.agent)]
        if not chosen:
            raise LeafError(f"no scan-map-single leaf matches {ref!r}; the tree holds: {_listing(leaves) or 'none'}")
        leaves = chosen[:1]
    if not leaves:
        raise LeafError(f"the node is a {node.kind!r}, not a scan-map-single leaf, and holds none")
    if len(leaves) > 1:
        raise LeafError(
            f"the tree holds {len(leaves)} scan-map-single leaves ({_listing(leaves)}); pick one by id or agent"
        )
    leaf = leaves[0]
    if len(leaf.params.path) < 1:
        raise LeafError(f"leaf {leaf.label} has an empty path: plan it (delegation accept) before flying it")
    return leaf


def _listing(leaves) -> str:
    return ", ".join(f"{n.id.hex[:8]} ({n.agent or 'unallocated'})" for n in leaves)


def _leaf_data(source) -> Any:
    if isinstance(source, Path) or (isinstance(source, str) and not source.lstrip().startswith("{")):
        path = Path(source)
        try:
            text = path.read_text()
        except OSError as exc:
            raise LeafError(f"cannot read leaf file {path}: {exc.strerror or exc}") from None
        return _json(text, str(path))
    if isinstance(source, str):
        return _json(source, "leaf text")
    return source


def _json(text: str, where: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise LeafError(f"{where} is not valid JSON: {exc.msg} at line {exc.lineno}, column {exc.colno}") from None


# ---------------------------------------------------------------------------
# Poses and georeferencing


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
            first = exc.errors()[0]
            raise AgentError(f"bad {kind} config: {'.'.join(map(str, first['loc']))}: {first['msg']}") from None
    return Sensor(config)


def world_for_leaf(
    leaf: ScanMapSingleNode,
    home_lonlat_alt: tuple[float, float, float],
    *,
    seed: int = 0,
    margin_m: float = 80.0,
):
    """A simulated world (agents.sim.World.generate) under a leaf: its path and home, plus `margin_m` of swath.

    The origin is the south-west corner in the home's UTM zone, at the home's
    altitude (so the vehicle takes off from about the world's ground).
    """
    from agents.sim.world import World
    from mapping.geo import geodetic2utm, utm2lonlat, utm_crs_for_bounds

    lon0, lat0, alt0 = (float(v) for v in home_lonlat_alt)
    crs = utm_crs_for_bounds(lon0, lat0, lon0, lat0)
    lon = np.array([w.lon for w in leaf.params.path] + [lon0])
    lat = np.array([w.lat for w in leaf.params.path] + [lat0])
    x, y, _ = geodetic2utm(lon, lat, np.zeros_like(lon), crs)
    x0, y0 = float(np.min(x)) - margin_m, float(np.min(y)) - margin_m
    size = (
        max(float(np.max(x)) + margin_m - x0, 240.0),
        max(float(np.max(y)) + margin_m - y0, 160.0),
    )
    corner_lon, corner_lat = utm2lonlat(x0, y0, crs)
    return World.generate(seed, size, (float(corner_lon), float(corner_lat)), origin_alt_m=alt0)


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


# ---------------------------------------------------------------------------
# The agent


class AgentConfig(BaseModel):
    """How an agent flies and captures a leaf."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    sensor: SensorKind = Field("lidar", description="Which simulated sensor captures: lidar, camera or radar.")
    sensor_config: dict[str, Any] | None = Field(
        None,
        description="The sensor's config fields (agents.sim LidarConfig, CameraConfig or RadarSensorConfig).",
    )
    chunk_s: float = Field(2.0, gt=0, le=60, description="Vehicle seconds of capture per cloud chunk.")
    seed: int = Field(0, description="Seed of the sensor noise.")
    flight_timeout_s: float = Field(600.0, gt=0, description="Wall seconds the whole flight may take.")
    speed_mps: float | None = Field(None, gt=0, description="Mission speed; default the leaf's speed_mps.")
    capture_during_transit: bool = Field(
        False,
        description="Also capture before the first waypoint is reached (take-off and transit).",
    )
    pose_source: Literal["autopilot", "ins"] = Field(
        "autopilot",
        description="Georeference with the autopilot's estimate, or with the agent's own INS/GNSS filter run on "
        "the vehicle's HIGHRES_IMU and GPS_RAW_INT (agents.estimation).",
    )
    ins: InsGnssConfig = Field(
        default_factory=lambda: InsGnssConfig(imu_samples="interval"),
        description="The INS/GNSS filter's noise model (pose_source='ins'). The default reads HIGHRES_IMU as "
        "skyfuse sitl writes it (each sample the mean over the physics step ending at it: imu_samples="
        "'interval'); for a PX4 vehicle's filtered samples use imu_samples='instant'.",
    )
    ins_align_s: float = Field(
        1.0,
        gt=0,
        le=30,
        description="Vehicle seconds of IMU data, at rest before take-off, for the static alignment (pose_source='ins').",
    )
    raw_wait_s: float = Field(
        5.0,
        gt=0,
        description="Wall seconds to wait for HIGHRES_IMU and GPS_RAW_INT (and the alignment data) before failing.",
    )


class Agent:
    """One UAV: its profile, its delegation module (bids, accepts), and the leaf executor (`fly`)."""

    def __init__(
        self,
        profile: AgentProfile,
        *,
        config: AgentConfig | None = None,
        world=None,
        delegation: DelegationModule | None = None,
    ):
        self.profile = profile
        self.config = config or AgentConfig()
        self.world = world
        self.delegation = delegation or DelegationModule(profile)

    @property
    def id(self) -> str:
        return self.profile.id

    def bid(self, cfp: CallForProposals) -> Bid:
        """The delegation module's bid: estimated completion time by issue 2's cost model, or why not."""
        return self.delegation.bid(cfp)

    def accept(self, request: DelegateRequest) -> DelegateReply:
        """Delegate(A1, self, Task, Context): plan the leaf's coverage path and take it if Can-do holds."""
        return self.delegation.accept(request)

    # --- the executor ------------------------------------------------------

    def fly(
        self,
        leaf,
        bridge,
        *,
        on_progress: Callable[[FlightProgress], None] | None = None,
    ) -> LeafFlight:
        """Fly `leaf` (anything `load_leaf` takes) through `bridge` and capture it: iterate for `CloudChunk`s.

        The leaf is validated here, before anything is sent: a malformed leaf, or
        one allocated to another agent, raises `LeafError`.
        """
        leaf = load_leaf(leaf)
        if leaf.agent is not None and leaf.agent != self.id:
            raise LeafError(f"leaf {leaf.label} is allocated to {leaf.agent!r}, not to this agent ({self.id!r})")
        if self.world is None:
            raise AgentError("the agent has no world to capture in: give Agent(world=...) (agents.sim.World)")
        sensor = make_sensor(self.config.sensor, self.config.sensor_config)
        return LeafFlight(self, leaf, bridge, sensor, on_progress)


@dataclass(frozen=True)
class FlightProgress:
    """Where a flight stands: mission items reached of the total, points and chunks captured, vehicle time (s)."""

    items_reached: int
    items_total: int
    points: int
    chunks: int
    vehicle_time_s: float | None
    state: str  # "flying", "capturing", "homing" (the way home's bends, not captured), "done", "aborted"


def capture_chunk(
    world, sensor, truth: Trajectory, poses: Trajectory, t0: float, t1: float, rng: np.random.Generator
) -> tuple[PointCloud, Any] | None:
    """Capture [t0, t1) along the `truth` and georeference every return with `poses`: the agent's capture path.

    The sensor (`make_sensor`) raycasts `world` along the true trajectory; its
    body-frame returns are georeferenced at their own timestamps through the
    estimated `poses` (both local-from-body, the world's local frame), into
    the world's CRS (`georeference`). Returns outside the poses' span are
    dropped. Returns (cloud, the sensor's SensorReturns for the kept points'
    source), or None when nothing came back or the window is too short for a
    sensor frame (under 50 ms of truth).
    """
    if min(t1, truth.end) - t0 < 0.05:
        return None
    returns = sensor.capture(world, truth, t0, min(t1, truth.end), rng)
    inside = (returns.times >= poses.start) & (returns.times <= poses.end)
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


_HIGHRES_MAG_BITS = 0x1C0  # HIGHRES_IMU fields_updated: xmag, ymag, zmag (bits 6–8)

# MAV_CMD_SET_MESSAGE_INTERVAL (511) and the raw streams' message ids. Interval 0 asks for a stream at its default
# rate (pose_source="ins" reads them); −1 stops it: an onboard-pose agent does not read them, and at a high
# --speedup they are most of the link's traffic.
_SET_MESSAGE_INTERVAL = 511
_RAW_STREAMS = {"HIGHRES_IMU": 105, "GPS_RAW_INT": 24}


class InsPoses:
    """The agent's own INS/GNSS poses: the vehicle's raw IMU and GNSS, recorded from the link, filtered as they come.

    - **In.** HIGHRES_IMU (xgyro/ygyro/zgyro rad/s, xacc/yacc/zacc m/s², body
      FRD, time_usec) and GPS_RAW_INT (lat/lon degE7, alt mm AMSL, h_acc/v_acc
      mm as the fix's σ when given, time_usec; fixes below 3D are skipped) are
      taken from `bridge.link.subscribe` on the link's reader thread, which only
      appends them; the fixes become local NED metres about the bridge's home
      (`mapping.geo.geodetic2enu`, batched) on the caller's thread.
    - **Streams.** Both are asked for at the vehicle's default rate
      (MAV_CMD_SET_MESSAGE_INTERVAL with interval 0), so a stream that an
      earlier autopilot-pose flight stopped comes back; on the skyfuse SITL that
      is 50 Hz and 20 Hz. A vehicle that sends neither within `raw_wait_s`
      fails with an AgentError naming what is missing.
    - **Alignment** (`align`, before take-off): `agents.estimation.align_static`
      over `ins_align_s` of IMU data with the vehicle at rest (roll, pitch and
      gyro bias from the IMU, position from the fixes). Heading is not
      observable from a static IMU without a magnetometer; it is taken from the
      autopilot's attitude at that moment (its ATTITUDE_QUATERNION yaw: on the
      SITL the true heading plus the vehicle's ~0.01 rad attitude bias, within
      the filter's `initial_yaw_sigma_rad`), not from GNSS course, which needs
      the vehicle to move.
    - **Filter** (`update`): `agents.estimation.InsGnssStream`, 50 Hz predict,
      20 Hz update, holding back 0.2 s of vehicle time so a fix is applied in
      order with the IMU samples around it.
    - **Magnetometer.** HIGHRES_IMU's xmag/ymag/zmag (gauss, FRD) go to the
      filter with their IMU sample when its `fields_updated` marks all three
      valid (bits 6–8; the skyfuse SITL sets 0x1FFF, a noise-free
      Rᵀ·(0.16, 0.01, 0.48) of its true attitude); the filter fuses them as a
      heading measurement at `ins.mag_rate_hz` (`InsGnssConfig.mag_fusion`),
      which holds the heading on straight legs where GNSS alone cannot.
    - **Time.** time_usec / 1e6 must be the vehicle's boot clock, the clock of
      the poses' time_boot_ms (simulated seconds on `skyfuse sitl`); a vehicle
      stamping UNIX time is refused.

    The GNSS bias is common to the fixes and the autopilot's estimate (one
    receiver), and not observable: a biased vehicle's INS cloud is offset by
    the bias, as its autopilot cloud is.
    """

    MESSAGES = tuple(_RAW_STREAMS)

    def __init__(self, bridge, config: AgentConfig, to_local: Callable[[np.ndarray], np.ndarray]):
        self.bridge, self.config, self.to_local = bridge, config, to_local
        self.stream = InsGnssStream(config.ins, hold_back_s=0.2)
        self.home = None
        self._imu_in: list = []
        self._gnss_in: list = []
        self._seen: set[str] = set()
        self._unsubscribe = bridge.link.subscribe(self._on_message, self.MESSAGES)

    def _on_message(self, msg) -> None:  # the link's reader thread: append only (list.append is atomic)
        kind = msg.get_type()
        self._seen.add(kind)
        if kind == "HIGHRES_IMU":
            updated = getattr(msg, "fields_updated", 0)
            mag = (msg.xmag, msg.ymag, msg.zmag) if updated & _HIGHRES_MAG_BITS == _HIGHRES_MAG_BITS else None
            self._imu_in.append(
                (msg.time_usec * 1e-6, (msg.xgyro, msg.ygyro, msg.zgyro), (msg.xacc, msg.yacc, msg.zacc), mag)
            )
        elif kind == "GPS_RAW_INT" and msg.fix_type >= 3:
            h_acc, v_acc = getattr(msg, "h_acc", 0), getattr(msg, "v_acc", 0)
            sigma = (h_acc / 1000.0, h_acc / 1000.0, v_acc / 1000.0) if h_acc > 0 and v_acc > 0 else None
            self._gnss_in.append((msg.time_usec * 1e-6, msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3, sigma))

    def close(self) -> None:
        self._unsubscribe()

    def request_streams(self) -> None:
        _set_raw_streams(self.bridge, 0.0)  # the vehicle may send them anyway; missing ones fail in align()

    def _drain(self) -> None:
        """Hand what the reader thread recorded to the filter's buffers (fixes as NED about home)."""
        from mapping.geo import LonLatAlt, geodetic2enu

        imu, self._imu_in = self._imu_in, []
        gnss, self._gnss_in = self._gnss_in, []
        for t, gyro, accel, mag in imu:
            self.stream.add_imu(t, gyro, accel, mag)
        if gnss and self.home is not None:
            lat, lon, alt = (np.array([g[i] for g in gnss]) for i in (1, 2, 3))
            e, n, u = geodetic2enu(lon, lat, alt, LonLatAlt(self.home.lon_deg, self.home.lat_deg, self.home.alt_amsl_m))
            for g, ned in zip(gnss, np.column_stack([n, e, -u])):
                self.stream.add_gnss(g[0], ned, g[4])

    def align(self) -> None:
        """Wait (wall `raw_wait_s`) for the raw streams and `ins_align_s` of them, then align on the ground."""
        c, bridge = self.config, self.bridge
        try:
            pose = bridge.wait_position(c.raw_wait_s)
        except Exception as exc:  # noqa: BLE001  BridgeError: no position, so no home either
            raise AgentError(f"pose_source='ins': {exc}") from None
        self.home = bridge.home
        if self.home is None:
            raise AgentError("pose_source='ins': the vehicle's home (the NED origin of its GNSS fixes) is unknown")
        speed = float(np.linalg.norm(pose.velocity_enu_mps))
        if speed > 0.5:
            raise AgentError(
                f"pose_source='ins' aligns the INS at rest before take-off, but the vehicle moves at {speed:.1f} m/s"
            )
        if pose.attitude_source == "none":
            raise AgentError("pose_source='ins' takes the initial heading from the autopilot, which sends no attitude")
        deadline = time.monotonic() + c.raw_wait_s
        while True:
            self._drain()
            missing = [m for m in self.MESSAGES if m not in self._seen]
            enough = self.stream.buffered_span_s() >= c.ins_align_s and self.stream.fixes_received > 0
            if not missing and enough:
                break
            if time.monotonic() > deadline:
                if missing:
                    raise AgentError(
                        f"pose_source='ins' needs the vehicle's raw {' and '.join(self.MESSAGES)}; "
                        f"no {' or '.join(missing)} arrived within {c.raw_wait_s:g} s"
                    )
                raise AgentError(
                    f"pose_source='ins': only {self.stream.buffered_span_s():.2f} s of IMU data and "
                    f"{self.stream.fixes_received} GNSS fixes within {c.raw_wait_s:g} s; "
                    f"the alignment needs {c.ins_align_s:g} s"
                )
            time.sleep(0.01)
        first = min(s[0] for s in self.stream._imu)
        if abs(first - pose.time_s) > 60.0:
            raise AgentError(
                f"HIGHRES_IMU time_usec ({first:.1f} s) is not on the vehicle's boot clock "
                f"(time_boot_ms {pose.time_s:.1f} s): the INS poses could not be matched to the returns"
            )
        _, _, yaw = euler_from_quat_ned(quat_enu_flu_to_ned_frd(np.asarray(pose.quaternion_enu_flu)))
        try:
            self.stream.align(yaw, duration_s=c.ins_align_s)
        except EstimationError as exc:
            raise AgentError(f"the INS alignment failed: {exc}") from None

    def update(self) -> int:
        """Filter what has arrived; the number of IMU samples used."""
        self._drain()
        try:
            return self.stream.process()
        except EstimationError as exc:
            raise AgentError(f"the INS/GNSS filter stopped: {exc}") from None

    @property
    def first_time(self) -> float:
        t = self.stream.first_time
        return np.inf if t is None else float(t)

    @property
    def latest_time(self) -> float | None:
        return self.stream.latest_time

    def window(self, t0: float, t1: float) -> Trajectory | None:
        """The filter's poses over [t0, t1] (one either side) in the world's local frame, via WGS84."""
        from mapping.geo import LonLatAlt, enu2geodetic

        traj = self.stream.trajectory(t0, t1)
        if traj is None:
            return None
        e, n, u = traj.translations.T
        lon, lat, h = enu2geodetic(e, n, u, LonLatAlt(self.home.lon_deg, self.home.lat_deg, self.home.alt_amsl_m))
        return Trajectory(traj.times, traj.rotations_wxyz, self.to_local(np.column_stack([lon, lat, h])))


class LeafFlight:
    """One leaf being flown: iterate it for `CloudChunk`s; `report` is the bridge's FlightReport when done.

    The bridge flies the mission on a worker thread (`MavlinkBridge.fly_waypoints`:
    upload, arm, take off, start, MISSION_ITEM_REACHED), while the iterating
    thread turns the pose streams into chunks: every `chunk_s` of vehicle time
    that the truth and the estimate both cover, the sensor captures along the
    truth and the returns are georeferenced with the estimate (the autopilot's,
    or with pose_source="ins" the agent's INS/GNSS filter, `InsPoses`, aligned
    before the worker starts). Leaving the iteration early (break, `close()`,
    an exception, the generator collected) sets the bridge's `cancel` event:
    fly_waypoints aborts (RTL or land) and returns, and the worker thread is
    joined before the iteration ends, so nothing is left running.
    """

    def __init__(self, agent: Agent, leaf: ScanMapSingleNode, bridge, sensor, on_progress):
        self.agent, self.leaf, self.bridge, self.sensor = agent, leaf, bridge, sensor
        self.on_progress = on_progress
        self.report = None
        self.error: BaseException | None = None
        self.points = 0
        self.chunks = 0
        self.ins: InsPoses | None = None
        self._events: queue.Queue = queue.Queue()
        self._done = threading.Event()
        self._cancel = threading.Event()
        self._worker: threading.Thread | None = None
        self._started = False
        self._gen: weakref.ref | None = None

    # The flight, on the worker thread: the bridge's own procedure, its progress forwarded.
    def _fly(self) -> None:
        c = self.agent.config
        try:
            self.report = self.bridge.fly_waypoints(
                list(self.leaf.params.path),
                speed_mps=c.speed_mps or self.leaf.params.speed_mps,
                homing=list(self.leaf.params.homing),  # flown after the path, under the mission: not captured
                on_progress=lambda item, report: self._events.put(
                    (item, len(report.mission), report.mission.waypoint_seqs[-1])
                ),
                timeout_s=c.flight_timeout_s,
                cancel=self._cancel,  # set when the iteration is left early: the bridge aborts (RTL or land)
            )
        except BaseException as exc:  # noqa: BLE001  handed to the iterating thread, which raises it
            self.error = exc
        finally:
            self._done.set()

    def __iter__(self) -> Iterator[CloudChunk]:
        if self._started:
            raise AgentError("a LeafFlight can be iterated once")
        self._started = True
        gen = self._iterate()
        self._gen = weakref.ref(gen)  # weak: a `break` still drops (and so closes) the generator at once
        return gen

    def __enter__(self) -> LeafFlight:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _iterate(self) -> Iterator[CloudChunk]:
        bridge, world, c = self.bridge, self.agent.world, self.agent.config
        truth = bridge.truth_poses()
        if truth is None:
            raise AgentError("the vehicle sends no simulator truth (SIM_STATE): the simulated sensors need it")
        estimate = bridge.poses()
        to_local = world.lonlatalt_to_local
        try:
            if c.pose_source == "ins":
                self.ins = InsPoses(bridge, c, to_local)
                self.ins.request_streams()
                self.ins.align()  # on the ground, before the worker arms and takes off
            else:
                _set_raw_streams(bridge, -1.0)  # best effort: an autopilot that refuses keeps sending; nothing breaks
        except BaseException:
            if self.ins is not None:
                self.ins.close()
            truth.close()
            estimate.close()
            raise
        yield from self._run(truth, estimate, to_local)

    def _latest_pose_time(self, estimate) -> float | None:
        return self.ins.latest_time if self.ins is not None else _latest_time(estimate)

    def _first_pose_time(self, estimate) -> float:
        return self.ins.first_time if self.ins is not None else _first_time(estimate)

    def _run(self, truth, estimate, to_local) -> Iterator[CloudChunk]:
        bridge, c = self.bridge, self.agent.config
        rng = np.random.default_rng(c.seed)
        self._worker = threading.Thread(target=self._fly, name=f"fly-{self.leaf.id.hex[:8]}", daemon=True)
        # The link's reader thread hands out mission progress and poses in the order they came, the worker's
        # events may lag both: this inbox tells when the survey has ended before the worker's event says at what
        # time, so no chunk runs on into the way home meanwhile.
        progress = bridge.link.inbox(["MISSION_ITEM_REACHED", "MISSION_CURRENT"])
        self._worker.start()
        reached, total, survey_end = 0, None, None
        capture_from = None if not c.capture_during_transit else -np.inf
        capture_to = None  # the last survey waypoint's time, once reached (the way home's bends come after it)
        survey_over = False  # the vehicle has gone past the survey's last waypoint (capture_to may not be known yet)
        t0 = None
        finished = False
        try:
            while True:
                finished = self._done.is_set()  # read first: everything before it is in the streams
                if self.ins is not None:
                    self.ins.update()
                times = (_latest_time(truth), self._latest_pose_time(estimate))  # before the progress, as it came
                while (msg := progress.get(0.0)) is not None:
                    survey_over = survey_over or (survey_end is not None and _past(msg, survey_end))
                while not self._events.empty():
                    item, total, survey_end = self._events.get()
                    reached += 1
                    if capture_from is None and item.kind == "waypoint" and item.time_s is not None:
                        capture_from = item.time_s  # the survey starts at the first waypoint
                    if item.seq == survey_end:
                        capture_to = item.time_s
                    self._progress(reached, total, estimate, _flight_state(capture_from, capture_to))
                latest = None if None in times else min(times)
                if survey_over and capture_to is None:
                    latest = None  # hold until the worker's event gives the survey's end time
                if capture_from is not None and latest is not None:
                    if t0 is None:
                        t0 = max(capture_from, _first_time(truth), self._first_pose_time(estimate))
                    end = latest if capture_to is None else min(latest, capture_to)
                    while t0 is not None and t0 + c.chunk_s <= end:
                        chunk = self._chunk(t0, t0 + c.chunk_s, truth, estimate, to_local, rng)
                        t0 += c.chunk_s
                        if chunk is not None:
                            yield chunk
                            self._progress(reached, total, estimate, _flight_state(capture_from, capture_to))
                if finished:
                    break
                time.sleep(0.02)
            if self.error is not None:
                raise AgentError(f"the flight failed: {self.error}") from self.error
            if self.ins is not None:
                self.ins.stream.hold_back_s = 0.0  # the flight is over: filter everything that came
                self.ins.update()
            end = capture_to if capture_to is not None else self._latest_pose_time(estimate)
            if t0 is not None and end is not None and end - t0 > 1e-6:
                chunk = self._chunk(t0, end, truth, estimate, to_local, rng)
                if chunk is not None:
                    yield chunk
            state = "aborted" if self.report is not None and self.report.aborted else "done"
            self._progress(reached, total, estimate, state)
        finally:
            progress.close()
            if not self._done.is_set():  # left early: the bridge's fly_waypoints aborts (RTL or land) and returns
                self._cancel.set()
                self._worker.join(_CANCEL_JOIN_S)
                if self._worker.is_alive():  # stuck in a set-up step: command the abort from here
                    log.warning("the flight did not stop within %.0f s of its cancel; aborting", _CANCEL_JOIN_S)
                    try:
                        bridge.abort()
                    except Exception as exc:  # noqa: BLE001  the link may be gone; the vehicle's failsafe takes over
                        log.warning("abort after leaving the flight early failed: %s", exc)
            if self.ins is not None:
                self.ins.close()
            truth.close()
            estimate.close()

    def _progress(self, reached, total, estimate, state) -> None:
        if self.on_progress is not None:
            self.on_progress(
                FlightProgress(
                    reached,
                    total or len(self.leaf.params.path),
                    self.points,
                    self.chunks,
                    _latest_time(estimate),
                    state,
                )
            )

    def _chunk(self, t0, t1, truth, estimate, to_local, rng) -> CloudChunk | None:
        """Capture [t0, t1) along the truth; georeference with the estimate; None when nothing came back."""
        margin = 1.0  # s of poses either side, so every return's time is bracketed
        true_traj = _window(truth.samples, t0 - margin, t1 + margin, to_local)
        if self.ins is not None:
            est_traj = self.ins.window(t0 - margin, t1 + margin)
        else:
            est_traj = _window(estimate.samples, t0 - margin, t1 + margin, to_local)
        if true_traj is None or est_traj is None:
            return None
        world = self.agent.world
        captured = capture_chunk(world, self.sensor, true_traj, est_traj, t0, t1, rng)
        if captured is None:
            return None
        cloud, returns = captured
        self.points += len(cloud)
        self.chunks += 1
        return CloudChunk(
            str(self.leaf.id),
            self.chunks - 1,
            returns.sensor,
            float(t0),
            float(t1),
            cloud,
            est_traj,
            np.array(world.origin_utm),
            world.crs,
            true_traj,
            self.agent.config.pose_source,
        )

    def close(self) -> None:
        """Leave the flight: stop iterating, abort it (RTL or land) if it is still going; idempotent."""
        gen = self._gen() if self._gen is not None else None
        if gen is not None:
            gen.close()  # runs the iteration's finally: cancel, join the worker, close the streams

    def join(self, timeout_s: float | None = None) -> None:
        """Wait for the worker (the bridge's fly_waypoints) to return."""
        if self._worker is not None:
            self._worker.join(timeout_s)


def _past(msg, survey_end: int) -> bool:
    """A MISSION_ITEM_REACHED or MISSION_CURRENT that says the vehicle is done with item `survey_end`."""
    if msg.get_type() == "MISSION_ITEM_REACHED":
        return msg.seq >= survey_end
    return survey_end < msg.seq < 0xFFFF  # MISSION_CURRENT: the item now flown to (0xFFFF: none)


def _flight_state(capture_from, capture_to) -> str:
    """What a flight is doing, for its progress: before the survey, in it, or on the way home after it."""
    if capture_from is None:
        return "flying"
    return "capturing" if capture_to is None else "homing"


# Wall seconds to wait for fly_waypoints to honour its cancel event (it polls it every ~0.1 s; a set-up step in
# flight, e.g. a mission upload with its retries, finishes its own timeout first).
_CANCEL_JOIN_S = 15.0


def _set_raw_streams(bridge, interval: float) -> None:
    """MAV_CMD_SET_MESSAGE_INTERVAL for both raw streams: 0 their default rate, −1 off. Best effort: refusals are logged."""
    for name, msg_id in _RAW_STREAMS.items():
        result = bridge.command(_SET_MESSAGE_INTERVAL, float(msg_id), interval, timeout_s=0.5, retries=1)
        if not result.accepted:
            log.info("setting %s's interval to %g: %s", name, interval, result.result)


def _latest_time(stream) -> float | None:
    sample = stream.latest
    return None if sample is None else float(sample.time_s)


def _first_time(stream) -> float:
    samples = stream.samples
    return float(samples[0].time_s) if samples else np.inf


def _sample_time(sample) -> float:
    return sample.time_s


def _window(samples, t0: float, t1: float, to_local) -> Trajectory | None:
    """The samples within [t0, t1] (and one either side) as a local trajectory; None with fewer than two."""
    # The stream grows all flight and is in time order: bisect it rather than copy every time per chunk.
    lo = max(bisect.bisect_left(samples, t0, key=_sample_time) - 1, 0)
    hi = bisect.bisect_right(samples, t1, key=_sample_time) + 1
    picked = samples[lo:hi]
    if len({s.time_s for s in picked}) < 2:
        return None
    return samples_to_local_trajectory(picked, to_local)
