"""agents.mavlink.samples and the tracker's attitude: MAVLink's NED/FRD becomes ENU/FLU once, checked against scipy.

Every rotation is checked the same way: a vector given to MAVLink in FRD (or an
attitude NED-from-FRD), rotated by scipy, must equal the bridge's FLU vector
(or ENU-from-FLU attitude) rotated by scipy and expressed back in NED. The
changes of basis are written out by hand here (C: ENU ↔ NED, D: FLU ↔ FRD),
not taken from mapping.pose.
"""

from __future__ import annotations

import os

os.environ["MAVLINK20"] = "1"

import numpy as np
import pytest
from pymavlink import mavutil
from scipy.spatial.transform import Rotation

from agents.mavlink.mission import survey_mission
from agents.mavlink.samples import gnss_fix, imu_sample, mission_progress
from agents.mavlink.telemetry import Home, PoseTracker, enu_about
from mapping.geo import LonLatAlt
from tst.model import Waypoint

m = mavutil.mavlink
C = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # ENU from NED (and back)
D = np.diag([1.0, -1.0, -1.0])  # FLU from FRD (and back)
HOME = Home(lon_deg=15.0, lat_deg=58.5, alt_amsl_m=90.0)
ALL_MAG = m.HIGHRES_IMU_UPDATED_XMAG | m.HIGHRES_IMU_UPDATED_YMAG | m.HIGHRES_IMU_UPDATED_ZMAG


def highres_imu(accel, gyro, mag, fields_updated, time_usec=12_345_678):
    return m.MAVLink_highres_imu_message(time_usec, *accel, *gyro, *mag, 0.0, 0.0, 0.0, 20.0, fields_updated)


def test_an_imu_sample_is_the_same_physical_vector_in_flu_as_highres_imu_gave_in_frd():
    rng = np.random.default_rng(3)
    gyro, accel, mag = (rng.normal(size=3) for _ in range(3))
    s = imu_sample(highres_imu(accel, gyro, mag, 0x1FFF))
    assert s.time_s == pytest.approx(12.345678)
    frd_from_flu = Rotation.from_rotvec([np.pi, 0.0, 0.0])  # the half-turn about forward
    for got, sent in ((s.gyro_flu, gyro), (s.accel_flu, accel), (s.mag_flu, mag)):
        np.testing.assert_allclose(frd_from_flu.apply(got), sent, atol=1e-6)  # float32 on the wire
        np.testing.assert_allclose(D @ got, sent, atol=1e-6)
    # at rest and level, the specific force points up in FLU
    level = imu_sample(highres_imu((0.0, 0.0, -9.81), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0))
    np.testing.assert_allclose(level.accel_flu, [0.0, 0.0, 9.81], atol=1e-6)


@pytest.mark.parametrize("bits", [0, m.HIGHRES_IMU_UPDATED_XMAG | m.HIGHRES_IMU_UPDATED_YMAG, 0x3F])
def test_the_magnetometer_is_taken_only_when_all_three_axes_are_marked_valid(bits):
    assert imu_sample(highres_imu((0, 0, -9.8), (0, 0, 0), (0.2, 0.0, 0.4), bits)).mag_flu is None
    assert imu_sample(highres_imu((0, 0, -9.8), (0, 0, 0), (0.2, 0.0, 0.4), bits | ALL_MAG)).mag_flu is not None


def test_an_attitude_rotates_an_flu_vector_as_mavlinks_rotates_the_frd_one():
    """ENU-from-FLU must satisfy R_enu_flu · (D v) = C · R_ned_frd · v for every body vector v."""
    q_ned_frd = Rotation.random(50, random_state=7)
    vectors = np.random.default_rng(8).normal(size=(50, 3))
    tracker = PoseTracker(HOME)
    for k in range(50):
        w, x, y, z = q_ned_frd[k].as_quat(scalar_first=True)
        tracker.feed(m.MAVLink_attitude_quaternion_message(1000 + k, w, x, y, z, 0.0, 0.0, 0.0))
        attitude = tracker.attitude
        assert attitude.time_s == pytest.approx((1000 + k) / 1000) and attitude.source == "quaternion"
        r_enu_flu = Rotation.from_quat(attitude.quaternion_enu_flu, scalar_first=True)
        expected = C @ q_ned_frd[k].apply(vectors[k])
        np.testing.assert_allclose(r_enu_flu.apply(D @ vectors[k]), expected, atol=1e-6)  # float32 on the wire


def test_a_pose_sample_carries_the_attitude_and_position_it_was_made_from():
    tracker = PoseTracker(HOME)
    q = Rotation.from_euler("ZYX", [30.0, 2.0, -1.0], degrees=True)  # NED yaw 30° from north, clockwise
    tracker.feed(m.MAVLink_attitude_quaternion_message(500, *q.as_quat(scalar_first=True), 0.0, 0.0, 0.0))
    _, pose = tracker.feed(
        m.MAVLink_global_position_int_message(600, 585_001_000, 150_002_000, 95_000, 5_000, 0, 0, 0, 0)
    )
    assert pose.position == LonLatAlt(lon=15.0002, lat=58.5001, alt_m=95.0)
    assert pose.attitude.time_s == 0.6 and pose.attitude.source == "quaternion"
    np.testing.assert_array_equal(pose.attitude.quaternion_enu_flu, pose.quaternion_enu_flu)
    # ENU yaw (from east, counter-clockwise) is 90° − 30°
    yaw_enu = Rotation.from_quat(pose.quaternion_enu_flu, scalar_first=True).as_euler("ZYX", degrees=True)[0]
    assert yaw_enu == pytest.approx(60.0, abs=1e-4)


def test_a_gnss_fix_is_lon_first_with_its_sigma_along_east_north_up():
    fix = gnss_fix(m.MAVLink_gps_raw_int_message(7_000_000, m.GPS_FIX_TYPE_3D_FIX, 585_000_000, 150_000_000, 91_500,
                                                 0, 0, 0, 0, 12, h_acc=400, v_acc=800))  # fmt: skip
    assert fix.position == LonLatAlt(lon=15.0, lat=58.5, alt_m=91.5) and fix.time_s == 7.0
    assert fix.sigma_enu_m == (0.4, 0.4, 0.8) and fix.is_3d
    no_sigma = gnss_fix(m.MAVLink_gps_raw_int_message(0, m.GPS_FIX_TYPE_2D_FIX, 1, 2, 3, 0, 0, 0, 0, 4))
    assert no_sigma.sigma_enu_m is None and not no_sigma.is_3d


def test_mission_progress_names_the_event_and_carries_the_vehicle_time():
    reached = mission_progress(m.MAVLink_mission_item_reached_message(3), 12.5)
    current = mission_progress(m.MAVLink_mission_current_message(4), None)
    assert (reached.event, reached.seq, reached.time_s) == ("reached", 3, 12.5)
    assert (current.event, current.seq, current.time_s) == ("current", 4, None)


def test_the_ins_stream_aligns_on_the_bridges_flu_samples_to_the_attitude_and_position_they_describe():
    """A vehicle at rest, tilted and heading 40° from north, 10 m north and 2 m above home: the samples as the bridge
    publishes them (FLU specific force, a WGS84 fix, an ENU/FLU attitude) align the filter to exactly that."""
    from agents.estimation import InsGnssStream
    from agents.mavlink.samples import Attitude, GnssFix, ImuSample
    from mapping.geo import enu2geodetic

    r_ned_frd = Rotation.from_euler("ZYX", [40.0, 3.0, -2.0], degrees=True)
    r_enu_flu = Rotation.from_matrix(C @ r_ned_frd.as_matrix() @ D)
    accel_flu = r_enu_flu.inv().apply([0.0, 0.0, 9.80665])  # specific force at rest: up, in the body
    lon, lat, alt = (float(v) for v in enu2geodetic(0.0, 10.0, 2.0, HOME.lonlatalt))
    stream = InsGnssStream(HOME.lonlatalt)
    for k in range(60):
        stream.add_imu(ImuSample(k * 0.02, np.zeros(3), accel_flu))
    stream.add_gnss(
        [GnssFix(k * 0.05, LonLatAlt(lon=lon, lat=lat, alt_m=alt), m.GPS_FIX_TYPE_3D_FIX) for k in range(5)]
    )
    assert stream.buffered_imu_start == 0.0
    initial = stream.align(Attitude(0.0, r_enu_flu.as_quat(scalar_first=True)), duration_s=1.0)
    np.testing.assert_allclose(initial.position_ned, [10.0, 0.0, -2.0], atol=1e-6)
    got = Rotation.from_quat(initial.q_ned_frd, scalar_first=True)
    assert (got.inv() * r_ned_frd).magnitude() < 1e-9


def test_home_and_enu_about_take_keywords_so_lat_and_lon_cannot_be_swapped():
    with pytest.raises(TypeError):
        Home(58.5, 15.0, 90.0)
    with pytest.raises(TypeError):
        enu_about(HOME, 58.5, 15.0, 90.0)
    east, north, up = enu_about(HOME, lon_deg=15.0, lat_deg=58.5009, alt_amsl_m=100.0)
    assert abs(east) < 1e-6 and north == pytest.approx(100.2, abs=0.1) and up == pytest.approx(10.0, abs=0.01)
    assert HOME.lonlatalt == LonLatAlt(lon=15.0, lat=58.5, alt_m=90.0)


def test_the_survey_missions_take_off_item_is_at_the_home_given_lon_first():
    home = LonLatAlt(lon=15.001, lat=58.502, alt_m=90.0)
    items = survey_mission([Waypoint(lon=15.0, lat=58.5, alt=20.0)], home=home, home_item=True).items
    assert (items[0].kind, items[0].lon_deg, items[0].lat_deg, items[0].z) == ("home", 15.001, 58.502, 90.0)
    assert (items[1].command, items[1].lon_deg, items[1].lat_deg) == (m.MAV_CMD_NAV_TAKEOFF, 15.001, 58.502)
