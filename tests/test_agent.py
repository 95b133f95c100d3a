"""The agent (agents.agent, .leaf, .sensors, .georeference, .executor): leaves, georeferencing with true and
biased poses, and a flight against `skyfuse sitl`.

The georeferencing fixture is small and visible: a 100 × 80 m flat field with
two gable-roofed houses and a barn, scanned by the SICK-like line LiDAR from
40 m on two passes (east, then back west) at 6 m/s, with poses at 10 Hz as
the autopilot's telemetry would give them.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from agents.agent import Agent, AgentConfig
from agents.errors import AgentError, LeafError
from agents.georeference import georeference
from agents.leaf import load_leaf
from agents.sim.lidar import LidarConfig, LineScanLidar
from agents.sim.world import World
from agents.sitl.errors import ErrorModel, ErrorState, estimated_pose
from delegation.profiles import AgentProfile
from mapping.geo import LonLatAlt
from mapping.pose import (
    Trajectory,
    enu2ned,
    ned2enu,
    quat_enu_flu_to_ned_frd,
    quat_ned_frd_to_enu_flu,
)
from mapping.sim.site import BARN, House

HEIGHT = 40.0
LIDAR = LidarConfig(scan_rate_hz=25.0, angular_resolution_deg=1.0)  # LMS511-like: σ 2.5 cm, 190°, 80 m


@pytest.fixture(scope="module")
def field_world() -> World:
    houses = (
        House((30.0, 30.0), 0.3, 12.0, 8.0, 3.0, 6.5),
        House((62.0, 48.0), 1.2, 10.0, 7.0, 2.8, 6.0),
        House((45.0, 62.0), 0.0, 24.0, 12.0, 4.5, 8.0, kind=BARN),
    )
    return World.build((100.0, 80.0), houses=houses)


def two_passes(rate_hz=10.0, speed=6.0) -> Trajectory:
    """Local (world) frame, world-from-body FLU: east along y = 35 m, then west along y = 55 m."""
    leg = 80.0 / speed
    t = np.arange(0.0, 2 * leg + 1e-9, 1.0 / rate_hz)
    east = t <= leg
    x = np.where(east, 10.0 + speed * t, 90.0 - speed * (t - leg))
    y = np.where(east, 35.0, 55.0)
    q = np.where(east[:, None], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0])  # yaw 0 (east) or 180°
    return Trajectory(t, q, np.column_stack([x, y, np.full_like(t, HEIGHT)]))


def capture(world, truth, seed=0):
    returns = LineScanLidar(LIDAR).capture(world, truth, truth.start, truth.end, np.random.default_rng(seed))
    attrs = {k: v for k, v in returns.to_point_cloud().attributes.items()}
    return returns, attrs


def in_world(world, points_body, times, poses, attrs=None):
    """`georeference` into the world's CRS about its origin (world = local + origin_utm)."""
    return georeference(points_body, times, poses, world.origin_utm, world.crs, attrs)


def biased(truth: Trajectory, model: ErrorModel) -> Trajectory:
    """The autopilot's estimate of `truth` under the SITL's error model (NED/FRD there, ENU/FLU here)."""
    position, q = estimated_pose(
        enu2ned(truth.translations),
        quat_enu_flu_to_ned_frd(truth.rotations_wxyz),
        truth.times,
        model,
        ErrorState(model),
    )
    return Trajectory(truth.times, quat_ned_frd_to_enu_flu(q), ned2enu(position))


def test_with_a_perfect_pose_lidar_points_lie_within_3_sigma_of_the_true_surface(
    field_world,
):
    truth = two_passes()
    returns, attrs = capture(field_world, truth)
    cloud = in_world(field_world, returns.points_body, returns.times, truth, attrs)
    assert cloud.crs.equals(field_world.crs) and cloud.crs.to_epsg() == 32633  # the mission's UTM zone
    assert {"time", "sensor", "intensity"} <= set(cloud.attributes)
    distance = field_world.distance_to_surface(cloud.world_xyz - field_world.origin_utm)
    within = np.mean(distance <= 3 * LIDAR.range_sigma_m)
    assert len(cloud) > 10_000
    assert within >= 0.99, f"only {within:.4f} of {len(cloud)} points lie within 3σ = {3 * LIDAR.range_sigma_m} m"
    assert np.median(distance) < LIDAR.range_sigma_m


def icp_offset(cloud, reference) -> np.ndarray:
    """How far `cloud` sits from `reference`: the mean shift GICP applies to register it (flat ground and roofs)."""
    from registration.api import register

    result = register(
        cloud,
        reference,
        "gicp",
        {"max_correspondence_distance": 5.0, "max_iterations": 100},
    )
    p = cloud.world_xyz
    moved = p @ result.transformation[:3, :3].T + result.transformation[:3, 3]
    return (p - moved).mean(axis=0)  # how far the cloud sits from where ICP puts it on the reference


def test_a_position_bias_offsets_the_cloud_by_exactly_that_bias(field_world):
    truth = two_passes()
    returns, attrs = capture(field_world, truth, seed=1)
    reference = in_world(field_world, returns.points_body, returns.times, truth, attrs)
    model = ErrorModel.perfect().model_copy(update={"gnss_bias_m": ErrorModel.per_vehicle(3).gnss_bias_m})
    estimate = biased(truth, model)
    cloud = in_world(field_world, returns.points_body, returns.times, estimate, attrs)
    bias_enu = ned2enu(np.array(model.gnss_bias_m))
    offset = icp_offset(cloud, reference)
    # A pure translation moves every point alike; GICP on ground, roofs and walls recovers it to a few cm.
    assert np.all(np.abs(offset - bias_enu) < 0.05), f"cloud offset {offset} m, bias (ENU) {bias_enu} m"


def test_the_vehicles_bias_offsets_the_cloud_by_the_bias_within_what_its_attitude_error_adds(
    field_world,
):
    truth = two_passes()
    returns, attrs = capture(field_world, truth, seed=2)
    reference = in_world(field_world, returns.points_body, returns.times, truth, attrs)
    model = ErrorModel.per_vehicle(5).model_copy(update={"gnss_walk_m": 0.0})  # a bias, 0.01 rad of attitude, noise
    cloud = in_world(field_world, returns.points_body, returns.times, biased(truth, model), attrs)
    bias_enu = ned2enu(np.array(model.gnss_bias_m))
    offset = icp_offset(cloud, reference)
    # An attitude error δθ moves a return at range r by at most r·|δθ| (it rotates about the sensor, not the
    # cloud): so the cloud's offset is the bias to within the median range times the attitude bias (+ 5 cm).
    ranges = np.linalg.norm(returns.points_body, axis=1)
    tolerance = 0.05 + np.median(ranges) * np.linalg.norm(model.attitude_bias_rad)
    miss = float(np.linalg.norm(offset - bias_enu))
    assert miss < tolerance, f"cloud offset {offset} m vs bias {bias_enu} m: {miss:.3f} m > {tolerance:.3f} m"
    assert miss < 0.5 * np.linalg.norm(offset), "the offset is not the bias's"


# ---------------------------------------------------------------------------
# Leaves


def leaf_dict(path=((15.0, 58.5, 30.0),), kind="scan-map-single", agent=None) -> dict:
    region = {
        "type": "Polygon",
        "coordinates": [
            [
                [15.0, 58.5],
                [15.001, 58.5],
                [15.001, 58.501],
                [15.0, 58.501],
                [15.0, 58.5],
            ]
        ],
    }
    return {
        "kind": kind,
        "name": "strip",
        "agent": agent,
        "params": {
            "region": region,
            "sensor": "lidar",
            "speed_mps": 5.0,
            "path": [{"lon": lon, "lat": lat, "alt": alt} for lon, lat, alt in path],
        },
    }


def test_a_leaf_loads_from_a_file_its_text_a_dict_or_a_plan_tree(tmp_path):
    data = leaf_dict()
    path = tmp_path / "leaf.json"
    path.write_text(json.dumps(data))
    for source in (path, str(path), json.dumps(data), data):
        leaf = load_leaf(source)
        assert leaf.kind == "scan-map-single" and len(leaf.params.path) == 1
    plan = {
        "kind": "conc",
        "children": [leaf_dict(agent="rmax0"), leaf_dict(agent="fw0")],
    }
    assert load_leaf(plan, ref="fw0").agent == "fw0"
    with pytest.raises(LeafError, match="holds 2 scan-map-single leaves"):
        load_leaf(plan)


@pytest.mark.parametrize(
    "source, reason",
    [
        ('{"kind": "scan-map-single", ', "not valid JSON"),
        (leaf_dict(path=()), "empty path"),
        (leaf_dict(kind="hover"), "not a valid TST node"),
        ({"kind": "seq", "children": []}, "not a scan-map-single leaf"),
        ({"kind": "scan-map-single", "params": {"path": []}}, "params.region"),
    ],
)
def test_a_malformed_leaf_is_refused_with_a_clear_reason(source, reason):
    with pytest.raises(LeafError, match=reason):
        load_leaf(source)


def test_the_agent_bids_with_its_delegation_module_and_refuses_a_leaf_for_another_agent(
    field_world,
):
    profile = AgentProfile(
        id="rmax0",
        platform="rotary-wing",
        cruise_speed_mps=6.0,
        endurance_s=3600,
        start={"lon": 15.0, "lat": 58.5},
    )
    agent = Agent(profile, world=field_world)
    assert agent.delegation.profile is profile and agent.id == "rmax0"
    with pytest.raises(LeafError, match="allocated to 'fw0'"):
        agent.fly(leaf_dict(agent="fw0"), bridge=None)
    with pytest.raises(AgentError, match="no world"):
        Agent(profile).fly(leaf_dict(), bridge=None)


# ---------------------------------------------------------------------------
# A flight against `skyfuse sitl` (engineer P's vehicle, in a subprocess of its own process group)

sys.path.insert(0, str(Path(__file__).parent))
from mavlink_peers import free_udp_port, log_tail, peer_process, sitl_command

HOME = (58.5, 15.0, 100.0)  # lat, lon, alt AMSL
SYSID, GNSS_BIAS_NED = (
    3,
    (1.5, -2.0, -2.5),
)  # the vehicle's GNSS/estimate bias: 2.5 m up, attitude per sysid 3


def small_leaf() -> dict:
    """Two waypoints 70 m apart, 25 m above home, at 8 m/s: a 9 s strip."""
    return leaf_dict(path=((15.0003, 58.5002, 25.0), (15.0015, 58.5002, 25.0)))


@pytest.fixture
def sitl(tmp_path):
    port = free_udp_port()
    args = sitl_command(port, ",".join(map(str, HOME)), "--platform", "rmax", "--sysid", str(SYSID),
                        "--gnss-bias", ",".join(map(str, GNSS_BIAS_NED)))  # fmt: skip
    with peer_process(args, tmp_path / "sitl.log") as proc:
        yield port, proc, tmp_path / "sitl.log"


def test_the_agent_flies_a_leaf_against_skyfuse_sitl_and_yields_georeferenced_chunks(
    sitl,
):
    from agents.mavlink.bridge import MavlinkBridge
    from agents.sensors import world_for_leaf

    port, proc, log = sitl
    profile = AgentProfile(
        id="rmax3",
        platform="rotary-wing",
        cruise_speed_mps=8.0,
        endurance_s=3600,
        start={"lon": HOME[1], "lat": HOME[0]},
    )
    leaf = load_leaf(small_leaf())
    world = world_for_leaf(leaf, LonLatAlt(lon=HOME[1], lat=HOME[0], alt_m=HOME[2]))
    agent = Agent(
        profile,
        world=world,
        config=AgentConfig(chunk_s=2.0, flight_timeout_s=60.0, sensor_config={"scan_rate_hz": 25.0}),
    )
    progress = []
    with MavlinkBridge(f"udpin:127.0.0.1:{port}") as bridge:
        bridge.wait_heartbeat(15.0)
        flight = agent.fly(leaf, bridge, on_progress=progress.append)
        chunks = list(flight)
    assert proc.poll() is None, log_tail(log)
    assert flight.report is not None and flight.report.completed, log_tail(log)
    assert len(chunks) >= 3 and [c.seq for c in chunks] == list(range(len(chunks)))
    for chunk in chunks:
        assert chunk.leaf_id == str(leaf.id) and chunk.sensor == "lidar"
        assert chunk.cloud.crs.equals(world.crs) and chunk.crs.to_epsg() == 32633
        t = chunk.cloud.attributes["time"]
        assert len(chunk) > 0 and chunk.t0 <= t.min() and t.max() <= chunk.t1  # vehicle seconds
        assert chunk.poses.start <= t.min() and t.max() <= chunk.poses.end  # every return had a pose to use
    assert progress[-1].state == "done" and progress[-1].items_reached == progress[-1].items_total
    assert progress[-1].points == sum(len(c) for c in chunks)

    # The cloud sits where the vehicle's estimate puts it: off the true surface by its bias (NED down → up).
    # On ground and roofs the vertical offset shows directly; the tolerance is the attitude bias over the
    # median range (under 30 m from 25 m up: 30 m · 0.022 rad) plus 5 cm for the LiDAR's σ; the horizontal
    # part of the bias slides along flat ground and shows only on roofs and walls.
    model = ErrorModel.per_vehicle(SYSID).model_copy(update={"gnss_bias_m": GNSS_BIAS_NED})  # what the SITL flies
    cloud = np.concatenate([c.cloud.world_xyz for c in chunks]) - world.origin_utm
    dz = cloud[:, 2] - world.surface_height(cloud[:, 0], cloud[:, 1])
    expected_up = -model.gnss_bias_m[2]
    tolerance = 0.05 + 30.0 * np.linalg.norm(model.attitude_bias_rad)
    assert tolerance < expected_up / 2  # a cloud on the true surface would fail this
    assert abs(np.median(dz) - expected_up) < tolerance, (
        f"median height above the true surface {np.median(dz):.3f} m, vehicle bias up {expected_up:.3f} m"
    )


# ---------------------------------------------------------------------------
# The agent's own INS/GNSS poses (pose_source="ins"), against `skyfuse sitl`

INS_BIAS_NED = (2.0, -3.0, -4.0)  # 4 m of GNSS bias down: the cloud sits 4 m up


@pytest.fixture
def fast_sitl(tmp_path):
    """`skyfuse sitl` at 20× (sysid 3, rmax) with a GNSS bias of INS_BIAS_NED, sending HIGHRES_IMU and GPS_RAW_INT."""
    port = free_udp_port()
    args = sitl_command(port, ",".join(map(str, HOME)), "--platform", "rmax", "--sysid", str(SYSID),
                        "--gnss-bias", ",".join(map(str, INS_BIAS_NED)), speedup=20)  # fmt: skip
    with peer_process(args, tmp_path / "sitl.log") as proc:
        yield port, proc, tmp_path / "sitl.log"


def rmax_agent(world, **config) -> Agent:
    profile = AgentProfile(id="rmax3", platform="rotary-wing", cruise_speed_mps=8.0, endurance_s=3600,
                           start={"lon": HOME[1], "lat": HOME[0]})  # fmt: skip
    base = dict(chunk_s=2.0, flight_timeout_s=60.0, sensor_config={"scan_rate_hz": 25.0})
    return Agent(profile, world=world, config=AgentConfig(**{**base, **config}))


def test_with_pose_source_ins_the_agent_georeferences_with_its_own_filter_offset_by_the_gnss_bias(fast_sitl):
    from agents.mavlink.bridge import MavlinkBridge
    from agents.sensors import world_for_leaf

    port, proc, log = fast_sitl
    leaf = load_leaf(small_leaf())
    world = world_for_leaf(leaf, LonLatAlt(lon=HOME[1], lat=HOME[0], alt_m=HOME[2]))
    agent = rmax_agent(world, pose_source="ins")
    with MavlinkBridge(f"udpin:127.0.0.1:{port}") as bridge:
        bridge.wait_heartbeat(15.0)
        flight = agent.fly(leaf, bridge)
        chunks = list(flight)
    assert proc.poll() is None, log_tail(log)
    assert flight.report is not None and flight.report.completed, log_tail(log)
    assert len(chunks) >= 3 and all(c.pose_source == "ins" and len(c) > 0 for c in chunks)
    stream = flight.ins.stream
    # The filter ran at the IMU's 50 Hz on every HIGHRES_IMU of the flight and took the 20 Hz fixes.
    assert (
        stream.filter.accepted > 0.9 * stream.fixes_received and stream.filter.rejected <= 0.01 * stream.fixes_received
    )
    # HIGHRES_IMU's magnetometer (fields_updated bits 6–8 set by the SITL) was fused as heading at mag_rate_hz.
    expected_mag = stream.filter.config.mag_rate_hz * (stream.latest_time - stream.first_time)
    assert stream.filter.mag_accepted > 0.9 * expected_mag and stream.filter.mag_rejected <= 0.01 * expected_mag, (
        f"{stream.filter.mag_accepted} magnetometer updates taken, {stream.filter.mag_rejected} refused; "
        f"~{expected_mag:.0f} expected"
    )
    for chunk in chunks:
        t = chunk.cloud.attributes["time"]
        assert chunk.poses.start <= t.min() and t.max() <= chunk.poses.end
        assert np.median(np.diff(chunk.poses.times)) == pytest.approx(1 / 50, rel=0.05)  # the filter's rate

    # 1. The filter's position is the truth + the GNSS bias: the bias is common to every fix and not observable
    #    (agents.estimation), so the filter keeps it, as the autopilot does. Beyond the bias, the receiver's
    #    Gauss–Markov wander (σ 0.3 m per axis, τ 120 s: nearly constant over a 30 s flight) is up to 3σ = 0.9 m,
    #    and the filter's own error is well under 0.3 m (it averages the 0.4/0.8 m white noise of 20 fixes/s).
    errors = []
    for chunk in chunks:
        inner = chunk.poses.times[(chunk.poses.times >= chunk.t0) & (chunk.poses.times <= chunk.t1)]
        errors.append(chunk.poses.at(inner)[1] - chunk.truth.at(inner)[1])
    nav_error = np.concatenate(errors).mean(axis=0)
    bias_enu = ned2enu(np.array(INS_BIAS_NED))
    assert np.all(np.abs(nav_error - bias_enu) < 0.9 + 0.3), (
        f"filter offset {nav_error} m, GNSS bias (ENU) {bias_enu} m"
    )

    # 2. The cloud sits on the true surface moved by that offset: on ground and roofs the vertical shows
    #    directly. Tolerance: the filter's attitude error (a few mrad: tilt from the IMU, heading from the
    #    autopilot's ~0.01 rad-biased yaw) over the median range of under 30 m, plus 5 cm for the LiDAR's σ.
    cloud = np.concatenate([c.cloud.world_xyz for c in chunks]) - world.origin_utm
    dz = cloud[:, 2] - world.surface_height(cloud[:, 0], cloud[:, 1])
    tolerance = 0.05 + 30.0 * 0.01
    assert abs(np.median(dz) - nav_error[2]) < tolerance, (
        f"median height above the true surface {np.median(dz):.3f} m, filter's vertical offset {nav_error[2]:.3f} m"
    )
    assert abs(np.median(dz) - bias_enu[2]) < 0.9 + 0.3 + tolerance < bias_enu[2] / 2  # and not on the true surface


def test_pose_source_ins_fails_clearly_when_the_vehicle_sends_no_raw_imu_or_gnss(tmp_path):
    from agents.mavlink.bridge import MavlinkBridge
    from agents.sensors import world_for_leaf

    port = free_udp_port()
    args = sitl_command(port, ",".join(map(str, HOME)), "--sysid", str(SYSID), "--no-raw-sensors")
    leaf = load_leaf(small_leaf())
    world = world_for_leaf(leaf, LonLatAlt(lon=HOME[1], lat=HOME[0], alt_m=HOME[2]))
    with peer_process(args, tmp_path / "sitl.log"), MavlinkBridge(f"udpin:127.0.0.1:{port}") as bridge:
        bridge.wait_heartbeat(15.0)
        flight = rmax_agent(world, pose_source="ins", raw_wait_s=1.5).fly(leaf, bridge)
        with pytest.raises(AgentError, match="no HIGHRES_IMU or GPS_RAW_INT arrived"):
            next(iter(flight))
        assert flight._worker is None and not bridge.armed  # nothing was flown


def test_closing_a_flight_early_cancels_it_promptly_and_leaves_no_thread(fast_sitl):
    import threading

    from agents.mavlink.bridge import MavlinkBridge
    from agents.sensors import world_for_leaf

    port, proc, log = fast_sitl
    before = set(threading.enumerate())
    leaf = load_leaf(small_leaf())
    world = world_for_leaf(leaf, LonLatAlt(lon=HOME[1], lat=HOME[0], alt_m=HOME[2]))
    with MavlinkBridge(f"udpin:127.0.0.1:{port}") as bridge:
        bridge.wait_heartbeat(15.0)
        flight = rmax_agent(world, flight_timeout_s=600.0).fly(leaf, bridge)
        chunks = iter(flight)
        first = next(chunks)  # the survey has started: the vehicle is in the air, mid-mission
        assert len(first) > 0 and flight._worker.is_alive()
        flight.close()
        # close() returned only after the worker did: fly_waypoints saw its cancel event and aborted (RTL).
        assert not flight._worker.is_alive(), "the flight's worker is still running"
        assert flight.report is not None and flight.report.aborted and flight.report.abort_reason == "cancelled"
        assert not [t for t in threading.enumerate() if t.name.startswith("fly-")]
        with pytest.raises(StopIteration):
            next(chunks)
    leftover = [t for t in set(threading.enumerate()) - before if t.is_alive()]
    assert not leftover, f"threads left running: {leftover}"


# ---------------------------------------------------------------------------
# In process (no MAVLink): the filter's poses for georeferencing, and the camera and radar capture path


def survey_truth(rate_hz=50.0, height=HEIGHT, y=40.0, speed=6.0):
    """A smooth survey pass in the field, local ENU/FLU at `rate_hz`: 3 s hover, 3 s to `speed` east, cruise, 3 s to a stop.

    The speed ramps as a raised cosine (the acceleration is continuous), so the IMU generator's numerical
    derivatives are exact to well under its noise. Returns the Trajectory and the cruise window (t0, t1).
    """
    fine = 20
    t = np.arange(0.0, 20.0 + 1e-9, 1.0 / (rate_hz * fine))
    ramp = lambda u: 0.5 - 0.5 * np.cos(np.pi * np.clip(u, 0.0, 1.0))  # noqa: E731
    v = speed * (ramp((t - 3.0) / 3.0) - ramp((t - 17.0) / 3.0))
    x = 8.0 + np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t))])
    s = slice(None, None, fine)
    n = len(t[s])
    q = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))  # facing east (FLU x = ENU x), level
    return Trajectory(t[s], q, np.column_stack([x[s], np.full(n, y), np.full(n, height)])), (6.0, 17.0)


def test_the_filters_poses_georeference_lidar_returns_closer_to_the_truth_than_raw_gnss(field_world):
    """The issue's use of the INS/GNSS filter: a pose for georeferencing when the autopilot gives none."""
    from agents.estimation import GnssFixes, ImuSamples, InsGnssConfig, align_static, run_ins_gnss
    from agents.sitl.errors import gnss_measurements, imu_measurements, sample_truth_ned

    truth, (t0, t1) = survey_truth()
    model = ErrorModel.per_vehicle(7)  # a biased receiver with a slow wander, a MEMS IMU with biases
    rng = np.random.default_rng(8)
    times, p_ned, q_ned = sample_truth_ned(truth, model.imu_rate_hz)
    imu = ImuSamples(*imu_measurements(times, p_ned, q_ned, model, rng))
    fix_t, fixes, sigma = gnss_measurements(p_ned, times, model, rng)
    gnss = GnssFixes(fix_t, fixes, sigma)
    # Aligned in the hover (the autopilot's heading: the true one + the vehicle's attitude bias), then filtered.
    yaw = np.pi / 2 + model.attitude_bias_rad[2]  # facing east: NED yaw 90°
    initial = align_static(imu, gnss, yaw, duration_s=2.0)
    ins = run_ins_gnss(imu, gnss, initial, InsGnssConfig.matching(model)).trajectory()
    # Raw GNSS: the fixes interpolated, given the TRUE attitude (no pose source could do better for it).
    rotations, _ = truth.at(fix_t, as_matrix=False)
    raw = Trajectory(fix_t, rotations, ned2enu(fixes))

    returns, _ = capture(field_world, truth, seed=3)
    keep = (returns.times >= t0) & (returns.times <= t1)
    body, stamps = returns.points_body[keep], returns.times[keep]
    exact = in_world(field_world, body, stamps, truth).world_xyz
    errors = {}
    for name, poses in (("ins", ins), ("raw gnss", raw)):
        cloud = in_world(field_world, body, stamps, poses).world_xyz
        error = cloud - exact
        # The common offset is the receiver's bias (+ wander): a rigid shift for registration, the same for
        # both. What blurs the cloud is the scatter about it, point by point. Scored vertically: that is what
        # makes ground and roofs fuzzy, and what a heading error (which moves returns sideways, r·δψ) does not
        # touch on this flat field; on a straight pass with position-only fixes the filter's heading is weakly
        # observable, so its horizontal scatter is not claimed here.
        offset = error.mean(axis=0)
        errors[name] = (offset, float(np.sqrt(np.mean((error[:, 2] - offset[2]) ** 2))))
    (ins_offset, ins_rms), (raw_offset, raw_rms) = errors["ins"], errors["raw gnss"]
    assert len(body) > 20_000
    assert abs(ins_offset[2] - raw_offset[2]) < 0.15, f"offsets differ: INS {ins_offset}, GNSS {raw_offset}"
    # Raw GNSS moves each point vertically by a fix's white noise (0.8 m σ, interpolated: ~0.6 m RMS); the
    # filter averages it down to its tilt error from the accelerometer bias (b_a / g, ~5 mrad) over the range.
    assert ins_rms < 0.5 * raw_rms, f"vertical scatter: INS {ins_rms:.3f} m, raw GNSS {raw_rms:.3f} m"
    assert ins_rms < 0.3


def test_the_agents_camera_capture_gives_a_plausible_sparse_cloud_on_the_true_surface(field_world):
    from agents.georeference import capture_chunk
    from agents.sensors import make_sensor
    from agents.sim.camera import CameraConfig

    truth, (t0, t1) = survey_truth()
    camera = make_sensor("camera")
    config = CameraConfig()
    captured = capture_chunk(field_world, camera, truth, truth, t0, t1, np.random.default_rng(4))
    assert captured is not None
    cloud, returns = captured
    local = cloud.world_xyz - field_world.origin_utm
    assert set(np.unique(returns.times)) <= set(t0 + np.arange(12.0))  # one exposure a second, stamped
    # Density: the ground sample distance at 40 m is 40 / 3000 px = 1.3 cm; one point per 16 × 16 px gives
    # 1 / (16 · GSD)² ≈ 22 points/m² head-on. Over the flat ground under the pass (roofs nearer: denser).
    ground = (np.abs(local[:, 1] - 40.0) < 8.0) & (field_world.distance_to_surface(local) < 1.0)
    footprint_x = np.ptp(local[ground, 0])
    area = footprint_x * 16.0
    density = np.sum(ground) / area
    expected = config.expected_density_per_m2(HEIGHT)
    assert 0.5 * expected < density < 1.5 * expected, f"{density:.1f} points/m², model {expected:.1f}"
    # Noise: depth σ = 0.5 px · r² / (B · f) with B = 6 m between exposures: 4.4 cm at 40 m, ×4 on the 8 % tail,
    # 0.5 % gross mismatches of 1-6 m. So most points lie within 3σ of the true surface, nearly all within 1 m.
    sigma = float(config.depth_sigma_m(HEIGHT, 6.0))
    distance = field_world.distance_to_surface(local)
    assert 0.8 <= np.mean(distance < 3 * sigma) < 1.0, np.mean(distance < 3 * sigma)  # noisy, but not noise-free
    assert np.mean(distance < 1.0) > 0.99
    assert sigma / 4 < np.median(distance) < 2 * sigma


def test_the_agents_radar_capture_from_a_low_quad_puts_points_on_the_ground_within_range_resolution(field_world):
    from agents.georeference import capture_chunk
    from agents.platforms import PlatformModel
    from agents.sensors import make_sensor

    quad = PlatformModel.quad()
    height = 6.0
    truth, (t0, t1) = survey_truth(height=height, speed=min(3.0, quad.cruise_speed_mps), y=20.0)
    radar = make_sensor("radar")
    # The quad's estimate: a perfect position, and the vehicle's attitude bias (~0.01 rad per axis).
    model = ErrorModel.perfect().model_copy(update={"attitude_bias_rad": ErrorModel.per_vehicle(3).attitude_bias_rad})
    estimate = biased(truth, model)
    captured = capture_chunk(field_world, radar, truth, estimate, t0, t0 + 3.0, np.random.default_rng(5))
    assert captured is not None
    cloud, returns = captured
    local = cloud.world_xyz - field_world.origin_utm
    frames = len(np.unique(returns.times))
    assert frames >= 10 and len(cloud) <= frames * radar.config.max_points_per_frame  # the on-chip point cap
    # Points on the ground (the field is flat there, no houses at y = 20 m): within the range bin (the on-chip
    # detections are snapped to range bins) plus the attitude bias over the slant range (≤ 2 × 6 m at 60°)
    # plus the angle noise along the ground; the vertical error of a down-looking radar is mostly range.
    r_bin = radar.config.radar.range_bin_m
    dz = local[:, 2] - field_world.surface_height(local[:, 0], local[:, 1])
    tolerance = r_bin + 2 * height * np.linalg.norm(model.attitude_bias_rad) + 0.1
    assert np.median(np.abs(dz)) < tolerance, f"median |dz| {np.median(np.abs(dz)):.3f} m > {tolerance:.3f} m"
    assert np.mean(np.abs(dz) < 3 * tolerance) > 0.9
    assert cloud.attributes["sensor"].min() == cloud.attributes["sensor"].max()  # all radar


def test_the_radar_agent_publishes_only_what_the_radar_papers_post_filter_keeps(field_world):
    """0.5 m minimum range, 1.5 × its height above the ground (the flight's 6 m over the flat field), 25° about
    the boresight, in the radar's own frame, then DBSCAN: every published point passes, and the gates did drop some."""
    from agents.georeference import capture_chunk
    from agents.radar.filters import RadarPostFilterConfig
    from agents.sensors import make_sensor

    truth, (t0, _) = survey_truth(height=6.0, speed=3.0, y=20.0)
    radar = make_sensor("radar")
    everything = RadarPostFilterConfig(apply_gates=False, apply_dbscan=False)
    raw, _ = capture_chunk(
        field_world, radar, truth, truth, t0, t0 + 3.0, np.random.default_rng(5), radar_filter=everything
    )
    kept, _ = capture_chunk(field_world, radar, truth, truth, t0, t0 + 3.0, np.random.default_rng(5))

    def in_radar_frame(cloud):
        times = cloud.attributes["time"]
        r, t = truth.at(times)
        body = np.einsum("nji,nj->ni", r, cloud.world_xyz - field_world.origin_utm - t)  # Rᵀ (p − t)
        return radar.config.mount.pose().inverse().apply(body), t[:, 2]

    def passes(cloud):
        xyz, altitude = in_radar_frame(cloud)
        rng = np.linalg.norm(xyz, axis=1)
        off_axis = np.degrees(np.arccos(np.clip(xyz[:, 1] / rng, -1.0, 1.0)))  # TI's y is the boresight
        return (rng >= 0.5 - 1e-6) & (rng <= 1.5 * altitude + 1e-6) & (off_axis <= 25.0 + 1e-6)

    assert len(kept) > 100 and passes(kept).all()
    assert not passes(raw).all() and len(kept) < len(raw)
    raw_rows = {tuple(row) for row in np.round(raw.world_xyz, 6)}
    assert all(tuple(row) in raw_rows for row in np.round(kept.world_xyz, 6))  # a subset: nothing moved or added


def test_height_above_ground_is_the_median_depth_of_the_near_nadir_returns_about_each_time():
    """The radar paper's x, from the radar's own returns: a roof or an oblique return does not set it."""
    from agents.sensors import height_above_ground

    def down(depth, off_nadir_deg, azimuth_deg=0.0):  # a return at `depth` below the radar, tilted off nadir
        a, b = np.radians(off_nadir_deg), np.radians(azimuth_deg)
        return depth * np.array([np.tan(a) * np.cos(b), np.tan(a) * np.sin(b), -1.0])

    early = [down(8.0, 0.0), down(8.1, 5.0, 90.0), down(7.9, 9.0, 200.0), down(3.0, 2.0), down(2.0, 40.0)]
    late = [down(5.0, 3.0), down(5.2, 1.0, 45.0), down(5.1, 0.0)]
    offsets = np.array(early + late)
    times = np.array([0.0] * len(early) + [1.0] * len(late))
    height = height_above_ground(offsets, times, 99.0)
    # early: the 3 m roof is one of four near-nadir returns, the 40° one is not near nadir: the median is 7.95 m
    np.testing.assert_allclose(height, [7.95] * len(early) + [5.1] * len(late))
    # a frame with no near-nadir return of its own takes the median of all of them; none at all, the fallback
    lone = height_above_ground(np.vstack([offsets, down(6.0, 30.0)]), np.append(times, 3.0), 99.0)
    assert lone[-1] == pytest.approx(np.median([8.0, 8.1, 7.9, 3.0, 5.0, 5.2, 5.1]))
    np.testing.assert_array_equal(height_above_ground(offsets[[4]], [0.0], 99.0), [99.0])


def test_the_radar_gates_its_range_by_the_height_above_the_ground_it_sees_not_above_take_off():
    """Over ground 4 m below take-off, flying 4 m above take-off (8 m above ground): 1.5 × 4 m would drop every
    return of the 25° cone (8–8.8 m away); 1.5 × the 8 m the radar measures keeps them."""
    from agents.georeference import capture_chunk
    from agents.radar.filters import RadarPostFilterConfig
    from agents.sensors import make_sensor

    low = World.build((100.0, 80.0), ground_height_m=-4.0)
    truth, (t0, _) = survey_truth(height=4.0, speed=3.0, y=40.0)
    radar = make_sensor("radar")
    gates = RadarPostFilterConfig(apply_dbscan=False)
    captured = capture_chunk(low, radar, truth, truth, t0, t0 + 3.0, np.random.default_rng(5), radar_filter=gates)
    assert captured is not None, "the gates dropped every return"
    kept, _ = captured
    local = kept.world_xyz - low.origin_utm
    _, position = truth.at(kept.attributes["time"])
    slant = np.linalg.norm(local - position, axis=1)
    assert len(kept) > 300 and slant.min() > 1.5 * 4.0 and slant.max() <= 1.5 * 8.0 * 1.01
    assert np.median(np.abs(local[:, 2] + 4.0)) < 0.1  # the ground's returns
