"""e_trans and e_rot on transforms whose errors are known by construction, and the transform file format."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from registration.metrics import check_transform, transform_errors
from registration.transform_file import TransformFileError, read_transform, write_transform


def rigid(rotvec, translation) -> np.ndarray:
    matrix = np.eye(4)
    matrix[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    matrix[:3, 3] = translation
    return matrix


def test_a_pure_offset_has_its_length_as_e_trans_and_no_e_rot():
    assert transform_errors(rigid([0, 0, 0], [3, 4, 12]), np.eye(4)) == pytest.approx((13.0, 0.0))


@pytest.mark.parametrize("angle", [1e-9, 1e-4, 0.0113, 1.0, 3.0])
def test_e_rot_is_the_angle_left_after_undoing_the_reference(angle):
    truth = rigid([0.3, -0.2, 1.1], [10, 20, 30])
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    estimate = truth.copy()
    estimate[:3, :3] = truth[:3, :3] @ Rotation.from_rotvec(angle * axis).as_matrix()  # R_gt · ΔR
    e_trans, e_rot = transform_errors(estimate, truth)
    assert e_trans == pytest.approx(0.0, abs=1e-12)
    assert e_rot == pytest.approx(angle, rel=1e-6, abs=1e-12)


def test_e_trans_compares_translations_not_where_points_land():
    # The paper's e_trans is ‖t_est − t_gt‖, whatever the rotation.
    truth = rigid([0, 0, 0.5], [1, 1, 0])
    estimate = rigid([0, 0, 0.6], [1, 2, 0])
    e_trans, e_rot = transform_errors(estimate, truth)
    assert e_trans == pytest.approx(1.0) and e_rot == pytest.approx(0.1)


def test_a_transform_that_is_not_rigid_is_refused_with_the_reason():
    scaled = np.diag([2.0, 1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="not a rotation"):
        check_transform(scaled)
    with pytest.raises(ValueError, match="4×4"):
        check_transform(np.eye(3))
    with pytest.raises(ValueError, match="NaN"):
        check_transform(np.full((4, 4), np.nan))


def test_a_transform_round_trips_through_its_file_exactly(tmp_path):
    matrix = rigid([0.01, -0.02, 0.3], [512_345.678901, 6_480_123.456789, 101.25])
    write_transform(matrix, tmp_path / "T.txt")
    np.testing.assert_array_equal(read_transform(tmp_path / "T.txt"), matrix)


def test_a_printed_transform_is_projected_back_onto_a_rotation(tmp_path):
    (tmp_path / "T.txt").write_text(
        "0.999925 0.0121483 -0.00177009 0.488882\n-0.0121523 0.999924 -0.00228657 0.121214\n"
        "0.00174218 0.00230791 0.999996 -0.0253342\n0 0 0 1\n"
    )
    rotation = read_transform(tmp_path / "T.txt")[:3, :3]
    np.testing.assert_allclose(rotation.T @ rotation, np.eye(3), atol=1e-12)
    assert np.linalg.det(rotation) == pytest.approx(1.0)


def test_a_missing_transform_file_is_named(tmp_path):
    with pytest.raises(TransformFileError, match="no such file"):
        read_transform(tmp_path / "missing.txt")
