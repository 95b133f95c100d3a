"""mapping.pose: rotations agree with scipy, trajectories interpolate like scipy's Slerp, NED/FRD becomes ENU/FLU."""

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from mapping.pose import (
    Pose,
    PoseError,
    Trajectory,
    enu2ned,
    flu_to_frd,
    frd_to_flu,
    matrix_to_quat,
    ned2enu,
    pose_enu_flu_to_ned_frd,
    pose_ned_frd_to_enu_flu,
    quat_canonical,
    quat_from_rotvec,
    quat_multiply,
    quat_ned_frd_to_enu_flu,
    quat_rotate,
    quat_to_matrix,
    quat_to_rotvec,
    slerp,
)


def random_quats(n, seed=0):
    """Unit quaternions (w, x, y, z) with both signs of w."""
    q = Rotation.random(n, random_state=seed).as_quat(scalar_first=True)
    return q * np.where(np.arange(n) % 2, -1.0, 1.0)[:, None]


def scipy_rotation(q_wxyz):
    return Rotation.from_quat(q_wxyz, scalar_first=True)


def random_pose(seed):
    rng = np.random.default_rng(seed)
    return Pose(random_quats(1, seed)[0], rng.normal(scale=100.0, size=3))


# --- quaternions and matrices ----------------------------------------------


def test_quaternion_matrices_are_scipys_active_matrices():
    q = random_quats(500)
    assert np.abs(quat_to_matrix(q) - scipy_rotation(q).as_matrix()).max() < 1e-14


def test_matrices_give_back_canonical_quaternions_even_near_a_half_turn():
    axes = np.array([[1.0, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0]])
    half_turns = Rotation.from_rotvec(np.pi * axes / np.linalg.norm(axes, axis=1, keepdims=True))
    near = Rotation.from_rotvec([[np.pi - 1e-9, 0, 0], [0, 0, np.pi - 1e-7]])
    rotations = Rotation.concatenate([Rotation.random(300, random_state=1), half_turns, near, Rotation.identity()])
    q = matrix_to_quat(rotations.as_matrix())
    assert np.all(q[:, 0] >= 0)
    assert np.abs(q - quat_canonical(rotations.as_quat(scalar_first=True))).max() < 1e-12


def test_canonical_quaternions_have_w_positive_and_a_tie_broken_on_xyz():
    q = quat_canonical(np.array([[-0.5, 0.5, -0.5, 0.5], [0.0, 0.0, -1.0, 0.0], [0.0, -0.6, 0.8, 0.0]]))
    np.testing.assert_array_equal(q, [[0.5, -0.5, 0.5, -0.5], [0.0, 0.0, 1.0, 0.0], [0.0, 0.6, -0.8, 0.0]])


def test_the_hamilton_product_composes_like_scipy():
    a, b = random_quats(200, 1), random_quats(200, 2)
    expected = (scipy_rotation(a) * scipy_rotation(b)).as_matrix()
    assert np.abs(quat_to_matrix(quat_multiply(a, b)) - expected).max() < 1e-14


def test_rotating_a_vector_by_a_quaternion_is_scipys_apply():
    q = random_quats(200, 3)
    v = np.random.default_rng(3).normal(size=(200, 3))
    assert np.abs(quat_rotate(q, v) - scipy_rotation(q).apply(v)).max() < 1e-14


def test_slerp_between_two_quaternions_is_scipys():
    q0, q1 = random_quats(2, 4)
    u = np.linspace(0, 1, 11)
    ours = slerp(q0, q1, u)
    theirs = Slerp([0.0, 1.0], scipy_rotation(np.stack([q0, q1])))(u).as_quat(scalar_first=True)
    assert np.abs(ours - quat_canonical(theirs)).max() < 1e-14


# --- eq. 8 of the radar paper -------------------------------------------------


def eq8_as_printed(q):
    """Eq. 8 of the radar terrain-mapping paper, exactly as printed."""
    q0, q1, q2, q3 = q
    return np.array(
        [
            [1 - 2 * q2**2 - 2 * q3**2, 2 * (q1 * q2 + q0 * q3), 2 * (q1 * q2 - q0 * q3)],
            [2 * (q1 * q2 - q0 * q3), 1 - 2 * q1**2 - 2 * q3**2, 2 * (q2 * q3 + q0 * q1)],
            [2 * (q1 * q3 + q0 * q2), 2 * (q2 * q3 - q0 * q1), 1 - 2 * q1**2 - 2 * q2**2],
        ]
    )


def test_eq8_as_printed_is_not_a_rotation_and_ours_is_scipys():
    q = random_quats(1, 5)[0]
    printed = eq8_as_printed(q)
    truth = scipy_rotation(q).as_matrix()
    assert np.abs(printed - truth).max() > 1e-2
    assert np.abs(printed.T @ printed - np.eye(3)).max() > 1e-3  # the typo breaks orthogonality
    np.testing.assert_allclose(quat_to_matrix(q), truth, rtol=0, atol=1e-15)


def test_eq8_is_the_transposed_matrix_with_one_typo_in_entry_1_3():
    q = random_quats(1, 6)[0]
    q0, q1, q2, q3 = q
    printed = eq8_as_printed(q)
    transposed_truth = scipy_rotation(q).as_matrix().T  # the passive (frame-rotating) form
    wrong = np.abs(printed - transposed_truth) > 1e-12
    assert wrong.sum() == 1 and wrong[0, 2]
    corrected = printed.copy()
    corrected[0, 2] = 2 * (q1 * q3 - q0 * q2)
    np.testing.assert_allclose(corrected.T, quat_to_matrix(q), rtol=0, atol=1e-15)


# --- Pose ----------------------------------------------------------------------


def test_poses_compose_invert_and_apply_like_scipy():
    a, b = random_pose(10), random_pose(11)
    points = np.random.default_rng(12).normal(scale=50.0, size=(100, 3))
    ra, rb = scipy_rotation(a.rotation_wxyz), scipy_rotation(b.rotation_wxyz)
    np.testing.assert_allclose(a.apply(points), ra.apply(points) + a.translation, rtol=0, atol=1e-12)
    np.testing.assert_allclose((a @ b).apply(points), a.apply(b.apply(points)), rtol=0, atol=1e-12)
    np.testing.assert_allclose((a @ b).rotation_matrix, (ra * rb).as_matrix(), rtol=0, atol=1e-14)
    np.testing.assert_allclose(a.inverse().rotation_matrix, ra.inv().as_matrix(), rtol=0, atol=1e-14)
    np.testing.assert_allclose(a.inverse().apply(a.apply(points)), points, rtol=0, atol=1e-12)
    assert (a @ a.inverse()).isclose(Pose.identity(), atol=1e-12)


def test_matrix_round_trips_and_applies_as_homogeneous_coordinates():
    pose = random_pose(13)
    m = pose.matrix
    assert m.shape == (4, 4) and np.array_equal(m[3], [0, 0, 0, 1])
    assert Pose.from_matrix(m).isclose(pose, atol=1e-12)
    nudged = Pose(Rotation.from_rotvec([1e-6, 0, 0]).as_quat(scalar_first=True), np.zeros(3))
    assert not nudged.isclose(Pose.identity(), atol=1e-9)
    p = np.array([1.0, -2.0, 3.0])
    np.testing.assert_allclose((m @ np.r_[p, 1.0])[:3], pose.apply(p), rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    "matrix, reason",
    [
        (np.diag([1.0, 1.0, -1.0, 1.0]), "rotation"),  # a reflection
        (np.diag([2.0, 2.0, 2.0, 1.0]), "rotation"),  # a scale
        (np.eye(3), "4×4"),
        (np.r_[np.eye(4)[:3], [[0.0, 0.0, 1.0, 1.0]]], "last row"),
    ],
)
def test_a_matrix_that_is_not_a_rigid_transform_is_refused(matrix, reason):
    with pytest.raises(PoseError, match=reason):
        Pose.from_matrix(matrix)


def test_pose_quaternions_are_normalised_canonical_and_the_pose_is_immutable():
    pose = Pose([-2.0, 0.0, 0.0, 0.0], [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(pose.rotation_wxyz, [1.0, 0.0, 0.0, 0.0])
    with pytest.raises(dataclasses.FrozenInstanceError):
        pose.translation = np.zeros(3)
    with pytest.raises(ValueError):
        pose.translation[0] = 5.0  # the arrays are read-only too
    with pytest.raises(PoseError, match="zero quaternion"):
        Pose([0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    with pytest.raises(PoseError, match="translation"):
        Pose([1.0, 0.0, 0.0, 0.0], [0.0, 0.0])


# --- Trajectory ------------------------------------------------------------------


@pytest.fixture
def trajectory():
    """Twelve poses at irregular times, every other one stored with the opposite quaternion sign."""
    rng = np.random.default_rng(20)
    times = np.cumsum(rng.uniform(0.05, 0.2, 12)) + 1.7e9  # POSIX-sized timestamps
    rotations = Rotation.from_rotvec(np.cumsum(rng.normal(scale=0.4, size=(12, 3)), axis=0))
    q = rotations.as_quat(scalar_first=True) * np.where(np.arange(12) % 2, -1.0, 1.0)[:, None]
    return Trajectory(times, q, rng.normal(scale=20.0, size=(12, 3)))


def test_the_trajectory_passes_through_its_poses(trajectory):
    R, t = trajectory.at(trajectory.times)
    np.testing.assert_allclose(R, quat_to_matrix(trajectory.rotations_wxyz), rtol=0, atol=1e-13)
    np.testing.assert_allclose(t, trajectory.translations, rtol=0, atol=1e-12)


def test_rotations_between_poses_are_scipys_slerp(trajectory):
    times = trajectory.times
    midpoints = 0.5 * (times[:-1] + times[1:])
    query = np.sort(np.r_[midpoints, np.random.default_rng(21).uniform(times[0], times[-1], 500)])
    q, _ = trajectory.at(query, as_matrix=False)
    expected = Slerp(times, scipy_rotation(trajectory.rotations_wxyz))(query)
    assert np.abs(q - quat_canonical(expected.as_quat(scalar_first=True))).max() < 1e-12
    R, _ = trajectory.at(query)
    assert np.abs(R - expected.as_matrix()).max() < 1e-12


def test_translations_between_poses_are_linear(trajectory):
    times, positions = trajectory.times, trajectory.translations
    query = times[:-1] + 0.25 * np.diff(times)
    u = ((query - times[:-1]) / np.diff(times))[:, None]  # 0.25, up to the rounding of POSIX-sized times
    _, t = trajectory.at(query)
    np.testing.assert_allclose(t, (1 - u) * positions[:-1] + u * positions[1:], rtol=0, atol=1e-12)


def test_applying_the_trajectory_is_its_poses_applied_point_by_point(trajectory):
    rng = np.random.default_rng(22)
    query = rng.uniform(trajectory.start, trajectory.end, 200_000)  # unsorted, over several blocks
    points = rng.normal(scale=30.0, size=(len(query), 3))
    R, t = trajectory.at(query)
    expected = np.einsum("nij,nj->ni", R, points) + t
    np.testing.assert_allclose(trajectory.apply(points, query), expected, rtol=0, atol=1e-10)
    pose = trajectory.pose_at(float(query[7]))
    np.testing.assert_allclose(pose.apply(points[7]), trajectory.apply(points[7:8], query[7:8])[0], rtol=0, atol=1e-10)


def test_timestamps_outside_the_trajectory_are_refused_unless_clamped(trajectory):
    before, after = trajectory.start - 0.5, trajectory.end + 0.5
    with pytest.raises(PoseError, match=r"2 of 3 timestamps lie outside the trajectory.*clamp=True"):
        trajectory.at([before, trajectory.start, after])
    R, t = trajectory.at([before, after], clamp=True)
    np.testing.assert_allclose(R, quat_to_matrix(trajectory.rotations_wxyz[[0, -1]]), rtol=0, atol=1e-13)
    np.testing.assert_allclose(t, trajectory.translations[[0, -1]], rtol=0, atol=1e-12)
    with pytest.raises(PoseError, match="finite"):
        trajectory.at([np.nan])


@pytest.mark.parametrize(
    "times, message",
    [
        ([0.0, 1.0, 1.0, 2.0], r"strictly increasing: times\[2\] = 1.0 is a duplicate"),
        ([0.0, 2.0, 1.0, 3.0], r"strictly increasing: times\[2\] = 1.0 is out of order"),
    ],
)
def test_unsorted_or_duplicate_trajectory_times_are_refused(times, message):
    with pytest.raises(PoseError, match=message):
        Trajectory(np.array(times), np.tile([1.0, 0, 0, 0], (4, 1)), np.zeros((4, 3)))


def test_mismatched_trajectory_arrays_are_refused():
    with pytest.raises(PoseError, match=r"rotations_wxyz must be 3×4"):
        Trajectory(np.arange(3.0), np.tile([1.0, 0, 0, 0], (2, 1)), np.zeros((3, 3)))


def test_a_single_pose_trajectory_holds_that_pose():
    trajectory = Trajectory([5.0], [[0.0, 0.0, 0.0, 1.0]], [[1.0, 2.0, 3.0]])
    R, t = trajectory.at(np.array([5.0, 5.0]))
    np.testing.assert_allclose(R, np.tile(np.diag([-1.0, -1.0, 1.0]), (2, 1, 1)), atol=1e-15)
    np.testing.assert_array_equal(t, [[1.0, 2.0, 3.0]] * 2)
    with pytest.raises(PoseError, match="outside"):
        trajectory.at([5.1])


def test_a_vehicle_holding_its_attitude_interpolates_without_nans():
    q = np.tile(random_quats(1, 23)[0], (3, 1))
    q[1] *= -1  # the same attitude, stored with the other sign
    trajectory = Trajectory([0.0, 1.0, 2.0], q, np.zeros((3, 3)))
    R, _ = trajectory.at(np.linspace(0.0, 2.0, 9))
    assert np.all(np.isfinite(R))
    np.testing.assert_allclose(R, np.broadcast_to(quat_to_matrix(q[0]), R.shape), rtol=0, atol=1e-15)


# --- NED/FRD ↔ ENU/FLU -------------------------------------------------------------


def ned_frd_attitude(yaw_deg, pitch_deg, roll_deg):
    """MAVLink's Euler angles: R = Rz(yaw) · Ry(pitch) · Rx(roll), NED from FRD."""
    return Rotation.from_euler("ZYX", [yaw_deg, pitch_deg, roll_deg], degrees=True).as_quat(scalar_first=True)


def test_points_swap_north_east_and_flip_down_and_back():
    np.testing.assert_array_equal(ned2enu([[10.0, 20.0, -30.0]]), [[20.0, 10.0, 30.0]])
    np.testing.assert_array_equal(frd_to_flu([[1.0, 2.0, 3.0]]), [[1.0, -2.0, -3.0]])
    p = np.random.default_rng(30).normal(size=(5, 3))
    np.testing.assert_array_equal(enu2ned(ned2enu(p)), p)
    np.testing.assert_array_equal(flu_to_frd(frd_to_flu(p)), p)


def test_a_vehicle_heading_east_in_ned_heads_east_in_enu():
    pose = pose_ned_frd_to_enu_flu(Pose(ned_frd_attitude(90, 0, 0), [100.0, 200.0, -50.0]))  # 50 m up
    np.testing.assert_allclose(pose.translation, [200.0, 100.0, 50.0])
    np.testing.assert_allclose(pose.rotation_matrix @ [1.0, 0, 0], [1.0, 0, 0], atol=1e-15)  # nose to the east
    np.testing.assert_allclose(pose.rotation_matrix @ [0, 1.0, 0], [0, 1.0, 0], atol=1e-15)  # left wing to the north
    yaw_from_east = Rotation.from_quat(pose.rotation_wxyz, scalar_first=True).as_euler("ZYX", degrees=True)[0]
    assert abs(yaw_from_east) < 1e-12


def test_nose_up_pitch_stays_nose_up():
    pose = pose_ned_frd_to_enu_flu(Pose(ned_frd_attitude(30, 10, 0), np.zeros(3)))
    forward = pose.rotation_matrix @ [1.0, 0, 0]
    np.testing.assert_allclose(forward[2], np.sin(np.radians(10)), atol=1e-15)  # climbing: +up
    # FLU's pitch is about the left axis, so the same nose-up attitude has a negative pitch angle.
    yaw, pitch, roll = Rotation.from_quat(pose.rotation_wxyz, scalar_first=True).as_euler("ZYX", degrees=True)
    np.testing.assert_allclose([yaw, pitch, roll], [60.0, -10.0, 0.0], atol=1e-12)


def test_euler_angles_map_as_yaw_90_minus_yaw_pitch_negated_roll_kept():
    pose = pose_ned_frd_to_enu_flu(Pose(ned_frd_attitude(-40, 25, 15), np.zeros(3)))
    euler = Rotation.from_quat(pose.rotation_wxyz, scalar_first=True).as_euler("ZYX", degrees=True)
    np.testing.assert_allclose(euler, [130.0, -25.0, 15.0], atol=1e-12)


def test_a_body_point_lands_on_the_same_spot_in_either_convention():
    rng = np.random.default_rng(31)
    ned_pose = Pose(random_quats(1, 31)[0], rng.normal(scale=100.0, size=3))
    body_frd = rng.normal(scale=10.0, size=(50, 3))
    in_ned = ned_pose.apply(body_frd)
    in_enu = pose_ned_frd_to_enu_flu(ned_pose).apply(frd_to_flu(body_frd))
    np.testing.assert_allclose(in_enu, ned2enu(in_ned), rtol=0, atol=1e-12)
    assert pose_enu_flu_to_ned_frd(pose_ned_frd_to_enu_flu(ned_pose)).isclose(ned_pose, atol=1e-12)


def test_attitude_arrays_convert_like_single_poses():
    q = random_quats(20, 32)
    batch = quat_ned_frd_to_enu_flu(q)
    single = np.array([pose_ned_frd_to_enu_flu(Pose(qi, np.zeros(3))).rotation_wxyz for qi in q])
    np.testing.assert_allclose(batch, single, rtol=0, atol=1e-15)
    # R' = C · R · D, written with matrices
    C, D = np.array([[0.0, 1, 0], [1, 0, 0], [0, 0, -1]]), np.diag([1.0, -1, -1])
    np.testing.assert_allclose(quat_to_matrix(batch), C @ scipy_rotation(q).as_matrix() @ D, rtol=0, atol=1e-14)


@pytest.mark.parametrize("scale", [1e-9, 1e-5, 1e-3, 0.1, 1.0, 3.0])
def test_rotation_vectors_and_quaternions_convert_both_ways_as_scipy_does(scale):
    rng = np.random.default_rng(7)
    axes = rng.normal(size=(50, 3))
    rotvec = axes / np.linalg.norm(axes, axis=1, keepdims=True) * scale * rng.uniform(0.5, 1.0, (50, 1))
    q = quat_from_rotvec(rotvec)
    np.testing.assert_allclose(q, Rotation.from_rotvec(rotvec).as_quat(scalar_first=True), atol=1e-15)
    np.testing.assert_allclose(quat_to_rotvec(q), rotvec, atol=1e-15, rtol=1e-12)
    np.testing.assert_allclose(quat_to_rotvec(-q), rotvec, atol=1e-15, rtol=1e-12)  # the short way, either sign
