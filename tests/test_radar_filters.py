"""The radar paper's post-filters (section 3.4) as a preset over mapping.filters, on small hand-made detections."""

import numpy as np
import pytest
from pydantic import ValidationError

from agents.radar.detections import RadarDetections
from agents.radar.filters import RadarPostFilterConfig, post_filter, post_filter_mask
from mapping.filters import DBSCANConfig, SensorGateConfig


def detections(xyz, frame=None) -> RadarDetections:
    """Detections at `xyz` whose velocity, SNR and frame tell them apart: point i has velocity i, SNR 10 + i."""
    xyz = np.asarray(xyz, dtype=np.float64)
    n = len(xyz)
    frames = np.zeros(n, dtype=np.int64) if frame is None else np.asarray(frame, dtype=np.int64)
    return RadarDetections(xyz, np.arange(n, dtype=np.float64), 10.0 + np.arange(n), frames)


def off_axis(range_m: float, angle_deg: float) -> list[float]:
    """A point `range_m` from the radar, `angle_deg` off the boresight (+y) towards +x."""
    a = np.radians(angle_deg)
    return [range_m * np.sin(a), range_m * np.cos(a), 0.0]


def clump(centre, n: int, spread: float = 0.05) -> list[list[float]]:
    """n points within `spread` metres of `centre`, along x: a DBSCAN cluster for eps 0.5 m, min_points ≤ n."""
    return [[centre[0] + spread * (i / max(n - 1, 1) - 0.5), centre[1], centre[2]] for i in range(n)]


GATES_ONLY = RadarPostFilterConfig(apply_dbscan=False)


def test_gates_drop_near_far_and_off_axis_returns_and_keep_attributes_aligned():
    # altitude 10 m: keep ranges in [0.5, 15] m within 25° of +y
    points = [
        off_axis(0.3, 0.0),  # 0: antenna leakage, too close
        off_axis(5.0, 0.0),  # 1: kept
        off_axis(16.0, 0.0),  # 2: beyond 1.5 × altitude
        off_axis(8.0, 30.0),  # 3: outside the cone
        off_axis(8.0, 20.0),  # 4: kept
        off_axis(14.9, 24.0),  # 5: kept, near both limits
    ]
    kept = post_filter(detections(points), 10.0, GATES_ONLY)
    assert kept.velocity.tolist() == [1.0, 4.0, 5.0]
    assert kept.snr_db.tolist() == [11.0, 14.0, 15.0]
    np.testing.assert_array_equal(kept.xyz, np.asarray(points)[[1, 4, 5]])
    assert kept.frame.dtype == np.int64 and len(kept.frame) == 3


def test_an_unknown_altitude_skips_only_the_maximum_range_gate():
    points = [off_axis(0.3, 0.0), off_axis(40.0, 0.0), off_axis(40.0, 40.0)]
    kept = post_filter(detections(points), None, GATES_ONLY)
    assert kept.velocity.tolist() == [1.0]


def test_per_point_altitudes_gate_each_detection_by_its_own_frames_height():
    points = [off_axis(12.0, 0.0), off_axis(12.0, 0.0)]
    kept = post_filter(detections(points, frame=[0, 1]), np.array([10.0, 5.0]), GATES_ONLY)
    assert kept.frame.tolist() == [0]  # 12 m ≤ 15 m at 10 m up, but > 7.5 m at 5 m up


def test_dbscan_removes_an_isolated_return_and_keeps_the_ground_clump():
    ground = clump([0.0, 8.0, 0.0], 6)
    stray = [off_axis(6.0, 15.0)]  # inside every gate, far from the clump
    keep = post_filter_mask(detections(ground + stray), 10.0)
    assert keep.tolist() == [True] * 6 + [False]


def test_dbscan_runs_after_the_gates_so_gated_points_cannot_make_a_cluster():
    # 4 points inside the cone and 2 just outside it, all within 0.2 m: 6 together would be a cluster
    # (min_points 5), but after the cone gate only 4 remain, too few.
    edge = off_axis(8.0, 25.0)
    inside = [[edge[0] - 0.05 - 0.02 * i, edge[1], 0.0] for i in range(4)]
    outside = [[edge[0] + 0.05 + 0.02 * i, edge[1], 0.0] for i in range(2)]
    keep = post_filter_mask(detections(inside + outside), 10.0)
    assert not keep.any()
    assert post_filter_mask(detections(inside + outside), 10.0, RadarPostFilterConfig(apply_gates=False)).all()


def test_dbscan_per_frame_needs_each_frame_to_hold_its_own_cluster():
    # the same spot seen in two frames, three times each: a cluster of 6 together, two of 3 apart
    points = clump([0.0, 8.0, 0.0], 3) * 2
    frames = [4, 4, 4, 7, 7, 7]
    together = post_filter_mask(detections(points, frames), 10.0, RadarPostFilterConfig(dbscan_scope="all"))
    apart = post_filter_mask(detections(points, frames), 10.0, RadarPostFilterConfig(dbscan_scope="frame"))
    assert together.all()
    assert not apart.any()
    small = RadarPostFilterConfig(dbscan_scope="frame", dbscan=DBSCANConfig(min_points=3))
    assert post_filter_mask(detections(points, frames), 10.0, small).all()


def test_disabled_filters_keep_everything_and_empty_detections_stay_empty():
    points = [off_axis(0.1, 0.0), off_axis(50.0, 80.0)]
    nothing = RadarPostFilterConfig(apply_gates=False, apply_dbscan=False)
    assert len(post_filter(detections(points), 10.0, nothing)) == 2
    assert len(post_filter(RadarDetections.empty(), 10.0)) == 0


def test_custom_gates_come_from_mapping_filters_config():
    config = RadarPostFilterConfig(
        gates=SensorGateConfig(min_range_m=2.0, cone_half_angle_deg=10.0), apply_dbscan=False
    )
    points = [off_axis(1.5, 0.0), off_axis(5.0, 15.0), off_axis(5.0, 5.0)]
    assert post_filter(detections(points), 10.0, config).velocity.tolist() == [2.0]


def test_config_is_frozen_and_rejects_unknown_fields():
    with pytest.raises(ValidationError):
        RadarPostFilterConfig(min_range_m=1.0)
    with pytest.raises(ValidationError):
        RadarPostFilterConfig(dbscan_scope="cluster")
    with pytest.raises(ValidationError):
        RadarPostFilterConfig().apply_gates = False  # type: ignore[misc]
