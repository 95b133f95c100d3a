"""The simulated vehicle over real MAVLink 2 on loopback, driven by a pymavlink ground station written here.

Each test starts its own vehicle (a thread, or `skyfuse sitl` in its own process group) on a free UDP port and
stops it in a fixture's teardown. Time assertions are on simulated time (time_boot_ms), never on wall time.
"""

from __future__ import annotations

import math
import os
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

os.environ["MAVLINK20"] = "1"  # before pymavlink is imported

import numpy as np
import pytest
from mavlink_peers import free_udp_port, stop_group, wait_until
from pymavlink import mavutil

from agents.mavlink.mission import MissionItem
from agents.sitl import ErrorModel, SimulatedVehicle, SitlConfig, SitlError
from agents.sitl.mission_server import item_from_message

M = mavutil.mavlink
HOME = (58.5, 15.0, 100.0)
GCS_SYSID, GCS_COMPID = 255, 190
CUSTOM = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED  # DO_SET_MODE's param1: param2 (and param3) are the autopilot's
PX4 = {name: (main, sub) for name, (_base, main, sub) in mavutil.px4_map.items()}  # name → (main, sub) mode
COPTER = {name: number for number, name in mavutil.mode_mapping_acm.items()}  # ArduCopter's custom modes
PLANE = {name: number for number, name in mavutil.mode_mapping_apm.items()}  # ArduPlane's
QUIET = ErrorModel.perfect()


class Gcs:
    """A minimal pymavlink ground station on udpin, talking to one vehicle (sysid 1, compid 1)."""

    def __init__(self, port: int, target: int = 1):
        self.conn = mavutil.mavlink_connection(
            f"udpin:127.0.0.1:{port}", source_system=GCS_SYSID, source_component=GCS_COMPID
        )
        self.target = target

    def close(self) -> None:
        self.conn.close()

    def wait(self, types, timeout=10.0, condition=lambda m: True):
        types = [types] if isinstance(types, str) else list(types)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            msg = self.conn.recv_match(
                type=types, blocking=True, timeout=min(0.5, max(deadline - time.monotonic(), 0.01))
            )
            if msg is not None and msg.get_srcSystem() == self.target and condition(msg):
                return msg
        raise AssertionError(f"no {types} from sysid {self.target} within {timeout} s")

    def command(self, command, *params, target=None, timeout=5.0, attempts=3):
        """COMMAND_LONG → its COMMAND_ACK's result, resent with the confirmation count as a GCS does.

        Telemetry at a high speed-up can overrun this Python reader's socket buffer and drop the ACK."""
        p = list(params) + [0.0] * (7 - len(params))
        for confirmation in range(attempts):
            self.conn.mav.command_long_send(target or self.target, 1, command, confirmation, *p)
            try:
                return self.wait("COMMAND_ACK", timeout / attempts, lambda m: m.command == command).result
            except AssertionError:
                if confirmation == attempts - 1:
                    raise

    def upload(self, items, mission_type=M.MAV_MISSION_TYPE_MISSION):
        """MISSION_COUNT → answer each MISSION_REQUEST_INT → the final MISSION_ACK's type."""
        self.conn.mav.mission_count_send(self.target, 1, len(items), mission_type)
        while True:
            msg = self.wait(["MISSION_REQUEST_INT", "MISSION_ACK"], 5.0)
            if msg.get_type() == "MISSION_ACK":
                return msg.type
            it = items[msg.seq]
            self.conn.mav.mission_item_int_send(self.target, 1, it.seq, it.frame, it.command, it.current, it.autocontinue,
                                                it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z, mission_type)  # fmt: skip

    def download(self):
        self.conn.mav.mission_request_list_send(self.target, 1, M.MAV_MISSION_TYPE_MISSION)
        count = self.wait("MISSION_COUNT", 5.0).count
        items = []
        for seq in range(count):
            self.conn.mav.mission_request_int_send(self.target, 1, seq, M.MAV_MISSION_TYPE_MISSION)
            items.append(item_from_message(self.wait("MISSION_ITEM_INT", 5.0, lambda m, s=seq: m.seq == s)))
        self.conn.mav.mission_ack_send(self.target, 1, M.MAV_MISSION_ACCEPTED, M.MAV_MISSION_TYPE_MISSION)
        return items


def waypoint(
    seq, north_m, east_m, alt_m, frame=M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, command=M.MAV_CMD_NAV_WAYPOINT, param2=0.0
) -> MissionItem:
    lat = HOME[0] + north_m / 111_195.0
    lon = HOME[1] + east_m / (111_195.0 * math.cos(math.radians(HOME[0])))
    return MissionItem(
        seq=seq,
        command=command,
        frame=frame,
        x=round(lat * 1e7),
        y=round(lon * 1e7),
        z=alt_m,
        param2=param2,
        param4=float("nan"),
    )


SQUARE = [waypoint(0, 40, 0, 20), waypoint(1, 40, 40, 20), waypoint(2, 0, 40, 25), waypoint(3, 0, 0, 20)]


@pytest.fixture
def link():
    """A vehicle factory: start(**config) → (vehicle, gcs); everything started is stopped afterwards."""
    started = []

    def start(clock=time.monotonic, **fields):
        # This Python ground station reads every datagram; at a speed-up of 40 the default streams (10 Hz of
        # four telemetry messages, 50 Hz IMU, 20 Hz GNSS, all ×40) overrun its socket buffer and the kernel
        # drops datagrams, MISSION_ITEM_REACHED among them. Thinner streams here; tests of the rates opt in.
        fields.setdefault("raw_sensors", False)
        fields.setdefault("telemetry_rate_hz", 2.0)
        port = free_udp_port()
        gcs = Gcs(port)
        config = SitlConfig(
            connect=f"udpout:127.0.0.1:{port}", home_lat=HOME[0], home_lon=HOME[1], home_alt_m=HOME[2], **fields
        )
        vehicle = SimulatedVehicle(config, clock=clock)
        started.append((vehicle, gcs))
        vehicle.start()
        gcs.wait("HEARTBEAT", 5.0)
        return vehicle, gcs

    yield start
    for vehicle, gcs in started:
        vehicle.stop()
        gcs.close()


def px4_mode(hb) -> tuple[int, int]:
    return (hb.custom_mode >> 16) & 0xFF, (hb.custom_mode >> 24) & 0xFF


# --- heartbeats and modes -------------------------------------------------------------------------------


def test_px4_style_heartbeat_and_mode_changes(link):
    _vehicle, gcs = link(platform="rmax", autopilot="px4", speedup=10)
    hb = gcs.wait("HEARTBEAT")
    assert (hb.autopilot, hb.type) == (M.MAV_AUTOPILOT_PX4, M.MAV_TYPE_HELICOPTER)
    assert px4_mode(hb) == PX4["LOITER"]  # AUTO.LOITER (HOLD)
    assert hb.base_mode & CUSTOM and not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED  # custom modes, disarmed
    assert gcs.command(M.MAV_CMD_DO_SET_MODE, CUSTOM, *PX4["POSCTL"]) == M.MAV_RESULT_ACCEPTED
    assert px4_mode(gcs.wait("HEARTBEAT", condition=lambda m: px4_mode(m) != PX4["LOITER"])) == PX4["POSCTL"]
    assert gcs.command(M.MAV_CMD_DO_SET_MODE, CUSTOM, *PX4["LAND"]) == M.MAV_RESULT_ACCEPTED  # AUTO.LAND
    assert px4_mode(gcs.wait("HEARTBEAT", condition=lambda m: px4_mode(m) != PX4["POSCTL"])) == PX4["LAND"]
    assert gcs.command(M.MAV_CMD_DO_SET_MODE, CUSTOM, *PX4["MISSION"]) == M.MAV_RESULT_DENIED  # without a mission


@pytest.mark.parametrize(
    ("platform", "mav_type", "boot", "guided", "loiter"),
    [
        ("quad", M.MAV_TYPE_QUADROTOR, COPTER["STABILIZE"], COPTER["GUIDED"], COPTER["LOITER"]),
        ("techpod", M.MAV_TYPE_FIXED_WING, PLANE["MANUAL"], PLANE["GUIDED"], PLANE["LOITER"]),
    ],
)
def test_ardupilot_style_heartbeat_and_mode_numbers(link, platform, mav_type, boot, guided, loiter):
    _vehicle, gcs = link(platform=platform, autopilot="ardupilot", speedup=10)
    hb = gcs.wait("HEARTBEAT")
    assert (hb.autopilot, hb.type, hb.custom_mode) == (M.MAV_AUTOPILOT_ARDUPILOTMEGA, mav_type, boot)
    assert gcs.command(M.MAV_CMD_DO_SET_MODE, CUSTOM, guided) == M.MAV_RESULT_ACCEPTED
    assert gcs.wait("HEARTBEAT", condition=lambda m: m.custom_mode != boot).custom_mode == guided
    assert gcs.command(M.MAV_CMD_DO_SET_MODE, CUSTOM, loiter) == M.MAV_RESULT_ACCEPTED
    assert gcs.wait("HEARTBEAT", condition=lambda m: m.custom_mode != guided).custom_mode == loiter


# --- the mission protocol and a whole flight ----------------------------------------------------------------


def test_px4_flight_upload_download_arm_takeoff_mission_rtl_disarm(link):
    vehicle, gcs = link(platform="rmax", autopilot="px4", speedup=40, errors=QUIET)
    assert gcs.upload(SQUARE) == M.MAV_MISSION_ACCEPTED
    downloaded = gcs.download()
    assert [(i.seq, i.frame, i.command, i.x, i.y, i.z) for i in downloaded] == [
        (i.seq, i.frame, i.command, i.x, i.y, i.z) for i in SQUARE
    ]

    assert gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert gcs.wait("HEARTBEAT", condition=lambda m: m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
    take_off = (M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, float("nan"), 0, 0, HOME[2] + 15.0)  # to 15 m (PX4: param7 AMSL)
    assert gcs.command(*take_off) == M.MAV_RESULT_ACCEPTED
    gcs.wait("GLOBAL_POSITION_INT", 20.0, lambda m: m.relative_alt > 14_000)
    assert px4_mode(gcs.wait("HEARTBEAT", 10.0, lambda m: px4_mode(m) == PX4["LOITER"])) == PX4["LOITER"]  # hold

    assert gcs.command(M.MAV_CMD_MISSION_START, 0, 3) == M.MAV_RESULT_ACCEPTED
    reached = [gcs.wait("MISSION_ITEM_REACHED", 30.0).seq for _ in SQUARE]
    assert reached == [0, 1, 2, 3]
    # each one was reached inside the acceptance radius (checked on the simulator's truth)
    _times, track = vehicle.truth_geodetic()
    lat, lon, alt = track.lat, track.lon, track.alt_m
    for item in SQUARE:
        north = (lat - item.x * 1e-7) * 111_195.0
        east = (lon - item.y * 1e-7) * 111_195.0 * math.cos(math.radians(HOME[0]))
        close = np.hypot(north, east) < vehicle.config.acceptance_radius_m + 0.05
        assert np.any(close & (np.abs(alt - HOME[2] - item.z) < 1.0))

    # RTL: returns, lands, and PX4-style auto-disarms
    assert gcs.command(M.MAV_CMD_NAV_RETURN_TO_LAUNCH) == M.MAV_RESULT_ACCEPTED
    gcs.wait("EXTENDED_SYS_STATE", 60.0, lambda m: m.landed_state == M.MAV_LANDED_STATE_ON_GROUND)
    # disarm (accepted whether or not auto-disarm came first)
    assert gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0) == M.MAV_RESULT_ACCEPTED
    armed = M.MAV_MODE_FLAG_SAFETY_ARMED
    assert not gcs.wait("HEARTBEAT", 5.0, lambda m: not m.base_mode & armed).base_mode & armed
    position = gcs.wait("GLOBAL_POSITION_INT")
    assert abs(position.lat - HOME[0] * 1e7) < 30 and abs(position.lon - HOME[1] * 1e7) < 60  # home again (< 0.4 m)


def test_ardupilot_copter_takes_off_in_guided_and_flies_auto(link):
    vehicle, gcs = link(platform="quad", autopilot="ardupilot", speedup=40, errors=QUIET)
    # ArduPilot's convention: seq 0 is home. Whatever is uploaded there is stored as home and never flown.
    elsewhere = waypoint(0, -60, -60, 20)
    mission = [elsewhere] + [waypoint(seq, n, e, alt) for seq, n, e, alt in ((1, 40, 0, 20), (2, 40, 40, 20))]
    assert gcs.upload(mission) == M.MAV_MISSION_ACCEPTED
    downloaded = gcs.download()
    home = (0, M.MAV_CMD_NAV_WAYPOINT, round(HOME[0] * 1e7), round(HOME[1] * 1e7), HOME[2])  # altitude AMSL
    assert [(i.seq, i.command, i.x, i.y, i.z) for i in downloaded] == [home] + [
        (i.seq, i.command, i.x, i.y, i.z) for i in mission[1:]
    ]
    current = gcs.wait("MISSION_CURRENT", condition=lambda m: m.total != 0xFFFF)
    # starts at 1; home not counted
    assert (current.seq, current.total, current.mission_state) == (1, 2, M.MISSION_STATE_NOT_STARTED)
    take_off = (M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10.0)  # ArduPilot: param7 is above home
    assert gcs.command(*take_off) == M.MAV_RESULT_DENIED  # disarmed
    assert gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert gcs.command(*take_off) == M.MAV_RESULT_FAILED  # not in GUIDED: failed, as ArduCopter does
    assert gcs.command(M.MAV_CMD_DO_SET_MODE, CUSTOM, COPTER["GUIDED"]) == M.MAV_RESULT_ACCEPTED
    assert gcs.command(*take_off) == M.MAV_RESULT_ACCEPTED
    gcs.wait("GLOBAL_POSITION_INT", 20.0, lambda m: m.relative_alt > 9_000)
    assert gcs.command(M.MAV_CMD_DO_SET_MODE, CUSTOM, COPTER["AUTO"]) == M.MAV_RESULT_ACCEPTED
    assert [gcs.wait("MISSION_ITEM_REACHED", 30.0).seq for _ in range(2)] == [1, 2]
    done = gcs.wait("MISSION_CURRENT", 10.0, lambda m: m.mission_state == M.MISSION_STATE_COMPLETE)
    assert (done.seq, done.total, done.mission_mode) == (2, 2, 1)  # mission_mode 1: in mission mode (no enum)
    _, track = vehicle.truth_geodetic()
    lat, lon = track.lat, track.lon
    north = (lat - elsewhere.x * 1e-7) * 111_195.0
    east = (lon - elsewhere.y * 1e-7) * 111_195.0 * math.cos(math.radians(HOME[0]))
    assert np.hypot(north, east).min() > 50.0  # it never went to what was uploaded at seq 0


def test_fixed_wing_reaches_every_item_within_its_turn_radius_and_never_stalls(link):
    vehicle, gcs = link(platform="techpod", autopilot="px4", speedup=60, errors=QUIET)
    mission = [
        waypoint(0, 0, 0, 40, command=M.MAV_CMD_NAV_TAKEOFF),
        waypoint(1, 250, 0, 40),
        waypoint(2, 250, 250, 50),
        waypoint(3, 0, 250, 50),
    ]
    mission[0] = MissionItem(
        seq=0,
        command=M.MAV_CMD_NAV_TAKEOFF,
        frame=M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
        x=0,
        y=0,
        z=40.0,
        param4=float("nan"),
    )  # take off here to 40 m
    assert gcs.upload(mission) == M.MAV_MISSION_ACCEPTED
    assert gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert gcs.command(M.MAV_CMD_MISSION_START) == M.MAV_RESULT_ACCEPTED
    assert [gcs.wait("MISSION_ITEM_REACHED", 30.0).seq for _ in mission] == [0, 1, 2, 3]
    speeds = []
    for _ in range(20):  # it loiters after the last item: still flying at or above its stall margin
        sim = gcs.wait("SIM_STATE")
        speeds.append(math.hypot(sim.vn, sim.ve))
    assert min(speeds) >= vehicle.model.min_speed_mps - 0.01
    trajectory = vehicle.truth
    assert trajectory.translations[:, 2].max() > 39.0  # it climbed (ENU up)
    _, track = vehicle.truth_geodetic()
    lat, lon = track.lat, track.lon
    for item in mission[1:]:  # each waypoint was passed within the turn radius (its acceptance radius)
        north = (lat - item.x * 1e-7) * 111_195.0
        east = (lon - item.y * 1e-7) * 111_195.0 * math.cos(math.radians(HOME[0]))
        assert np.hypot(north, east).min() <= vehicle.model.min_turn_radius_m


def test_upload_retries_a_lost_request_then_gives_up(link):
    vehicle, gcs = link(speedup=10, protocol_timeout_s=0.2, protocol_retries=2)
    gcs.conn.mav.mission_count_send(1, 1, 2, M.MAV_MISSION_TYPE_MISSION)
    first = gcs.wait("MISSION_REQUEST_INT")
    again = gcs.wait("MISSION_REQUEST_INT")  # ignored the first: the vehicle asks again after its timeout
    assert first.seq == again.seq == 0
    it = SQUARE[0]
    gcs.conn.mav.mission_item_int_send(
        1, 1, 0, it.frame, it.command, 0, 1, 0, 0, 0, it.param4, it.x, it.y, it.z, M.MAV_MISSION_TYPE_MISSION
    )
    assert gcs.wait("MISSION_REQUEST_INT", condition=lambda m: m.seq == 1).seq == 1
    ack = gcs.wait("MISSION_ACK", 5.0)  # never answered: cancelled after the retries
    assert ack.type == M.MAV_MISSION_OPERATION_CANCELLED
    assert vehicle.mission == []


def test_clear_all_empties_the_mission(link):
    _vehicle, gcs = link(speedup=10)
    assert gcs.upload(SQUARE) == M.MAV_MISSION_ACCEPTED
    gcs.conn.mav.mission_clear_all_send(1, 1, M.MAV_MISSION_TYPE_MISSION)
    assert gcs.wait("MISSION_ACK").type == M.MAV_MISSION_ACCEPTED
    assert gcs.download() == []


# --- refusals ---------------------------------------------------------------------------------------------


def test_bad_commands_and_items_are_refused_with_a_reason(link):
    vehicle, gcs = link(speedup=10)
    take_off = (M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, float("nan"), 0, 0, 120.0)
    assert gcs.command(*take_off) == M.MAV_RESULT_DENIED  # take off while disarmed
    assert gcs.command(M.MAV_CMD_MISSION_START) == M.MAV_RESULT_DENIED  # start with no mission
    assert gcs.command(M.MAV_CMD_NAV_RETURN_TO_LAUNCH) == M.MAV_RESULT_DENIED  # RTL while disarmed
    assert gcs.command(M.MAV_CMD_USER_1) == M.MAV_RESULT_UNSUPPORTED  # a command it does not know
    offboard = PX4["OFFBOARD"]  # not simulated
    assert gcs.command(M.MAV_CMD_DO_SET_MODE, CUSTOM, *offboard) == M.MAV_RESULT_UNSUPPORTED
    assert gcs.command(M.MAV_CMD_REQUEST_MESSAGE, 9999) == M.MAV_RESULT_UNSUPPORTED  # an unknown message
    bad_frame = [waypoint(0, 10, 0, 20, frame=M.MAV_FRAME_LOCAL_NED)]
    assert gcs.upload(bad_frame) == M.MAV_MISSION_UNSUPPORTED_FRAME
    bad_command = [waypoint(0, 10, 0, 20, command=M.MAV_CMD_DO_SET_SERVO)]
    assert gcs.upload(bad_command) == M.MAV_MISSION_UNSUPPORTED
    assert vehicle.mission == []
    # in the air, a plain disarm is refused (force needs param2 = 21196)
    assert gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert gcs.command(M.MAV_CMD_DO_SET_MODE, CUSTOM, *PX4["TAKEOFF"]) == M.MAV_RESULT_ACCEPTED  # AUTO.TAKEOFF
    gcs.wait("GLOBAL_POSITION_INT", 20.0, lambda m: m.relative_alt > 3_000)
    assert gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0) == M.MAV_RESULT_DENIED
    assert vehicle.state.armed


def test_messages_for_another_system_are_ignored(link):
    vehicle, gcs = link(speedup=10)
    gcs.conn.mav.command_long_send(7, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)  # arm sysid 7
    with pytest.raises(AssertionError):
        gcs.wait("COMMAND_ACK", 1.0)
    assert not vehicle.state.armed and vehicle.counters["ignored_other_target"] >= 1


def test_autopilot_version_and_parameters_answer_requests(link):
    vehicle, gcs = link(speedup=10)
    assert gcs.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == M.MAV_RESULT_ACCEPTED
    version = gcs.wait("AUTOPILOT_VERSION")
    assert version.capabilities & M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    assert version.capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    gcs.conn.mav.param_request_read_send(1, 1, b"MIS_TAKEOFF_ALT", -1)
    assert gcs.wait("PARAM_VALUE").param_value == pytest.approx(vehicle.config.takeoff_alt_m)
    gcs.conn.mav.param_set_send(1, 1, b"MIS_TAKEOFF_ALT", 7.0, M.MAV_PARAM_TYPE_REAL32)
    assert gcs.wait("PARAM_VALUE", condition=lambda m: m.param_id == "MIS_TAKEOFF_ALT").param_value == 7.0
    assert gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert gcs.command(M.MAV_CMD_NAV_TAKEOFF) == M.MAV_RESULT_ACCEPTED  # no altitude given: MIS_TAKEOFF_ALT
    gcs.wait("HEARTBEAT", 20.0, lambda m: px4_mode(m) == PX4["LOITER"])  # the take-off ended in HOLD
    assert vehicle.state.altitude_m == pytest.approx(7.0, abs=1.1)


# --- what ground stations expect (issue 10) -----------------------------------------------------------------


def int_param(msg) -> int:
    """An INT32 PARAM_VALUE's value as PX4 encodes it: the integer's bytes copied into the float."""
    return struct.unpack("<i", struct.pack("<f", msg.param_value))[0]


def test_sys_status_reports_the_prearm_check_healthy_exactly_when_arming_would_succeed(link):
    _vehicle, gcs = link(platform="quad", autopilot="ardupilot", speedup=10)

    def prearm_healthy() -> bool:
        status = gcs.wait("SYS_STATUS")
        assert status.onboard_control_sensors_present & M.MAV_SYS_STATUS_PREARM_CHECK
        assert status.onboard_control_sensors_enabled & M.MAV_SYS_STATUS_PREARM_CHECK
        return bool(status.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK)

    assert prearm_healthy()  # STABILIZE, full battery: armable
    copter = {name: number for number, name in mavutil.mode_mapping_acm.items()}
    assert (
        gcs.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, copter["LAND"]) == M.MAV_RESULT_ACCEPTED
    )
    gcs.wait("HEARTBEAT", condition=lambda m: m.custom_mode == copter["LAND"])
    gcs.wait("SYS_STATUS")  # (one sent before the mode change may be in flight)
    assert not prearm_healthy()  # ArduPilot does not arm in LAND ...
    assert gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_DENIED  # ... and says so
    assert (
        gcs.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, copter["STABILIZE"])
        == M.MAV_RESULT_ACCEPTED
    )
    gcs.wait("HEARTBEAT", condition=lambda m: m.custom_mode == copter["STABILIZE"])
    gcs.wait("SYS_STATUS")
    assert prearm_healthy()
    assert gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED


def test_a_refused_param_set_is_answered_with_the_value_in_force(link):
    vehicle, gcs = link(speedup=10, sysid=1)

    def param_set(name: bytes, value: float, param_type=M.MAV_PARAM_TYPE_REAL32):
        gcs.conn.mav.param_set_send(1, 1, name, value, param_type)
        return gcs.wait("PARAM_VALUE", 5.0, lambda m: m.param_id == name.decode())

    radius = vehicle.config.acceptance_radius_m
    for refused in (float("nan"), -5.0, 0.0, 5000.0):  # NaN, below and above NAV_ACC_RAD's range
        assert param_set(b"NAV_ACC_RAD", refused).param_value == pytest.approx(radius)
    assert param_set(b"NAV_ACC_RAD", 3.5).param_value == pytest.approx(3.5)  # a value in range is taken
    assert param_set(b"MPC_XY_CRUISE", 99.0).param_value == pytest.approx(vehicle.model.cruise_speed_mps)  # > max
    # MAV_SYS_ID: an INT32 (PX4's bytewise encoding), read-only here: a set reads back the vehicle's sysid
    gcs.conn.mav.param_request_read_send(1, 1, b"MAV_SYS_ID", -1)
    sysid = gcs.wait("PARAM_VALUE", 5.0, lambda m: m.param_id == "MAV_SYS_ID")
    assert sysid.param_type == M.MAV_PARAM_TYPE_INT32 and int_param(sysid) == 1
    assert (
        int_param(param_set(b"MAV_SYS_ID", struct.unpack("<f", struct.pack("<i", 7))[0], M.MAV_PARAM_TYPE_INT32)) == 1
    )
    gcs.conn.mav.param_request_list_send(1, 1)
    listed = {m.param_id: m.param_type for m in (gcs.wait("PARAM_VALUE", 5.0) for _ in range(5))}
    assert listed["MAV_SYS_ID"] == M.MAV_PARAM_TYPE_INT32 and listed["NAV_ACC_RAD"] == M.MAV_PARAM_TYPE_REAL32
    gcs.conn.mav.param_set_send(1, 1, b"NO_SUCH_PARAM", 1.0, M.MAV_PARAM_TYPE_REAL32)  # unknown: no answer, as PX4
    with pytest.raises(AssertionError):
        gcs.wait("PARAM_VALUE", 1.0, lambda m: m.param_id == "NO_SUCH_PARAM")
    # the capability that says how integers travel
    assert gcs.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == M.MAV_RESULT_ACCEPTED
    assert gcs.wait("AUTOPILOT_VERSION").capabilities & M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE


def test_ardupilot_sends_its_sysid_as_a_cast_int16(link):
    _vehicle, gcs = link(platform="quad", autopilot="ardupilot", speedup=10)
    gcs.conn.mav.param_request_read_send(1, 1, b"SYSID_THISMAV", -1)
    sysid = gcs.wait("PARAM_VALUE", 5.0, lambda m: m.param_id == "SYSID_THISMAV")
    assert sysid.param_type == M.MAV_PARAM_TYPE_INT16 and sysid.param_value == 1.0  # ArduPilot casts (C_CAST)
    gcs.conn.mav.param_set_send(1, 1, b"WPNAV_SPEED", float("nan"), M.MAV_PARAM_TYPE_REAL32)
    assert gcs.wait("PARAM_VALUE", 5.0, lambda m: m.param_id == "WPNAV_SPEED").param_value == pytest.approx(
        500.0
    )  # cm/s
    assert gcs.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == M.MAV_RESULT_ACCEPTED
    assert gcs.wait("AUTOPILOT_VERSION").capabilities & M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST


def test_vfr_hud_streams_at_4_hz_and_reads_the_flight(link):
    rate = SitlConfig().vfr_hud_rate_hz
    assert rate == 4.0  # the default, as PX4 and ArduPilot stream it
    vehicle, gcs = link(platform="rmax", speedup=10, errors=QUIET, vfr_hud_rate_hz=rate)
    # the rate, in simulated time: VFR_HUDs between two GLOBAL_POSITION_INTs (2 Hz here, time-stamped)
    first = gcs.wait("GLOBAL_POSITION_INT")
    huds, last = [], None
    while last is None or last.time_boot_ms - first.time_boot_ms < 5000:
        msg = gcs.wait(["VFR_HUD", "GLOBAL_POSITION_INT"])
        if msg.get_type() == "VFR_HUD":
            huds.append(msg)
        else:
            last = msg
    span_s = (last.time_boot_ms - first.time_boot_ms) / 1000.0
    assert len(huds) / span_s == pytest.approx(rate, abs=0.5)
    hud = huds[-1]  # on the ground, disarmed
    assert hud.throttle == 0 and hud.groundspeed < 0.1 and hud.alt == pytest.approx(HOME[2], abs=0.1)
    # climbing, then flying north at cruise speed
    assert gcs.upload([waypoint(0, 120, 0, 15)]) == M.MAV_MISSION_ACCEPTED
    assert gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert gcs.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, float("nan"), 0, 0, HOME[2] + 15.0) == M.MAV_RESULT_ACCEPTED
    climbing = gcs.wait("VFR_HUD", 20.0, lambda m: m.climb > 1.0)
    assert climbing.throttle > 0 and HOME[2] < climbing.alt < HOME[2] + 15.0
    gcs.wait("GLOBAL_POSITION_INT", 20.0, lambda m: m.relative_alt > 14_000)
    assert gcs.command(M.MAV_CMD_MISSION_START) == M.MAV_RESULT_ACCEPTED
    cruise = vehicle.model.cruise_speed_mps
    cruising = gcs.wait("VFR_HUD", 30.0, lambda m: m.groundspeed > cruise - 0.2)  # (after accelerating)
    assert cruising.groundspeed < cruise + 0.2 and cruising.airspeed == pytest.approx(cruising.groundspeed)
    assert min(cruising.heading, 360 - cruising.heading) <= 5  # north
    assert abs(cruising.climb) < 0.5 and cruising.alt == pytest.approx(HOME[2] + 15.0, abs=1.0)


def test_vfr_hud_is_requestable_and_its_interval_settable(link):
    _vehicle, gcs = link(speedup=10)
    assert gcs.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_VFR_HUD, -1) == M.MAV_RESULT_ACCEPTED  # off
    time.sleep(0.3)
    while gcs.conn.recv_match(type="VFR_HUD", blocking=False) is not None:  # drain what was sent before
        pass
    with pytest.raises(AssertionError):
        gcs.wait("VFR_HUD", 1.0)  # 10 simulated seconds: none
    assert gcs.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_VFR_HUD) == M.MAV_RESULT_ACCEPTED
    assert gcs.wait("VFR_HUD", 2.0).alt == pytest.approx(HOME[2], abs=10.0)  # the one asked for
    assert gcs.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_VFR_HUD, 0) == M.MAV_RESULT_ACCEPTED  # default
    gcs.wait("VFR_HUD", 2.0)


def test_request_protocol_version_is_acked_then_answered(link):
    from agents.mavlink.protocol_version import MSG_ID, register

    _vehicle, gcs = link(speedup=10)
    register(gcs.conn.mav)  # pymavlink 2.4.50 no longer knows PROTOCOL_VERSION: teach this ground station
    # the ACK comes first: waiting for it discards anything else, so a PROTOCOL_VERSION before it would be lost
    assert gcs.command(M.MAV_CMD_REQUEST_PROTOCOL_VERSION, 1) == M.MAV_RESULT_ACCEPTED
    answer = gcs.wait("PROTOCOL_VERSION", 5.0)
    assert (answer.version, answer.min_version, answer.max_version) == (200, 100, 200)
    assert gcs.command(M.MAV_CMD_REQUEST_MESSAGE, MSG_ID) == M.MAV_RESULT_ACCEPTED  # the newer way to ask
    assert gcs.wait("PROTOCOL_VERSION", 5.0).max_version == 200


FLAGS = {"C": M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, "A": M.MAV_MODE_FLAG_AUTO_ENABLED,
         "G": M.MAV_MODE_FLAG_GUIDED_ENABLED, "S": M.MAV_MODE_FLAG_STABILIZE_ENABLED,
         "M": M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED, "ARMED": M.MAV_MODE_FLAG_SAFETY_ARMED}  # fmt: skip


def flags(*names: str) -> int:
    return sum(FLAGS[n] for n in names)


@pytest.mark.parametrize(
    ("platform", "autopilot", "modes"),
    [  # (DO_SET_MODE param2, param3) → the base_mode the autopilot's own code sends in that mode
        ("rmax", "px4", [(PX4["LOITER"], flags("C", "A", "G", "S")),  # AUTO.LOITER (boot)
                         (PX4["POSCTL"], flags("C", "M", "S", "G")),
                         (PX4["RTL"], flags("C", "A", "G", "S")),  # AUTO.RTL
                         (PX4["LAND"], flags("C", "A", "G", "S"))]),  # AUTO.LAND
        ("quad", "ardupilot", [((COPTER["STABILIZE"], 0), flags("C", "S", "M")),  # (boot): never AUTO on ArduPilot
                               ((COPTER["GUIDED"], 0), flags("C", "S", "M", "G")),
                               ((COPTER["LAND"], 0), flags("C", "S", "M")),
                               ((COPTER["LOITER"], 0), flags("C", "S", "M", "G"))]),
        ("techpod", "ardupilot", [((PLANE["MANUAL"], 0), flags("C", "S", "M")),  # (boot)
                                  ((PLANE["RTL"], 0), flags("C", "S", "M", "G")),
                                  ((PLANE["LOITER"], 0), flags("C", "S", "M", "G"))]),  # (armable: RTL is not)
    ],
)  # fmt: skip
def test_heartbeat_base_mode_is_the_autopilots_for_each_mode(link, platform, autopilot, modes):
    _vehicle, gcs = link(platform=platform, autopilot=autopilot, speedup=10)

    def custom(p2, p3) -> int:
        return (p2 << 16 | p3 << 24) if autopilot == "px4" else p2

    for (p2, p3), base in modes:
        if gcs.wait("HEARTBEAT").custom_mode != custom(p2, p3):
            assert (
                gcs.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, p2, p3) == M.MAV_RESULT_ACCEPTED
            )
        hb = gcs.wait("HEARTBEAT", condition=lambda m, c=custom(p2, p3): m.custom_mode == c)
        assert hb.base_mode == base, f"mode {(p2, p3)}: base_mode {hb.base_mode:#x}, the autopilot sends {base:#x}"
    assert gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    armed = gcs.wait("HEARTBEAT", condition=lambda m: m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
    assert armed.base_mode == modes[-1][1] | FLAGS["ARMED"]


def test_base_mode_of_the_manual_modes_the_sitl_does_not_fly():
    from agents.mavlink.modes import base_mode_of

    # PX4 stabilises MANUAL on rotorcraft only; ArduPlane's MANUAL still says STABILIZE (its training-mode test)
    assert base_mode_of("px4", M.MAV_TYPE_FIXED_WING, "MANUAL", False) == flags("C", "M")
    assert base_mode_of("px4", M.MAV_TYPE_QUADROTOR, "MANUAL", True) == flags("C", "M", "S", "ARMED")
    assert base_mode_of("px4", M.MAV_TYPE_QUADROTOR, "ALTCTL", False) == flags("C", "M", "S")
    assert base_mode_of("px4", M.MAV_TYPE_QUADROTOR, "OFFBOARD", False) == flags("C", "A", "G", "S")
    assert base_mode_of("ardupilot", M.MAV_TYPE_FIXED_WING, "FBWA", False) == flags("C", "S", "M")
    assert base_mode_of("ardupilot", M.MAV_TYPE_FIXED_WING, "INITIALISING", True) == flags("C")


# --- truth vs estimate --------------------------------------------------------------------------------------


def test_reported_position_and_attitude_differ_from_the_truth_by_the_configured_bias(link):
    bias = (3.0, -2.0, 1.5)
    attitude_bias = (0.01, -0.02, 0.015)
    errors = ErrorModel(gnss_bias_m=bias, attitude_bias_rad=attitude_bias, gnss_walk_m=0.0, position_noise_m=0.01,
                        attitude_noise_rad=0.0, velocity_noise_mps=0.0, seed=3)  # fmt: skip
    _vehicle, gcs = link(speedup=10, errors=errors)  # on the ground, still: truth is constant
    truth = gcs.wait("SIM_STATE")
    local = np.array([[m.x, m.y, m.z] for m in (gcs.wait("LOCAL_POSITION_NED") for _ in range(10))])
    assert np.allclose(local.mean(axis=0), bias, atol=0.02)  # the truth is home, (0, 0, 0)
    globals_ = [gcs.wait("GLOBAL_POSITION_INT") for _ in range(10)]
    north = np.mean([(m.lat * 1e-7 - truth.lat) for m in globals_]) * 111_195.0
    east = np.mean([(m.lon * 1e-7 - truth.lon) for m in globals_]) * 111_195.0 * math.cos(math.radians(HOME[0]))
    down = -np.mean([m.alt * 1e-3 - truth.alt for m in globals_])
    assert np.allclose([north, east, down], bias, atol=0.05)
    # the attitude: R_est = R_true · R_bias
    from agents.platforms import euler_from_quat_ned, quat_from_euler_ned
    from mapping.pose import quat_conjugate, quat_multiply

    estimate = gcs.wait("ATTITUDE_QUATERNION")
    truth = gcs.wait("SIM_STATE")
    q_true = np.array([truth.q1, truth.q2, truth.q3, truth.q4])
    q_est = np.array([estimate.q1, estimate.q2, estimate.q3, estimate.q4])
    relative = quat_multiply(quat_conjugate(q_true), q_est)
    assert np.allclose(euler_from_quat_ned(relative), attitude_bias, atol=1e-4)
    assert np.allclose(quat_from_euler_ned(*attitude_bias), relative * np.sign(relative[0]), atol=1e-4)


def test_a_resent_command_gets_the_first_result_again_and_does_not_run_twice(link):
    vehicle, gcs = link(platform="quad", autopilot="px4", speedup=10, errors=QUIET)
    arm, rtl = M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_CMD_NAV_RETURN_TO_LAUNCH
    gcs.conn.mav.command_long_send(1, 1, arm, 0, 1, 0, 0, 0, 0, 0, 0)  # arm
    assert gcs.wait("COMMAND_ACK", 5.0, lambda m: m.command == arm).result == M.MAV_RESULT_ACCEPTED
    gcs.conn.mav.command_long_send(1, 1, arm, 0, 0, 0, 0, 0, 0, 0, 0)  # disarm on the ground: runs
    assert gcs.wait("COMMAND_ACK", 5.0, lambda m: m.command == arm).result == M.MAV_RESULT_ACCEPTED
    # the same disarm again as a resend (its ACK "lost"): answered, not run; a fresh arm would run
    gcs.conn.mav.command_long_send(1, 1, arm, 1, 0, 0, 0, 0, 0, 0, 0)
    assert gcs.wait("COMMAND_ACK", 5.0, lambda m: m.command == arm).result == M.MAV_RESULT_ACCEPTED
    assert vehicle.counters["commands_resent"] == 1 and vehicle.counters["commands"] == 2
    # a resend that does not match the last command is a new command
    gcs.conn.mav.command_long_send(1, 1, rtl, 1, 0, 0, 0, 0, 0, 0, 0)  # RTL while disarmed
    assert gcs.wait("COMMAND_ACK", 5.0, lambda m: m.command == rtl).result == M.MAV_RESULT_DENIED
    assert vehicle.counters["commands"] == 3


def test_raw_sensors_stream_at_their_rates_in_simulated_time(link):
    _vehicle, gcs = link(speedup=10, raw_sensors=True)
    imu = [gcs.wait("HIGHRES_IMU") for _ in range(26)]
    gps = [gcs.wait("GPS_RAW_INT") for _ in range(11)]
    assert np.median(np.diff([m.time_usec for m in imu])) == pytest.approx(20_000, abs=1)  # 50 Hz
    assert np.median(np.diff([m.time_usec for m in gps])) == pytest.approx(50_000, abs=1)  # 20 Hz
    accel = np.array([[m.xacc, m.yacc, m.zacc] for m in imu])
    assert accel[:, 2].mean() == pytest.approx(-9.80665, abs=0.2)  # specific force at rest: (0, 0, -g)
    assert all(m.fix_type == M.GPS_FIX_TYPE_3D_FIX for m in gps)


# --- time ---------------------------------------------------------------------------------------------------


PATIENT = (20.0, 0.01)  # wait_until's (timeout_s, step_s): a generous bound, the vehicle thread may be slow under load


class FakeClock:
    """A wall clock that only moves when the test says so."""

    def __init__(self, start: float = 1000.0) -> None:
        self.now = start
        self.reads = 0  # how often the vehicle has looked at it

    def __call__(self) -> float:
        self.reads += 1
        return self.now


@pytest.mark.parametrize("speedup", [1.0, 25.0])
def test_speedup_runs_simulated_time_at_speedup_times_the_wall_clock(link, speedup):
    clock = FakeClock()
    # (few streams, so a quarter clock second of 25× traffic fits the ground station's socket buffer)
    vehicle, gcs = link(speedup=speedup, clock=clock, raw_sensors=False, telemetry_rate_hz=2.0)
    dt = 1.0 / vehicle.config.physics_rate_hz
    assert vehicle.time_s <= dt + 1e-9  # the clock stands still: so does the vehicle (one step ahead at most)
    wall, latest_ms = 0.0, gcs.wait("GLOBAL_POSITION_INT").time_boot_ms
    for _ in range(8):  # K = 2 s of the fake clock, in quarter seconds
        clock.now += 0.25
        wall += 0.25
        assert wait_until(lambda w=wall: vehicle.time_s >= w * speedup - 1e-6, *PATIENT)
        assert vehicle.time_s <= wall * speedup + dt + 1e-6  # caught up, and does not race ahead
        # and the messages carry that simulated time (the telemetry runs at 2 Hz of it)
        if latest_ms < 1000 * (wall * speedup - 0.5):
            latest_ms = gcs.wait(
                "GLOBAL_POSITION_INT", condition=lambda m, w=wall: m.time_boot_ms >= 1000 * (w * speedup - 0.5)
            ).time_boot_ms
        assert latest_ms / 1000.0 == pytest.approx(wall * speedup, abs=0.51)
    assert vehicle.time_s == pytest.approx(2.0 * speedup, abs=dt + 1e-6)  # K × speedup simulated seconds
    # A vehicle more than a clock second behind lets simulated time slip instead of racing to catch up.
    before = vehicle.time_s
    clock.now += 30.0
    assert wait_until(lambda: vehicle.time_s > before, *PATIENT)
    # The loop reads the clock once after its step (where it lets time slip) and again while it waits: two more
    # reads mean the slip is taken, so the next quarter second is not swallowed by it.
    seen = clock.reads
    assert wait_until(lambda: clock.reads >= seen + 2, *PATIENT)
    clock.now += 0.25
    assert wait_until(lambda: vehicle.time_s >= before + 0.25 * speedup, *PATIENT)
    assert vehicle.time_s < before + 0.25 * speedup + 3 * dt + 1e-6  # the 30 s jump was not replayed


# --- config and the CLI ---------------------------------------------------------------------------------------


def test_bad_configs_name_the_field():
    with pytest.raises(SitlError, match="connect"):
        SitlConfig.make(connect="udp-out:localhost")
    with pytest.raises(SitlError, match="speedup"):
        SitlConfig.make(speedup=0)
    with pytest.raises(SitlError, match="signing_key_hex"):
        SitlConfig.make(signing_key_hex="abc")


@pytest.fixture
def sitl_process():
    """Start `skyfuse sitl ...` in its own process group; SIGTERM the group at the end, then kill."""
    procs = []

    def start(*args):
        cmd = [str(Path(sys.executable).parent / "skyfuse"), "sitl", *args]  # the installed entry point
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
        procs.append(proc)
        return proc

    yield start
    for proc in procs:
        stop_group(proc)


def test_skyfuse_sitl_cli_flies_prints_state_changes_and_stops_on_sigterm(sitl_process):
    port = free_udp_port()
    gcs = Gcs(port, target=4)
    try:
        proc = sitl_process("--platform", "quad", "--sysid", "4", "--mavlink", f"udpout:127.0.0.1:{port}", "--speedup", "20",
                            "--autopilot", "ardupilot", "--home", "58.4,15.6,90", "--gnss-bias", "2,-1,0.5")  # fmt: skip
        hb = gcs.wait("HEARTBEAT", 10.0)
        assert hb.autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA and hb.custom_mode == COPTER["STABILIZE"]
        home = gcs.wait("HOME_POSITION", 10.0)
        assert (home.latitude, home.longitude, home.altitude) == (584_000_000, 156_000_000, 90_000)
        truth, local = gcs.wait("SIM_STATE"), gcs.wait("LOCAL_POSITION_NED")
        assert abs(truth.lat_int - 584_000_000) < 2 and np.allclose([local.x, local.y, local.z], [2, -1, 0.5], atol=0.5)
        assert gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
        assert gcs.command(M.MAV_CMD_DO_SET_MODE, CUSTOM, COPTER["GUIDED"]) == M.MAV_RESULT_ACCEPTED
        os.killpg(proc.pid, signal.SIGTERM)
        out, err = proc.communicate(timeout=10)
    finally:
        gcs.close()
    assert proc.returncode == 0, err
    lines = out.splitlines()
    assert any(line.endswith("] armed") for line in lines)
    assert any(line.endswith("] mode GUIDED") for line in lines)
    assert lines[-1].startswith("stopped at t=")


def test_skyfuse_sitl_cli_refuses_bad_flags_without_a_traceback(sitl_process):
    # a value typer's choices refuse is bad usage (2); one the config or the flag's parser refuses, bad input (1)
    for args, words, code in [(("--mavlink", "serial"), "--mavlink", 1), (("--platform", "zeppelin"), "--platform", 2),
                              (("--home", "58,15"), "--home", 1), (("--gnss-bias", "1,x,2"), "--gnss-bias", 1)]:  # fmt: skip
        proc = sitl_process(*args)
        _out, err = proc.communicate(timeout=20)
        assert proc.returncode == code, err
        assert words in err and "Traceback" not in err


# --- the error model (in-process, as the estimation consumes it) ---------------------------------------------


def test_per_vehicle_errors_are_a_few_metres_and_about_a_hundredth_of_a_radian():
    models = [ErrorModel.per_vehicle(sysid) for sysid in range(1, 21)]
    horizontal = np.array([math.hypot(*m.gnss_bias_m[:2]) for m in models])
    assert np.all((horizontal >= 2.0) & (horizontal <= 4.0))
    attitude = np.abs(np.array([m.attitude_bias_rad for m in models]))
    assert 0.003 < attitude.mean() < 0.02
    assert ErrorModel.per_vehicle(5) == ErrorModel.per_vehicle(5) and ErrorModel.per_vehicle(
        5
    ) != ErrorModel.per_vehicle(6)


def test_gnss_measurements_carry_the_bias_and_the_white_noise_at_the_fix_rate():
    from agents.sitl.errors import gnss_measurements

    model = ErrorModel(gnss_bias_m=(2.0, -3.0, 1.0), gnss_walk_m=0.0, gnss_noise_m=0.5, gnss_noise_vertical_m=1.0)
    times = np.linspace(0.0, 100.0, 501)
    truth = np.column_stack([5.0 * times, np.zeros_like(times), -20.0 * np.ones_like(times)])
    fix_times, fixes, sigma = gnss_measurements(truth, times, model, np.random.default_rng(1))
    assert len(fix_times) == 2001 and np.allclose(np.diff(fix_times), 0.05)
    error = fixes - np.column_stack([5.0 * fix_times, np.zeros_like(fix_times), -20.0 * np.ones_like(fix_times)])
    assert np.allclose(error.mean(axis=0), model.gnss_bias_m, atol=0.1)
    assert np.allclose(error.std(axis=0), [0.5, 0.5, 1.0], rtol=0.1)
    assert np.allclose(sigma, [0.5, 0.5, 1.0])


def test_imu_measurements_of_a_level_turn_read_its_rate_and_centripetal_force():
    from agents.platforms import quat_from_euler_ned
    from agents.sitl.errors import imu_measurements

    radius, speed = 40.0, 12.0
    omega = speed / radius
    times = np.arange(0.0, 20.0, 0.02)
    positions = np.column_stack(
        [radius * np.sin(omega * times), radius * (1 - np.cos(omega * times)), np.full_like(times, -30.0)]
    )
    quats = np.array([quat_from_euler_ned(0.0, 0.0, omega * t) for t in times])  # nose along the track, wings level
    _, gyro, accel = imu_measurements(times, positions, quats, ErrorModel.perfect(), np.random.default_rng(0))
    inner = slice(2, -2)
    assert np.allclose(gyro[inner], [0.0, 0.0, omega], atol=1e-6)
    assert np.allclose(accel[inner], [0.0, speed * omega, -9.80665], atol=1e-3)  # to the right, toward the centre


def test_the_truth_trajectory_samples_back_to_ned(link):
    from agents.sitl.errors import sample_truth_ned

    vehicle, gcs = link(platform="quad", speedup=40, errors=QUIET)
    assert gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    take_off = (M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, float("nan"), 0, 0, HOME[2] + 12.0)
    assert gcs.command(*take_off) == M.MAV_RESULT_ACCEPTED
    gcs.wait("GLOBAL_POSITION_INT", 20.0, lambda m: m.relative_alt > 11_500)
    vehicle.stop()  # freeze the truth
    times, positions, quats = sample_truth_ned(vehicle.truth, 50.0)
    t, track = vehicle.truth_geodetic()
    lat, alt = track.lat, track.alt_m
    assert times[0] == 0.0 and np.allclose(np.diff(times), 0.02) and times[-1] == pytest.approx(t[-1], abs=0.02)
    # NED about home: down is minus the height above home, at the same times; it climbed straight up
    np.testing.assert_allclose(positions[:, 2], -(np.interp(times, t, alt) - HOME[2]), atol=1e-6)
    np.testing.assert_allclose(positions[:, 0], (np.interp(times, t, lat) - HOME[0]) * 111_195.0, atol=0.05)
    assert positions[0, 2] == pytest.approx(0.0, abs=1e-9) and positions[:, 2].min() < -11.0
    assert np.all(np.abs(positions[:, :2]) < 0.05)
    np.testing.assert_allclose(np.linalg.norm(quats, axis=1), 1.0, atol=1e-9)
    # NED/FRD attitudes: level while climbing (gravity's axis is the body's z), as in the simulator's own state
    from mapping.pose import quat_rotate

    body_z_in_ned = quat_rotate(quats, np.array([0.0, 0.0, 1.0]))
    assert np.all(body_z_in_ned[:, 2] > 0.99)
