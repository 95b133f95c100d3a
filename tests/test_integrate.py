"""mapping.integrate: eq. 9 puts sensor points back where they were, and the voxel map aggregates incrementally."""

import numpy as np
import pyproj
import pytest
from scipy.spatial.transform import Rotation

from mapping.cloud import CloudError, PointCloud
from mapping.integrate import VoxelMap, VoxelMapError, integrate_cloud, integrate_points
from mapping.pose import Pose, PoseError, Trajectory

UTM33N = pyproj.CRS.from_epsg(32633)

# A downward radar: its boresight (sensor z) along body -z, its x along body x, 10 cm
# ahead of and 5 cm below the body origin, with a 2° mounting error about forward.
DOWNWARD = Pose(Rotation.from_euler("x", 182, degrees=True).as_quat(scalar_first=True), [0.10, 0.0, -0.05])


def flight(origin=(0.0, 0.0, 0.0), seconds=20.0, rate_hz=50.0, seed=0):
    """A wobbling lawn-mower leg at 30 m: ENU world from FLU body."""
    rng = np.random.default_rng(seed)
    times = 1.7e9 + np.arange(0.0, seconds + 1e-9, 1.0 / rate_hz)
    s = times - times[0]
    positions = np.stack([5.0 * s, 20.0 * np.sin(0.2 * s), 30.0 + 0.5 * np.sin(1.3 * s)], axis=1) + origin
    euler = np.stack([0.3 * np.sin(0.1 * s), 0.05 * np.sin(2.1 * s), 0.08 * np.sin(1.7 * s)], axis=1)
    euler += rng.normal(scale=0.002, size=euler.shape)
    return Trajectory(times, Rotation.from_euler("ZYX", euler).as_quat(scalar_first=True), positions)


def simulate_scan(ground_world, times, extrinsic, trajectory):
    """Ground points as the sensor saw them: the inverse of eq. 9, through scipy rather than our kernel."""
    R_wb, t_wb = trajectory.at(times)
    body = np.einsum("nji,nj->ni", R_wb, ground_world - t_wb)  # R_wbᵀ (p − t)
    R_bs = Rotation.from_quat(extrinsic.rotation_wxyz, scalar_first=True)
    return R_bs.inv().apply(body - extrinsic.translation)


def ground(n, trajectory, origin=(0.0, 0.0, 0.0), seed=1):
    """Points on a gently rolling ground below the flight, each with its capture time."""
    rng = np.random.default_rng(seed)
    times = np.sort(rng.uniform(trajectory.start, trajectory.end, n))
    _, below = trajectory.at(times)
    xy = below[:, :2] + rng.normal(scale=8.0, size=(n, 2))
    local = xy - np.asarray(origin)[:2]
    z = 2.0 * np.sin(0.05 * local[:, 0]) + np.cos(0.07 * local[:, 1]) + origin[2]
    return np.column_stack([xy, z]), times


def test_a_synthetic_flight_puts_every_ground_point_back_where_it_was():
    trajectory = flight()
    truth, times = ground(200_000, trajectory)
    sensor = simulate_scan(truth, times, DOWNWARD, trajectory)
    assert np.all(sensor[:, 2] > 20)  # the radar looks down its boresight at the ground
    world = integrate_points(sensor, times, DOWNWARD, trajectory)
    assert world.dtype == np.float64 and world.shape == truth.shape
    assert np.abs(world - truth).max() < 1e-9


def test_utm_sized_coordinates_come_back_to_a_few_ulps_and_exactly_relative_to_an_origin():
    origin = np.array([512_345.0, 6_489_012.0, 95.0])
    trajectory = flight(origin)
    truth, times = ground(50_000, trajectory, origin)
    sensor = simulate_scan(truth, times, DOWNWARD, trajectory)
    world = integrate_points(sensor, times, DOWNWARD, trajectory)
    assert np.abs(world - truth).max() < 1e-8  # 1 ulp of a northing of 6.5e6 m is 0.9 nm
    local = integrate_points(sensor, times, DOWNWARD, trajectory, origin=origin)
    assert np.abs(local - (truth - origin)).max() < 1e-8


def test_a_point_on_the_boresight_lands_straight_below_a_level_drone():
    level = Trajectory([0.0, 1.0], [[1.0, 0, 0, 0]] * 2, [[100.0, 200.0, 30.0], [110.0, 200.0, 30.0]])
    mount = Pose(Rotation.from_euler("x", 180, degrees=True).as_quat(scalar_first=True), [0.0, 0.0, 0.0])
    world = integrate_points([[0.0, 0.0, 30.0]], 0.5, mount, level)
    np.testing.assert_allclose(world, [[105.0, 200.0, 0.0]], atol=1e-12)


def test_one_timestamp_serves_a_whole_scan():
    trajectory = flight()
    sensor = np.random.default_rng(2).normal(size=(100, 3))
    t = trajectory.start + 3.3
    one_each = integrate_points(sensor, np.full(100, t), DOWNWARD, trajectory)
    np.testing.assert_array_equal(integrate_points(sensor, t, DOWNWARD, trajectory), one_each)


def test_points_captured_outside_the_trajectory_are_refused_unless_clamped():
    trajectory = flight(seconds=2.0)
    sensor = np.zeros((2, 3))
    late = [trajectory.start, trajectory.end + 1.0]
    with pytest.raises(PoseError, match="1 of 2 timestamps lie outside"):
        integrate_points(sensor, late, DOWNWARD, trajectory)
    held = integrate_points(sensor, late, DOWNWARD, trajectory, clamp=True)
    np.testing.assert_allclose(held[1], integrate_points(sensor[:1], trajectory.end, DOWNWARD, trajectory)[0])
    with pytest.raises(PoseError, match="2 points but 3 timestamps"):
        integrate_points(sensor, [trajectory.start] * 3, DOWNWARD, trajectory)


def test_a_cloud_keeps_its_attributes_and_takes_the_crs_given():
    origin = np.array([512_345.0, 6_489_012.0, 95.0])
    trajectory = flight(origin)
    truth, times = ground(1000, trajectory, origin)
    sensor = PointCloud(
        simulate_scan(truth, times, DOWNWARD, trajectory),
        attributes={"time": times, "intensity": np.linspace(0, 1, 1000), "sensor": np.full(1000, 3)},
    )
    world = integrate_cloud(sensor, DOWNWARD, trajectory, UTM33N)
    assert world.crs.equals(UTM33N) and world.origin is None
    assert set(world.attributes) == {"time", "intensity", "sensor"}
    np.testing.assert_array_equal(world.attributes["intensity"], sensor.attributes["intensity"])
    assert np.abs(world.xyz - truth).max() < 1e-8
    local = integrate_cloud(sensor, DOWNWARD, trajectory, UTM33N, origin=origin)
    assert local.xyz.dtype == np.float32 and np.abs(local.world_xyz - truth).max() < 1e-3


def test_a_cloud_without_times_or_already_in_a_crs_is_refused():
    trajectory = flight(seconds=2.0)
    with pytest.raises(CloudError, match="needs per-point times"):
        integrate_cloud(PointCloud(np.zeros((3, 3))), DOWNWARD, trajectory, UTM33N)
    with pytest.raises(CloudError, match="already in the world"):
        integrate_cloud(PointCloud(np.zeros((3, 3)), UTM33N), DOWNWARD, trajectory, UTM33N, times=trajectory.start)


# --- VoxelMap ------------------------------------------------------------------------


def test_a_voxel_holds_the_mean_of_its_points_and_their_attributes():
    voxels = VoxelMap(1.0)
    voxels.insert(
        np.array([[0.1, 0.1, 0.1], [0.3, 0.5, 0.9], [0.2, 0.3, 0.2], [1.5, 0.5, 0.5]]),
        {"intensity": np.array([1.0, 2.0, 6.0, 4.0]), "variance": np.array([0.1, 0.2, 0.3, 0.4])},
    )
    assert len(voxels) == 2
    np.testing.assert_allclose(voxels.points(), [[0.2, 0.3, 0.4], [1.5, 0.5, 0.5]], atol=1e-15)
    np.testing.assert_array_equal(voxels.counts, [3, 1])
    np.testing.assert_allclose(voxels.attributes()["intensity"], [3.0, 4.0])
    np.testing.assert_allclose(voxels.attributes()["variance"], [0.2, 0.4])


def test_voxels_split_at_multiples_of_the_voxel_size_on_both_sides_of_zero():
    voxels = VoxelMap(0.5, origin=[0.0, 0.0, 0.0])
    voxels.insert(np.array([[-0.1, 0, 0], [0.1, 0, 0], [0.49, 0, 0], [0.51, 0, 0]]))
    np.testing.assert_array_equal(voxels.counts, [1, 2, 1])


def test_inserting_scans_one_by_one_equals_inserting_them_at_once():
    rng = np.random.default_rng(3)
    origin = np.array([512_345.0, 6_489_012.0, 95.0])
    points = origin + rng.uniform(-50.0, 50.0, size=(30_000, 3)) * [1, 1, 0.1]
    attributes = {"intensity": rng.uniform(size=len(points)), "variance": rng.uniform(0.01, 0.1, size=len(points))}
    batch = VoxelMap(2.0, max_points_per_voxel=5)
    batch.insert(points, attributes)
    incremental = VoxelMap(2.0, max_points_per_voxel=5)
    cuts = [0, 1, 4000, 4001, 12_000, 25_000, 30_000]
    kept = 0
    for a, b in zip(cuts, cuts[1:]):
        kept += incremental.insert(points[a:b], {name: v[a:b] for name, v in attributes.items()})
    assert len(incremental) == len(batch) and kept == batch.counts.sum()
    np.testing.assert_array_equal(incremental.counts, batch.counts)
    assert batch.counts.max() == 5
    np.testing.assert_allclose(incremental.points(), batch.points(), rtol=0, atol=1e-9)
    for name in attributes:
        np.testing.assert_allclose(incremental.attributes()[name], batch.attributes()[name], rtol=1e-12)


def test_a_full_voxel_keeps_its_first_points():
    voxels = VoxelMap(10.0, max_points_per_voxel=2)
    assert voxels.insert(np.array([[1.0, 1, 1], [3.0, 1, 1]])) == 2
    assert voxels.insert(np.array([[9.0, 9, 9], [15.0, 1, 1]])) == 1  # the first is in the full voxel
    np.testing.assert_allclose(voxels.points(), [[2.0, 1, 1], [15.0, 1, 1]])


def test_utm_coordinates_keep_their_precision_relative_to_a_fixed_origin():
    voxels = VoxelMap(0.1)
    base = np.array([512_345.678, 6_489_012.345, 95.0])
    voxels.insert(base + [[0.0, 0.0, 0.0], [1e-6, 2e-6, 3e-6]])
    np.testing.assert_allclose(voxels.origin, [512_345.6, 6_489_012.3, 95.0], atol=1e-6)  # the first voxel's corner
    assert len(voxels) == 1
    np.testing.assert_allclose(voxels.points()[0] - base, [0.5e-6, 1e-6, 1.5e-6], atol=1e-9)
    cloud = voxels.to_cloud(UTM33N)
    assert cloud.crs.equals(UTM33N) and len(cloud) == 1


def test_points_too_far_from_the_origin_are_refused_and_the_map_is_unchanged():
    voxels = VoxelMap(0.01)
    voxels.insert(np.array([[0.0, 0.0, 0.0]]))
    with pytest.raises(VoxelMapError, match="from the map origin"):
        voxels.insert(np.array([[1.0, 0.0, 0.0], [20_000.0, 0.0, 0.0]]))
    assert len(voxels) == 1


def test_inserts_with_different_attributes_are_refused():
    voxels = VoxelMap(1.0)
    voxels.insert(np.zeros((2, 3)), {"intensity": np.ones(2)})
    with pytest.raises(VoxelMapError, match="missing: intensity, unexpected: variance"):
        voxels.insert(np.zeros((1, 3)), {"variance": np.ones(1)})
    with pytest.raises(VoxelMapError, match="positive length"):
        VoxelMap(0.0)
