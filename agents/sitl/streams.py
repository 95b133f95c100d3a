"""The SITL's message streams: which MAVLink messages go out, at which rates (simulated time), and what they say.

- HEARTBEAT (1 Hz, and at least once per wall second), SYS_STATUS (with
  PREARM_CHECK healthy exactly when arming would be accepted), BATTERY_STATUS,
  EXTENDED_SYS_STATE and MISSION_CURRENT (1 Hz, and on every change of the
  current item);
- GLOBAL_POSITION_INT, LOCAL_POSITION_NED, ATTITUDE_QUATERNION and ATTITUDE:
  the autopilot's ESTIMATE (truth + `errors.ErrorModel`), and SIM_STATE, the
  simulator's TRUTH (simulation only), at `telemetry_rate_hz`; VFR_HUD at
  `vfr_hud_rate_hz` (4 Hz, as PX4 and ArduPilot);
- HIGHRES_IMU at the IMU rate and GPS_RAW_INT at the GNSS rate: raw
  measurements from the error model, for a ground-side INS/GNSS filter;
- HOME_POSITION (0.2 Hz); AUTOPILOT_VERSION and PROTOCOL_VERSION on request.

MAV_CMD_SET_MESSAGE_INTERVAL changes a stream's rate (`set_interval`);
MAV_CMD_REQUEST_MESSAGE sends one now (`send`). The streams read the vehicle
(its state, the autopilot's NavState, the mission, the truth's IMU) and own
their schedule and the error processes' random state.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from agents.mavlink.link import mavlink
from agents.mavlink.modes import base_mode_of, custom_mode_of
from agents.mavlink.protocol_version import MSG_ID as PROTOCOL_VERSION_MSG_ID
from agents.mavlink.protocol_version import send_protocol_version
from agents.platforms import PlatformModel, VehicleState, euler_from_quat_ned
from agents.sitl.autopilot import Mode, RtlLeg
from agents.sitl.config import SitlConfig
from agents.sitl.errors import ErrorModel, ErrorState, corrupt_imu, estimated_pose, gnss_fix
from mapping.pose import quat_conjugate, quat_rotate

if TYPE_CHECKING:
    from agents.sitl.vehicle import SimulatedVehicle

_ESTIMATE_MSGS = (
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
    mavlink.MAVLINK_MSG_ID_ATTITUDE,
    mavlink.MAVLINK_MSG_ID_VFR_HUD,
)
# The message each "request" command is answered with (after its COMMAND_ACK).
ANSWERS = {mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
           mavlink.MAV_CMD_GET_HOME_POSITION: mavlink.MAVLINK_MSG_ID_HOME_POSITION,
           mavlink.MAV_CMD_REQUEST_PROTOCOL_VERSION: PROTOCOL_VERSION_MSG_ID}  # fmt: skip
_SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | mavlink.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mavlink.MAV_SYS_STATUS_AHRS
)  # fmt: skip
_SENSOR_BATTERY = mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
_PREARM = mavlink.MAV_SYS_STATUS_PREARM_CHECK  # healthy when arming would be accepted: what MAVSDK's is_armable reads
_IN_MISSION_MODE, _MISSION_SUSPENDED = 1, 2  # MISSION_CURRENT.mission_mode (no enum names these)
_ALL_HIGHRES_FIELDS = 0x1FFF  # HIGHRES_IMU_UPDATED_ XACC ... TEMPERATURE: every field is fresh
# Earth's magnetic field over southern Sweden, NED, gauss (WMM, roughly): what the magnetometer reads.
_EARTH_FIELD_GAUSS = np.array([0.16, 0.01, 0.48])


class Streams:
    """The schedule (`intervals` per message id, None: off; `next_due` in simulated seconds) and the senders."""

    def __init__(self, vehicle: SimulatedVehicle, clock: Callable[[], float]):
        self.vehicle = vehicle
        self.config: SitlConfig = vehicle.config
        self.model: PlatformModel = vehicle.model
        self.errors: ErrorModel = vehicle.errors
        self.clock = clock  # the wall clock, for the minimum heartbeat rate
        self.error_state = ErrorState(self.errors)
        self.rng = np.random.default_rng([self.errors.seed, 61])
        self.intervals = self.default_intervals()
        self.next_due: dict[int, float] = {}
        self.last_heartbeat_wall = 0.0

    @property
    def _mav(self):
        return self.vehicle.conn.mav

    def set_interval(self, msgid: int, interval_us: float) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL: −1 off, 0 the default, > 0 that interval; its MAV_RESULT."""
        if msgid not in self.intervals or msgid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            return mavlink.MAV_RESULT_UNSUPPORTED
        if interval_us == -1:
            self.intervals[msgid] = None
        elif interval_us == 0:
            self.intervals[msgid] = self.default_intervals()[msgid]
        elif interval_us > 0:
            self.intervals[msgid] = interval_us * 1e-6
        else:
            return mavlink.MAV_RESULT_DENIED
        self.next_due[msgid] = self.vehicle.state.time_s
        return mavlink.MAV_RESULT_ACCEPTED

    def default_intervals(self) -> dict[int, float | None]:
        telemetry = 1.0 / self.config.telemetry_rate_hz
        imu = 1.0 / self.errors.imu_rate_hz if self.config.raw_sensors else None
        gnss = 1.0 / self.errors.gnss_rate_hz if self.config.raw_sensors else None
        return {
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0, mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0, mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0, mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
            mavlink.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0, mavlink.MAVLINK_MSG_ID_HOME_POSITION: 5.0, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: telemetry,
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: telemetry, mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: telemetry, mavlink.MAVLINK_MSG_ID_ATTITUDE: telemetry,
            mavlink.MAVLINK_MSG_ID_SIM_STATE: telemetry, mavlink.MAVLINK_MSG_ID_HIGHRES_IMU: imu, mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: gnss,
            mavlink.MAVLINK_MSG_ID_VFR_HUD: 1.0 / self.config.vfr_hud_rate_hz,
        }  # fmt: skip

    def send_due(self, force: bool = False) -> None:
        t = self.vehicle.state.time_s
        due = []
        for msgid, period in self.intervals.items():
            if period is None:
                continue
            if force or t + 1e-9 >= self.next_due.get(msgid, 0.0):
                due.append(msgid)
                self.next_due[msgid] = max(self.next_due.get(msgid, t) + period, t + 0.5 * period)
        now = self.clock()
        if mavlink.MAVLINK_MSG_ID_HEARTBEAT not in due and now - self.last_heartbeat_wall >= 1.0:
            due.append(mavlink.MAVLINK_MSG_ID_HEARTBEAT)  # at least 1 Hz of wall time, whatever the speed-up
        estimate = None
        for msgid in due:
            if msgid in _ESTIMATE_MSGS:
                if estimate is None:
                    estimate = self._estimate()
                self._send_estimate(msgid, *estimate)
            else:
                self.SENDERS[msgid](self)

    def send(self, msgid: int) -> None:
        if msgid in _ESTIMATE_MSGS:
            self._send_estimate(msgid, *self._estimate())
        else:
            self.SENDERS[msgid](self)

    def send_heartbeat(self) -> None:
        s = self.vehicle.state
        name = self.vehicle.mode_name(self.vehicle.nav.mode)
        base = base_mode_of(
            self.config.autopilot, self.vehicle.mav_type, name, s.armed
        )  # the autopilot's flags for the mode
        autopilot = mavlink.MAV_AUTOPILOT_PX4 if self.config.autopilot == "px4" else mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
        status = mavlink.MAV_STATE_ACTIVE if s.armed else mavlink.MAV_STATE_STANDBY
        if s.armed and s.battery_fraction < self.model.reserve_fraction:
            status = mavlink.MAV_STATE_CRITICAL
        custom = custom_mode_of(self.config.autopilot, self.vehicle.mav_type, name)
        self._mav.heartbeat_send(self.vehicle.mav_type, autopilot, base, custom, status)
        self.last_heartbeat_wall = self.clock()

    def _send_sys_status(self) -> None:
        s = self.vehicle.state
        volts = self.model.battery_voltage_v(s.battery_fraction)
        amps = self._power_w(s) / volts
        sensors = _SENSORS | _SENSOR_BATTERY | _PREARM
        healthy = sensors if s.armed or self.vehicle.arm_refusal() is None else sensors & ~_PREARM
        self._mav.sys_status_send(sensors, sensors, healthy, 200, int(volts * 1000), int(amps * 100),
                                       round(100 * s.battery_fraction), 0, 0, 0, 0, 0, 0)  # fmt: skip

    def _power_w(self, s: VehicleState) -> float:
        if not s.armed:
            return 0.0
        if s.landed:
            return self.model.idle_power_w
        return self.model.power_w(float(np.hypot(*s.velocity_ned_mps[:2])), -float(s.velocity_ned_mps[2]))

    def _send_battery_status(self) -> None:
        s = self.vehicle.state
        volts = self.model.battery_voltage_v(s.battery_fraction)
        power = self._power_w(s)
        used_wh = (1.0 - s.battery_fraction) * self.model.battery_wh
        cells = [int(volts / self.model.battery_cells * 1000)] * min(self.model.battery_cells, 10)
        cells += [65535] * (10 - len(cells))
        remaining = self.model.endurance_s(battery_fraction=s.battery_fraction) if s.armed else 0
        self._mav.battery_status_send(
            0,
            mavlink.MAV_BATTERY_FUNCTION_ALL,
            mavlink.MAV_BATTERY_TYPE_LIPO,
            32767,
            cells,
            int(power / volts * 100),
            int(used_wh / volts * 1000),
            int(used_wh * 36),
            round(100 * s.battery_fraction),
            int(remaining),
            mavlink.MAV_BATTERY_CHARGE_STATE_OK
            if s.battery_fraction > self.model.reserve_fraction
            else mavlink.MAV_BATTERY_CHARGE_STATE_CRITICAL,
        )  # fmt: skip  (id, function, type, no temperature, ..., charge state)

    def _send_extended_sys_state(self) -> None:
        s, nav = self.vehicle.state, self.vehicle.nav
        returned = nav.mode == Mode.RTL and nav.rtl_leg == RtlLeg.OVER_HOME and not self.vehicle.fixed_wing
        if s.landed:
            landed = mavlink.MAV_LANDED_STATE_ON_GROUND
        elif nav.mode == Mode.LAND or returned:
            landed = mavlink.MAV_LANDED_STATE_LANDING
        elif nav.mode == Mode.TAKEOFF:
            landed = mavlink.MAV_LANDED_STATE_TAKEOFF
        else:
            landed = mavlink.MAV_LANDED_STATE_IN_AIR
        self._mav.extended_sys_state_send(mavlink.MAV_VTOL_STATE_UNDEFINED, landed)

    def send_mission_current(self) -> None:
        """MISSION_CURRENT with its MAVLink 2 extensions: total (ArduPilot: home excluded; UINT16_MAX: no mission),
        mission_state (MISSION_STATE) and mission_mode (1: in mission mode, 2: suspended)."""
        mission, nav = self.vehicle.missions.mission, self.vehicle.nav
        total = len(mission.items) - mission.home_offset
        if not mission.flyable:
            total, state = 0xFFFF, mavlink.MISSION_STATE_NO_MISSION
        elif nav.mission_done:
            state = mavlink.MISSION_STATE_COMPLETE
        elif nav.mode == Mode.MISSION:
            state = mavlink.MISSION_STATE_ACTIVE
        else:
            state = (
                mavlink.MISSION_STATE_NOT_STARTED if nav.current == mission.first_item else mavlink.MISSION_STATE_PAUSED
            )
        mission_mode = _IN_MISSION_MODE if nav.mode == Mode.MISSION else _MISSION_SUSPENDED
        self._mav.mission_current_send(nav.current, total, state, mission_mode)

    def _send_home(self) -> None:
        lon, lat, alt = self.config.home
        self._mav.home_position_send(round(lat * 1e7), round(lon * 1e7), round(alt * 1000),
                                          0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(self.vehicle.state.time_s * 1e6))  # fmt: skip

    def _send_autopilot_version(self) -> None:
        capabilities = (
            mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
            | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        )  # fmt: skip
        capabilities |= (
            mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
            if self.config.autopilot == "px4"
            else mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
        )  # how integer parameters travel
        # 1.14.0 "official" (PX4's encoding); a fake but sensible number
        version = (1 << 24) | (14 << 16) | (0 << 8) | mavlink.FIRMWARE_VERSION_TYPE_OFFICIAL
        uid = 0x5F5F000000000000 | self.config.sysid
        self._mav.autopilot_version_send(
            capabilities, version, version, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0x534B, 0x5349, uid
        )

    def _estimate(self):
        s = self.vehicle.state
        position, q = estimated_pose(s.position_ned_m, s.attitude_ned_frd, s.time_s, self.errors, self.error_state)
        velocity = s.velocity_ned_mps + self.rng.normal(0.0, self.errors.velocity_noise_mps, 3)
        return position, q, velocity

    def _send_estimate(self, msgid: int, position, q, velocity) -> None:
        s = self.vehicle.state
        ms = int(s.time_s * 1000) & 0xFFFFFFFF
        rates = self.vehicle.recorder.gyro  # the estimator's rates are bias-compensated
        if msgid == mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            lon, lat, alt = self.vehicle.frame.to_geodetic(position)
            heading = math.degrees(euler_from_quat_ned(q)[2]) % 360.0
            self._mav.global_position_int_send(
                ms, round(float(lat) * 1e7), round(float(lon) * 1e7), round(float(alt) * 1000),
                round(-position[2] * 1000), *(round(v * 100) for v in velocity), round(heading * 100) % 36000,
            )  # fmt: skip
        elif msgid == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            self._mav.local_position_ned_send(ms, *(float(v) for v in position), *(float(v) for v in velocity))
        elif msgid == mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            self._mav.attitude_quaternion_send(ms, *(float(v) for v in q), *(float(v) for v in rates))
        elif msgid == mavlink.MAVLINK_MSG_ID_VFR_HUD:
            self._send_vfr_hud(position, q, velocity)
        else:
            self._mav.attitude_send(ms, *euler_from_quat_ned(q), *(float(v) for v in rates))

    def _send_vfr_hud(self, position, q, velocity) -> None:
        """VFR_HUD from the estimate: still air, so airspeed is the fixed-wing's held speed (rotorcraft: ground
        speed, as ArduCopter's estimate gives); throttle is the power drawn as a share of that at full speed."""
        s = self.vehicle.state
        ground_speed = float(np.hypot(velocity[0], velocity[1]))
        airspeed = s.speed_mps if self.vehicle.fixed_wing else ground_speed
        heading = round(math.degrees(euler_from_quat_ned(q)[2])) % 360
        full = self.model.power_w(self.model.max_speed_mps)
        throttle = round(float(np.clip(100.0 * self._power_w(s) / full, 0.0, 100.0))) if s.armed and not s.landed else 0
        alt = self.vehicle.frame.to_geodetic(position).alt_m
        self._mav.vfr_hud_send(float(airspeed), ground_speed, heading, throttle, float(alt), -float(velocity[2]))

    def _send_protocol_version(self) -> None:
        send_protocol_version(self._mav)  # MAVLink 2, and MAVLink 1 (pymavlink decodes both)

    def _send_sim_state(self) -> None:
        """SIM_STATE: the simulator's TRUTH (simulation only; a real autopilot has none to send)."""
        s = self.vehicle.state
        lon, lat, alt = self.vehicle.frame.to_geodetic(s.position_ned_m)
        lat, lon = float(lat), float(lon)
        self._mav.sim_state_send(
            *(float(v) for v in s.attitude_ned_frd), *euler_from_quat_ned(s.attitude_ned_frd),
            *(float(v) for v in self.vehicle.recorder.accel), *(float(v) for v in self.vehicle.recorder.gyro),
            lat, lon, float(alt), 0.0, 0.0, *(float(v) for v in s.velocity_ned_mps),
            round(lat * 1e7), round(lon * 1e7),
        )  # fmt: skip

    def _send_highres_imu(self) -> None:
        s = self.vehicle.state
        gyro, accel = corrupt_imu(self.vehicle.recorder.gyro, self.vehicle.recorder.accel, self.errors, self.rng)
        mag = quat_rotate(quat_conjugate(s.attitude_ned_frd), _EARTH_FIELD_GAUSS)
        altitude = self.config.home_alt_m + s.altitude_m
        pressure = 1013.25 * (1.0 - 2.25577e-5 * altitude) ** 5.25588  # hPa, ISA troposphere
        airspeed = s.speed_mps if self.vehicle.fixed_wing else 0.0
        diff = 0.5 * 1.225 * airspeed**2 / 100.0  # hPa
        self._mav.highres_imu_send(int(s.time_s * 1e6), *(float(v) for v in accel), *(float(v) for v in gyro),
                                        *(float(v) for v in mag), pressure, diff, altitude, 15.0, _ALL_HIGHRES_FIELDS, 0)  # fmt: skip

    def _send_gps_raw(self) -> None:
        s = self.vehicle.state
        fix, sigma = gnss_fix(s.position_ned_m, s.time_s, self.errors, self.error_state)
        lon, lat, alt = self.vehicle.frame.to_geodetic(fix)
        velocity = s.velocity_ned_mps + self.rng.normal(0.0, self.errors.velocity_noise_mps, 3)
        ground_speed = float(np.hypot(*velocity[:2]))
        cog = (math.degrees(math.atan2(velocity[1], velocity[0])) % 360.0) if ground_speed > 0.2 else 0.0
        self._mav.gps_raw_int_send(
            int(s.time_s * 1e6), mavlink.GPS_FIX_TYPE_3D_FIX, round(float(lat) * 1e7), round(float(lon) * 1e7), round(float(alt) * 1000),
            80, 120, round(ground_speed * 100), round(cog * 100) % 36000, 14, round(float(alt) * 1000),
            round(sigma[0] * 1000), round(sigma[2] * 1000), round(self.errors.velocity_noise_mps * 1000), 0,
        )  # fmt: skip

    SENDERS: ClassVar[dict[int, Callable]] = {
        mavlink.MAVLINK_MSG_ID_HEARTBEAT: send_heartbeat, mavlink.MAVLINK_MSG_ID_SYS_STATUS: _send_sys_status, mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: _send_battery_status,
        mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: _send_extended_sys_state, mavlink.MAVLINK_MSG_ID_MISSION_CURRENT: send_mission_current,
        mavlink.MAVLINK_MSG_ID_HOME_POSITION: _send_home, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: _send_autopilot_version,
        mavlink.MAVLINK_MSG_ID_SIM_STATE: _send_sim_state, mavlink.MAVLINK_MSG_ID_HIGHRES_IMU: _send_highres_imu, mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: _send_gps_raw,
        PROTOCOL_VERSION_MSG_ID: _send_protocol_version,
    }  # fmt: skip
    REQUESTABLE = set(SENDERS) | set(_ESTIMATE_MSGS)
