"""agents.sim sensors: the line-scan LiDAR, the photogrammetric camera and the FMCW radar over a known world.

Every sensor returns body-frame points with per-return timestamps; georeferencing them with the truth
trajectory (mapping.integrate) must put them back on the world's true surface, within each sensor's noise.
"""

import numpy as np
import pytest

from agents.sim.camera import CameraConfig, CameraError, PhotogrammetryCamera, ingest
from agents.sim.lidar import LidarConfig, LineScanLidar
from agents.sim.radar import FmcwRadar, RadarSensorConfig
from agents.sim.world import CornerReflector, SensorReturns, World
from mapping.cloud import SENSOR_CODES, PointCloud
from mapping.integrate import integrate_points
from mapping.io import write_cloud
from mapping.pose import Pose, Trajectory
from mapping.sim.site import House


def flight(start, velocity, duration_s, *, yaw_rad=0.0, roll_amp_rad=0.0, rate_hz=100.0) -> Trajectory:
    """A straight flight at constant velocity, heading `yaw_rad` from east, with an optional roll wobble (2 s period)."""
    t = np.arange(0.0, duration_s + 1e-9, 1.0 / rate_hz)
    p = np.asarray(start, dtype=float) + np.outer(t, velocity)
    roll = roll_amp_rad * np.sin(np.pi * t)
    # q = yaw about z, then roll about the body x: q_z(yaw) ⊗ q_x(roll).
    cy, sy, cr, sr = np.cos(yaw_rad / 2), np.sin(yaw_rad / 2), np.cos(roll / 2), np.sin(roll / 2)
    q = np.column_stack([cy * cr, cy * sr, sy * sr, sy * cr])
    return Trajectory(t, q, p)


def hover(position, duration_s) -> Trajectory:
    return flight(position, [0.0, 0.0, 0.0], duration_s)


def georeference(returns: SensorReturns, trajectory: Trajectory) -> np.ndarray:
    return integrate_points(returns.points_body, returns.times, Pose.identity(), trajectory)


@pytest.fixture(scope="module")
def site_world():
    return World.generate(seed=0)


@pytest.fixture(scope="module")
def flat():
    return World.build((200.0, 120.0))


# --------------------------------------------------------------------------- LiDAR


def test_lidar_points_georeferenced_with_the_true_pose_lie_within_3_sigma_of_the_true_surface(site_world):
    # Over houses, trees and hills, turning and rolling; crown penetration off, so every return is a surface hit.
    config = LidarConfig(crown_depth_m=0.0)
    ground = site_world.ground_height(60.0, 70.0)
    trajectory = flight([60.0, 70.0, ground + 40.0], [7.0, 4.0, 0.0], 3.0, yaw_rad=np.arctan2(4, 7), roll_amp_rad=0.08)
    returns = LineScanLidar(config).capture(site_world, trajectory, 0.0, 3.0, rng=1)
    assert returns.sensor == "lidar" and len(returns) > 20_000
    error = site_world.distance_to_surface(georeference(returns, trajectory))
    assert np.mean(error <= 3 * config.range_sigma_m) >= 0.99
    cloud = returns.to_point_cloud()  # body frame, for mapping.integrate.integrate_cloud: no CRS yet
    assert cloud.crs is None and set(cloud.attributes) == {"time", "sensor", "intensity", "sigma"}
    assert np.all(cloud.attributes["sensor"] == SENSOR_CODES.index("lidar"))


def test_lidar_return_times_increase_within_a_sweep_and_sweeps_start_at_the_scan_rate(flat):
    config = LidarConfig(scan_rate_hz=50.0)
    trajectory = flight([50.0, 60.0, 30.0], [10.0, 0.0, 0.0], 1.0)
    returns = LineScanLidar(config).capture(flat, trajectory, 0.0, 1.0, rng=0)
    sweep = returns.extra["sweep"]
    assert np.all(np.diff(sweep) >= 0) and sweep.max() == 49
    for k in (0, 17, 49):
        times = returns.times[sweep == k]
        assert np.all(np.diff(times) > 0)
        assert times[0] >= k / 50.0 and times[-1] <= k / 50.0 + 190.0 / 360.0 / 50.0 + 1e-12
    # The beam at the arc's middle (straight down) leaves 95° of the mirror's turn after the sweep starts.
    middle = np.abs(returns.extra["beam_angle_rad"]) < 1e-9
    assert np.allclose(returns.times[middle] - sweep[middle] / 50.0, 95.0 / 360.0 / 50.0)


@pytest.mark.parametrize("scan_rate_hz, speed_mps", [(50.0, 10.0), (25.0, 10.0), (100.0, 6.0)])
def test_lidar_scan_lines_lie_speed_over_scan_rate_apart(flat, scan_rate_hz, speed_mps):
    config = LidarConfig(scan_rate_hz=scan_rate_hz)
    trajectory = flight([40.0, 60.0, 30.0], [speed_mps, 0.0, 0.0], 1.0)
    returns = LineScanLidar(config).capture(flat, trajectory, 0.0, 1.0, rng=0)
    xyz = georeference(returns, trajectory)
    nadir = np.abs(xyz[:, 1] - 60.0) < 1.0
    sweeps = returns.extra["sweep"][nadir]
    line_x = np.bincount(sweeps, xyz[nadir, 0]) / np.bincount(sweeps)
    assert np.median(np.diff(line_x)) == pytest.approx(speed_mps / scan_rate_hz, rel=0.02)
    # Under motion a sweep is slanted: between two beams the mirror turns Δθ, taking Δθ / 2π of a period.
    one = returns.extra["sweep"] == 3
    x, theta = xyz[one, 0], returns.extra["beam_angle_rad"][one]
    assert x[-1] - x[0] == pytest.approx(speed_mps * (theta[-1] - theta[0]) / (2 * np.pi) / scan_rate_hz, rel=0.02)
    # The scanned swath is perpendicular to the track: across it, y spans both sides.
    assert xyz[:, 1].min() < 60.0 - 30.0 and xyz[:, 1].max() > 60.0 + 30.0


def test_lidar_loses_the_dark_barn_roof_from_high_up_but_not_the_ground():
    barn = House((50.0, 40.0), 0.0, 24.0, 12.0, 4.5, 8.0, kind=2)
    world = World.build((100.0, 80.0), houses=(barn,))
    trajectory = flight([30.0, 40.0, 50.0], [10.0, 0.0, 0.0], 4.0)
    returns = LineScanLidar().capture(world, trajectory, 0.0, 4.0, rng=0)
    xyz = georeference(returns, trajectory)
    on_roof = (np.abs(xyz[:, 0] - 50.0) < 10) & (np.abs(xyz[:, 1] - 40.0) < 5) & (xyz[:, 2] > 5.0)
    on_ground = xyz[:, 2] < 0.5
    assert on_ground.sum() > 10_000 and on_roof.sum() < 0.01 * on_ground.sum()
    # Its remission (5 %) at 40–45 m is below the LMS511's 10 % at 40 m; at 20 m it is seen.
    low = flight([30.0, 40.0, 28.0], [10.0, 0.0, 0.0], 4.0)
    xyz_low = georeference(LineScanLidar().capture(world, low, 0.0, 4.0, rng=0), low)
    assert (
        (np.abs(xyz_low[:, 0] - 50.0) < 10) & (np.abs(xyz_low[:, 1] - 40.0) < 5) & (xyz_low[:, 2] > 5.0)
    ).sum() > 1000


# --------------------------------------------------------------------------- camera

SMALL_CAMERA = CameraConfig(image_width_px=2000, image_height_px=1500, focal_px=1500.0, pixels_per_point=8)


def _camera_strip(world, altitude_m, config=SMALL_CAMERA, seed=0):
    trajectory = flight([40.0, 60.0, altitude_m], [12.0, 0.0, 0.0], 8.0)
    returns = PhotogrammetryCamera(config).capture(world, trajectory, 0.0, 8.0, rng=seed)
    return returns, georeference(returns, trajectory)


@pytest.fixture(scope="module")
def camera_strips(flat):
    return {h: _camera_strip(flat, h) for h in (40.0, 80.0)}


def test_camera_density_follows_the_ground_sample_distance(camera_strips):
    density = {}
    for h, (returns, xyz) in camera_strips.items():
        assert returns.sensor == "camera" and returns.intensity is None
        corridor = (xyz[:, 0] > 60) & (xyz[:, 0] < 120) & (np.abs(xyz[:, 1] - 60.0) < 10.0)
        density[h] = corridor.sum() / (60.0 * 20.0)
        # One point per 8 × 8 pixels of GSD = h / f on flat ground seen near nadir.
        assert density[h] == pytest.approx(SMALL_CAMERA.expected_density_per_m2(h), rel=0.1)
    assert density[40.0] / density[80.0] == pytest.approx(4.0, rel=0.15)  # twice as high, a quarter of the points


def test_camera_noise_is_along_the_ray_and_grows_with_the_square_of_the_range(camera_strips):
    robust = {}
    for h, (_, xyz) in camera_strips.items():
        nadir = np.abs(xyz[:, 1] - 60.0) < 5.0  # viewing rays near vertical: the depth error is the z error
        z = xyz[nadir, 2]  # the ground is z = 0
        robust[h] = 1.4826 * np.median(np.abs(z - np.median(z)))
        expected = SMALL_CAMERA.depth_sigma_m(h, 12.0)  # baseline: 12 m/s × 1 s
        assert robust[h] == pytest.approx(expected, rel=0.25)
    assert robust[80.0] / robust[40.0] == pytest.approx(4.0, rel=0.25)


def test_camera_misses_walls_seen_at_steep_angles(flat):
    house = House((100.0, 60.0), 0.0, 12.0, 8.0, 6.0, 6.5, overhang=0.0)  # nearly flat roof, bare walls
    world = World.build((200.0, 120.0), houses=(house,))

    def wall_points(config):
        _, xyz = _camera_strip(world, 40.0, config)
        base = -0.2
        west = (np.abs(xyz[:, 0] - 94.0) < 0.15) & (np.abs(xyz[:, 1] - 60.0) < 3.5)
        return (west & (xyz[:, 2] > base + 0.5) & (xyz[:, 2] < base + 5.5)).sum()

    assert wall_points(SMALL_CAMERA) == 0
    assert wall_points(SMALL_CAMERA.model_copy(update={"min_incidence_cos": 0.0})) > 20


def test_camera_gross_mismatches_are_few_and_metres_off(camera_strips):
    _, xyz = camera_strips[40.0]
    far = np.abs(xyz[:, 2]) > 1.0
    assert 0.001 < far.mean() < 0.01 and np.abs(xyz[far, 2]).max() <= 6.5


def test_a_photogrammetry_file_is_ingested_as_a_georeferenced_camera_cloud(tmp_path):
    rng = np.random.default_rng(0)
    xyz = rng.uniform([500_000, 6_484_000, 100], [500_200, 6_484_100, 110], (500, 3))
    for suffix in (".ply", ".las"):
        path = tmp_path / f"odm_georeferenced_model{suffix}"
        write_cloud(PointCloud(xyz, "EPSG:32633"), path)
        cloud = ingest(path)
        assert cloud.crs.to_epsg() == 32633 and np.allclose(cloud.world_xyz, xyz, atol=0.01)
        assert np.all(cloud.attributes["sensor"] == SENSOR_CODES.index("camera"))


def test_a_photogrammetry_file_without_a_crs_is_refused_unless_one_is_given(tmp_path):
    path = tmp_path / "sparse.ply"
    write_cloud(PointCloud(np.random.default_rng(0).uniform(0, 10, (50, 3))), path)
    with pytest.raises(CameraError, match="no CRS"):
        ingest(path)
    assert ingest(path, crs="EPSG:32633").crs.to_epsg() == 32633


def test_camera_points_carry_their_expected_vertical_sigma_which_grows_with_range(camera_strips):
    for h, (returns, xyz) in camera_strips.items():
        sigma = returns.extra["sigma"]
        assert sigma.shape == (len(returns),) and np.all(sigma > 0)
        nadir = np.abs(xyz[:, 1] - 60.0) < 5.0
        assert np.median(sigma[nadir]) == pytest.approx(SMALL_CAMERA.depth_sigma_m(h, 12.0), rel=0.1)
        z = xyz[nadir, 2]
        assert 1.4826 * np.median(np.abs(z / sigma[nadir])) == pytest.approx(1.0, rel=0.25)  # the stated σ fits
    assert np.median(camera_strips[80.0][0].extra["sigma"]) > 3.5 * np.median(camera_strips[40.0][0].extra["sigma"])
    assert "sigma" in camera_strips[40.0][0].to_point_cloud().attributes


def test_a_camera_captured_in_chunks_gives_the_same_cloud_as_one_capture(flat):
    # Each exposure owns the ground nearest to it among the flight's exposures, not the chunk's: before, the
    # first and last image of every chunk kept their whole footprint (10× the points over a Motala leaf).
    trajectory = flight([40.0, 60.0, 80.0], [12.0, 0.0, 0.0], 8.0)
    camera = PhotogrammetryCamera(SMALL_CAMERA)
    whole = camera.capture(flat, trajectory, 0.0, 8.0, rng=0)
    chunks = [camera.capture(flat, trajectory, t, t + 2.0, rng=0) for t in (0.0, 2.0, 4.0, 6.0)]
    assert sum(len(c) for c in chunks) == pytest.approx(len(whole), rel=0.02)
    times = np.concatenate([np.unique(c.times) for c in chunks])
    assert len(times) == len(np.unique(times))  # no exposure taken twice at a chunk boundary


def test_a_window_on_the_flight_shorter_than_the_image_interval_is_empty_and_one_off_it_an_error(flat):
    # A leaf's last chunk can be shorter than the interval: it holds no image, and the flight goes on (a demo
    # run's fw0 failed its whole mission on it).
    trajectory = flight([40.0, 60.0, 80.0], [12.0, 0.0, 0.0], 8.0)
    camera = PhotogrammetryCamera(SMALL_CAMERA.model_copy(update={"image_interval_s": 3.0}))
    assert len(camera.capture(flat, trajectory, 3.5, 5.5, rng=0)) == 0
    assert len(camera.capture(flat, trajectory, 2.5, 3.5, rng=0)) > 0
    with pytest.raises(CameraError, match="no exposure"):
        camera.capture(flat, trajectory, 20.0, 21.0, rng=0)


def test_lidar_and_radar_points_carry_their_expected_vertical_sigma(flat, radar_field):
    trajectory = flight([60.0, 60.0, 40.0], [7.0, 0.0, 0.0], 1.0)
    lidar = LineScanLidar(LidarConfig()).capture(flat, trajectory, 0.0, 1.0, rng=0)
    xyz = georeference(lidar, trajectory)
    _, sensor_at = trajectory.at(lidar.times)
    ray = xyz - sensor_at
    cos_vertical = np.abs(ray[:, 2]) / np.linalg.norm(ray, axis=1)
    assert lidar.extra["sigma"] == pytest.approx(LidarConfig().range_sigma_m * cos_vertical, rel=0.01)
    radar = FmcwRadar(RadarSensorConfig(mode="onchip")).capture(
        radar_field, flight([20.0, 30.0, 8.0], [2.0, 0.0, 0.0], 1.0), 0, 1, rng=0
    )
    sigma = radar.extra["sigma"]
    assert sigma.shape == (len(radar),) and np.all(np.isfinite(sigma) & (sigma > 0))
    assert sigma.min() >= RadarSensorConfig().radar.range_bin_m / np.sqrt(12) * 0.5  # at least the range bin's


# --------------------------------------------------------------------------- radar

REFLECTOR = CornerReflector((32.0, 30.0, 3.0), rcs_m2=10.0)  # 2 m east of and 5 m below the hovering radar


@pytest.fixture(scope="module")
def radar_field():
    return World.build((60.0, 60.0), reflectors=(REFLECTOR,))


def test_onchip_radar_respects_the_per_frame_point_cap(radar_field):
    trajectory = flight([20.0, 30.0, 8.0], [2.0, 0.0, 0.0], 1.0)
    capped = FmcwRadar(RadarSensorConfig(mode="onchip", max_points_per_frame=12)).capture(
        radar_field, trajectory, 0, 1, rng=0
    )
    free = FmcwRadar(RadarSensorConfig(mode="onchip", max_points_per_frame=10_000)).capture(
        radar_field, trajectory, 0, 1, rng=0
    )
    per_frame = np.bincount(capped.extra["frame"], minlength=10)
    assert len(per_frame) == 10 and per_frame.max() == 12  # 10 Hz frames, each full to the cap
    assert np.bincount(free.extra["frame"]).min() > 12  # without the cap, every frame has more
    # Each frame's points carry one timestamp: the middle of its chirps.
    for k in range(10):
        assert np.unique(capped.times[capped.extra["frame"] == k]).size == 1


def test_onchip_radar_points_look_down_and_land_on_the_ground(radar_field):
    trajectory = flight([20.0, 30.0, 8.0], [2.0, 0.0, 0.0], 1.0)
    returns = FmcwRadar(RadarSensorConfig(mode="onchip")).capture(radar_field, trajectory, 0, 1, rng=0)
    assert returns.sensor == "radar" and np.all(returns.points_body[:, 2] < -4.0)  # boresight = body −z
    assert np.median(returns.points_body[:, 2]) == pytest.approx(-8.0, abs=0.5)
    xyz = georeference(returns, trajectory)
    ground = np.hypot(xyz[:, 0] - 32.0, xyz[:, 1] - 30.0) > 1.0
    assert np.median(np.abs(xyz[ground, 2])) < 0.3
    # The radial velocity of the ground ahead is negative (closing), behind positive.
    v = returns.extra["velocity"]
    ahead = returns.points_body[:, 0] > 3.0
    behind = returns.points_body[:, 0] < -3.0
    assert np.median(v[ahead]) < 0 < np.median(v[behind])


def test_raw_radar_finds_the_corner_reflector_at_its_range(radar_field):
    config = RadarSensorConfig(mode="raw")
    trajectory = hover([30.0, 30.0, 8.0], 0.5)
    returns = FmcwRadar(config).capture(radar_field, trajectory, 0.0, 0.3, rng=0)
    assert returns.sensor == "radar" and len(np.unique(returns.extra["frame"])) == 3
    strongest = returns.points_body[np.argmax(returns.intensity)]
    true_body = np.array([2.0, 0.0, -5.0])
    bin_m = config.radar.range_resolution_m
    assert np.linalg.norm(strongest) == pytest.approx(np.linalg.norm(true_body), abs=2 * bin_m)
    assert np.linalg.norm(strongest - true_body) < 1.0  # angle resolution of an 8-channel array at 5 m
    # Without the reflector, nothing comes back from that range: the ground is 8 m and more away.
    empty = FmcwRadar(config).capture(World.build((60.0, 60.0)), trajectory, 0.0, 0.3, rng=0)
    ranges = np.linalg.norm(empty.points_body, axis=1)
    assert len(empty) > 0 and np.all(np.abs(ranges - np.linalg.norm(true_body)) > 5 * bin_m)
