"""The simulated MAVLink 2 vehicle (SITL): a platform model flown by a small autopilot, over real MAVLink.

No PX4 or ArduPilot SITL can be installed here, so skyfuse ships this one
(issue 6). It flies `agents.platforms` kinematics and speaks the parts of
MAVLink that ground stations and mavsdk_server rely on:

- **Streams.** HEARTBEAT (1 Hz, and at least once per wall second), SYS_STATUS,
  BATTERY_STATUS, EXTENDED_SYS_STATE and MISSION_CURRENT (1 Hz);
  GLOBAL_POSITION_INT, LOCAL_POSITION_NED, ATTITUDE_QUATERNION and ATTITUDE
  (the autopilot's ESTIMATE: truth + `errors.ErrorModel`) and SIM_STATE (the
  simulator's TRUTH, simulation only) at `telemetry_rate_hz`; HIGHRES_IMU at
  the IMU rate and GPS_RAW_INT at the GNSS rate (raw measurements from the
  error model, for a ground-side INS/GNSS filter); HOME_POSITION (0.2 Hz).
  MAV_CMD_SET_MESSAGE_INTERVAL changes a stream's rate.
- **Mission protocol** (MAVLink mission microservice): upload (COUNT →
  REQUEST_INT → ITEM_INT → ACK, with the vehicle's timeouts and retries),
  download (REQUEST_LIST → COUNT → REQUEST_INT → ITEM_INT → ACK), CLEAR_ALL,
  SET_CURRENT; mission_type is honoured (this vehicle holds no fence or rally
  points). Items: NAV_WAYPOINT, NAV_TAKEOFF, NAV_LAND, NAV_RETURN_TO_LAUNCH,
  DO_CHANGE_SPEED, in GLOBAL_RELATIVE_ALT(_INT) or GLOBAL(_INT) frames.
  MISSION_ITEM_REACHED is sent for every item, in order.
- **Commands** (COMMAND_LONG, and COMMAND_INT for the positional ones):
  ARM/DISARM 400, NAV_TAKEOFF 22, NAV_LAND 21, NAV_RETURN_TO_LAUNCH 20,
  MISSION_START 300, DO_SET_MODE 176, DO_CHANGE_SPEED 178, REQUEST_MESSAGE
  512, REQUEST_AUTOPILOT_CAPABILITIES 520, SET_MESSAGE_INTERVAL 511,
  GET_HOME_POSITION 410. Every one gets a COMMAND_ACK: ACCEPTED, DENIED (not
  now: e.g. take off while disarmed), FAILED, or UNSUPPORTED (unknown). A
  COMMAND_LONG resent with confirmation > 0 after a lost ACK is answered
  with the first result, not run twice.
- **Parameters**: a few real ones (take-off and RTL altitudes, acceptance
  radius, cruise speed), named after the imitated autopilot's.

Time: simulated seconds from boot, `time_s`; every message carries it
(time_boot_ms, time_usec). With `speedup` K the simulated clock runs K×
wall time. Protocol timeouts (mission retries) are in wall seconds, since the
peer on the other end lives in wall time. Frames: local NED about home (the
ground is down = 0, home's altitude is AMSL and, in this flat world, also the
ellipsoidal height); geodetic positions through `mapping.geo`.

ArduPilot's mission convention is imitated with `autopilot="ardupilot"`: seq 0
is the home position. It is stored as home (whatever was uploaded there; a
download gives back home, as ArduPilot's AP_Mission does), never flown:
missions start at seq 1, MISSION_CURRENT starts at 1, MISSION_ITEM_REACHED
comes from 1, and MISSION_CURRENT.total excludes home. PX4-style missions are
flown from seq 0. MISSION_CURRENT carries the MAVLink 2 extensions (total,
mission_state NOT_STARTED / ACTIVE / PAUSED / COMPLETE, mission_mode), and is
sent on every change of the current item and at completion, as well as at 1 Hz.

Simplifications, stated: there is no pre-flight auto-disarm; no wind.
"""

from __future__ import annotations

import enum
import math
import os
import re
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import ClassVar, Literal, Self

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink is imported anywhere through this module

from agents.mavlink.link import mavlink, parse_connection
from agents.mavlink.modes import base_mode_of, custom_mode_of, mode_from_set_mode
from agents.mavlink.protocol_version import send_protocol_version
from agents.platforms import (
    GRAVITY,
    PlatformModel,
    VehicleState,
    euler_from_quat_ned,
    step,
)
from agents.sitl.errors import (
    ErrorModel,
    ErrorState,
    corrupt_imu,
    estimated_pose,
    gnss_fix,
)
from mapping.geo import LonLatAlt, enu2geodetic, geodetic2enu
from mapping.pose import (
    Trajectory,
    ned2enu,
    quat_conjugate,
    quat_multiply,
    quat_ned_frd_to_enu_flu,
    quat_rotate,
    quat_to_rotvec,
)

_MODEL = ConfigDict(extra="forbid", frozen=True)

# MAVLink numbers used here (common.xml), named once.
CMD_NAV_WAYPOINT, CMD_NAV_RTL, CMD_NAV_LAND, CMD_NAV_TAKEOFF = 16, 20, 21, 22
CMD_DO_SET_MODE, CMD_DO_CHANGE_SPEED, CMD_MISSION_START, CMD_ARM = 176, 178, 300, 400
CMD_GET_HOME, CMD_SET_INTERVAL, CMD_REQUEST_MESSAGE, CMD_REQUEST_CAPABILITIES = 410, 511, 512, 520
CMD_REQUEST_PROTOCOL_VERSION = mavlink.MAV_CMD_REQUEST_PROTOCOL_VERSION
RESULT_ACCEPTED, RESULT_TEMPORARILY_REJECTED, RESULT_DENIED, RESULT_UNSUPPORTED, RESULT_FAILED = 0, 1, 2, 3, 4
MISSION_ACCEPTED, MISSION_ERROR, MISSION_UNSUPPORTED_FRAME, MISSION_UNSUPPORTED = 0, 1, 2, 3
MISSION_INVALID_PARAM5_X, MISSION_INVALID_PARAM6_Y, MISSION_INVALID_SEQUENCE, MISSION_CANCELLED = 9, 10, 13, 15
MISSION_TYPE_MISSION, MISSION_TYPE_ALL = 0, 255
FRAME_GLOBAL, FRAME_GLOBAL_RELATIVE_ALT, FRAME_MISSION, FRAME_GLOBAL_INT, FRAME_GLOBAL_RELATIVE_ALT_INT = 0, 3, 2, 5, 6
NAV_COMMANDS = (CMD_NAV_WAYPOINT, CMD_NAV_TAKEOFF, CMD_NAV_LAND, CMD_NAV_RTL)
MISSION_COMMANDS = NAV_COMMANDS + (CMD_DO_CHANGE_SPEED,)
MSG = {
    "HEARTBEAT": 0, "SYS_STATUS": 1, "GPS_RAW_INT": 24, "ATTITUDE": 30, "ATTITUDE_QUATERNION": 31,
    "LOCAL_POSITION_NED": 32, "GLOBAL_POSITION_INT": 33, "MISSION_CURRENT": 42, "HIGHRES_IMU": 105,
    "SIM_STATE": 108, "BATTERY_STATUS": 147, "AUTOPILOT_VERSION": 148, "HOME_POSITION": 242,
    "EXTENDED_SYS_STATE": 245, "VFR_HUD": 74, "PROTOCOL_VERSION": 300,
}  # fmt: skip
_ESTIMATE_MSGS = (
    MSG["GLOBAL_POSITION_INT"],
    MSG["LOCAL_POSITION_NED"],
    MSG["ATTITUDE_QUATERNION"],
    MSG["ATTITUDE"],
    MSG["VFR_HUD"],
)
# The message each "request" command is answered with (after its COMMAND_ACK).
_ANSWERS = {CMD_REQUEST_CAPABILITIES: MSG["AUTOPILOT_VERSION"], CMD_GET_HOME: MSG["HOME_POSITION"],
            CMD_REQUEST_PROTOCOL_VERSION: MSG["PROTOCOL_VERSION"]}  # fmt: skip
_PLATFORM_MAV_TYPE = {"rotary": 4, "fixed_wing": 1, "multicopter": 2}  # HELICOPTER, FIXED_WING, QUADROTOR
_SENSORS = (
    0x1 | 0x2 | 0x4 | 0x8 | 0x20 | 0x400 | 0x800 | 0x8000 | 0x200000
)  # gyro acc mag baro gps angular attitude motors AHRS
_SENSOR_BATTERY = 0x2000000
_PREARM = mavlink.MAV_SYS_STATUS_PREARM_CHECK  # healthy when arming would be accepted: what MAVSDK's is_armable reads
_FORCE_DISARM = 21196  # param2 magic of MAV_CMD_COMPONENT_ARM_DISARM


class Mode(str, enum.Enum):
    """What the simulated vehicle does (its behaviours). How a mode is numbered and named on the wire is the
    imitated autopilot's, from the bridge's one mode table (`agents.mavlink.modes`): see `_MODE_NAMES`.
    A manual mode (no pilot in the simulation) holds position like HOLD."""

    MANUAL = "manual"
    GUIDED = "guided"
    HOLD = "hold"
    TAKEOFF = "takeoff"
    MISSION = "mission"
    RTL = "rtl"
    LAND = "land"


# The autopilot's mode name for each behaviour (the names of agents.mavlink.modes' tables). PX4 has no GUIDED:
# it reports HOLD (AUTO.LOITER). ArduCopter has no TAKEOFF mode (it takes off in GUIDED); ArduPlane lands in AUTO.
_MODE_NAMES = {
    "px4": {Mode.MANUAL: "POSCTL", Mode.HOLD: "LOITER", Mode.TAKEOFF: "TAKEOFF", Mode.MISSION: "MISSION",
            Mode.RTL: "RTL", Mode.LAND: "LAND", Mode.GUIDED: "LOITER"},
    "copter": {Mode.MANUAL: "STABILIZE", Mode.MISSION: "AUTO", Mode.GUIDED: "GUIDED", Mode.HOLD: "LOITER",
               Mode.RTL: "RTL", Mode.LAND: "LAND", Mode.TAKEOFF: "GUIDED"},
    "plane": {Mode.MANUAL: "MANUAL", Mode.MISSION: "AUTO", Mode.RTL: "RTL", Mode.HOLD: "LOITER",
              Mode.TAKEOFF: "TAKEOFF", Mode.GUIDED: "GUIDED", Mode.LAND: "AUTO"},
}  # fmt: skip
# The behaviour for each mode a ground station may select (DO_SET_MODE); other modes are UNSUPPORTED.
_SELECTABLE = {
    "px4": {"MANUAL": Mode.MANUAL, "ALTCTL": Mode.MANUAL, "POSCTL": Mode.MANUAL, "READY": Mode.HOLD,
            "LOITER": Mode.HOLD, "TAKEOFF": Mode.TAKEOFF, "MISSION": Mode.MISSION, "RTL": Mode.RTL, "LAND": Mode.LAND},
    "copter": {"STABILIZE": Mode.MANUAL, "ALT_HOLD": Mode.MANUAL, "AUTO": Mode.MISSION, "GUIDED": Mode.GUIDED,
               "LOITER": Mode.HOLD, "BRAKE": Mode.HOLD, "RTL": Mode.RTL, "LAND": Mode.LAND},
    "plane": {"MANUAL": Mode.MANUAL, "STABILIZE": Mode.MANUAL, "FBWA": Mode.MANUAL, "CIRCLE": Mode.HOLD,
              "AUTO": Mode.MISSION, "RTL": Mode.RTL, "LOITER": Mode.HOLD, "TAKEOFF": Mode.TAKEOFF, "GUIDED": Mode.GUIDED},
}  # fmt: skip


def _initial_mode(autopilot: str) -> Mode:
    """PX4 boots (without RC) holding; ArduPilot boots in STABILIZE (Copter) or MANUAL (Plane)."""
    return Mode.HOLD if autopilot == "px4" else Mode.MANUAL


class SitlError(ValueError):
    """A SITL configuration that cannot run: a bad connection string, platform or home."""


class SitlConfig(BaseModel):
    """How to run one simulated vehicle. Defaults run a PX4-style RMAX over Motala talking to udpout:127.0.0.1:14550."""

    model_config = _MODEL

    platform: Literal["rmax", "techpod", "quad"] = Field("rmax", description="Airframe preset (agents.platforms).")
    sysid: int = Field(1, ge=1, le=255, description="MAVLink system id of the vehicle.")
    compid: int = Field(1, ge=1, le=255, description="MAVLink component id (1: MAV_COMP_ID_AUTOPILOT1).")
    connect: str = Field(
        "udpout:127.0.0.1:14550", description="pymavlink connection string: udpout|udpin|tcp|tcpin:HOST:PORT."
    )
    autopilot: Literal["px4", "ardupilot"] = Field(
        "px4", description="Whose mode numbers and parameter names to imitate."
    )
    home_lat: float = Field(58.5, ge=-90, le=90, description="Home latitude, degrees (WGS84).")
    home_lon: float = Field(15.0, ge=-180, le=180, description="Home longitude, degrees (WGS84).")
    home_alt_m: float = Field(100.0, description="Home altitude AMSL, metres (also its ellipsoidal height here).")
    speedup: float = Field(1.0, gt=0, le=1000, description="Simulated seconds per wall second.")
    errors: ErrorModel | None = Field(None, description="Navigation errors; None draws ErrorModel.per_vehicle(sysid).")
    physics_rate_hz: float = Field(50.0, gt=0, le=1000, description="Kinematics step rate (simulated).")
    telemetry_rate_hz: float = Field(
        10.0, gt=0, le=200, description="Rate of the estimate streams and SIM_STATE (simulated)."
    )
    vfr_hud_rate_hz: float = Field(
        4.0,
        gt=0,
        le=200,
        description="Rate of VFR_HUD (simulated): what MAVProxy, QGC "
        "and Mission Planner read speed and climb from. PX4 and ArduPilot send it at 4 Hz.",
    )
    raw_sensors: bool = Field(True, description="Send HIGHRES_IMU and GPS_RAW_INT.")
    takeoff_alt_m: float = Field(10.0, gt=0, description="Take-off altitude above home when a command gives none.")
    rtl_alt_m: float = Field(30.0, gt=0, description="Minimum return altitude above home.")
    acceptance_radius_m: float = Field(
        2.0, gt=0, description="Waypoint acceptance radius of rotorcraft (fixed-wing: its turn radius)."
    )
    auto_disarm_s: float | None = Field(
        2.0, ge=0, description="Disarm this many simulated seconds after landing; None: never."
    )
    protocol_timeout_s: float = Field(
        1.0, gt=0, description="Wall seconds to wait for a mission-protocol reply before retrying."
    )
    protocol_retries: int = Field(
        5, ge=0, description="Retries of a mission-protocol request before the transfer is cancelled."
    )
    signing_key_hex: str | None = Field(
        None, description="64 hex digits: sign outgoing messages and reject unsigned ones."
    )
    drop_item_reached: tuple[int, ...] = Field(
        (),
        description="FOR TESTS ONLY: mission seqs whose MISSION_ITEM_REACHED is not sent, as if the link lost it "
        "(to test a ground station's recovery from MISSION_CURRENT). The mission is flown as usual.",
    )

    @field_validator("connect")
    @classmethod
    def _connection(cls, value: str) -> str:
        endpoint = parse_connection(value)  # the bridge's parser: one grammar for both ends of the link
        if endpoint.scheme not in ("udpin", "udpout", "tcp", "tcpin"):
            raise ValueError(
                f"{value!r}: the simulated vehicle talks over the network (udpout|udpin|tcp|tcpin:HOST:PORT)"
            )
        return value

    @field_validator("signing_key_hex")
    @classmethod
    def _key(cls, value: str | None) -> str | None:
        if value is not None and not re.fullmatch(r"[0-9A-Fa-f]{64}", value):
            raise ValueError("signing_key_hex must be 64 hex digits (a 32-byte key)")
        return value

    @classmethod
    def make(cls, **fields) -> SitlConfig:
        """Build a config, raising SitlError (a ValueError naming the field) instead of pydantic's ValidationError."""
        from pydantic import ValidationError

        try:
            return cls(**fields)
        except ValidationError as exc:
            problems = "; ".join(f"{'.'.join(str(p) for p in e['loc']) or 'config'}: {e['msg']}" for e in exc.errors())
            raise SitlError(problems) from None


@dataclass(frozen=True)
class MissionItem:
    """One stored mission item, exactly as MISSION_ITEM_INT carries it (x, y: degE7 for global frames)."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int
    y: int
    z: float
    mission_type: int = MISSION_TYPE_MISSION

    @classmethod
    def from_message(cls, msg) -> MissionItem:
        x, y = msg.x, msg.y
        if msg.get_type() == "MISSION_ITEM":  # float degrees: the deprecated form
            x, y = round(x * 1e7), round(y * 1e7)
        return cls(
            msg.seq, msg.frame, msg.command, msg.current, msg.autocontinue,
            msg.param1, msg.param2, msg.param3, msg.param4, int(x), int(y), float(msg.z), getattr(msg, "mission_type", 0),
        )  # fmt: skip

    def check(self) -> int:
        """MAV_MISSION_RESULT of storing this item: ACCEPTED, or why not."""
        if self.command not in MISSION_COMMANDS:
            return MISSION_UNSUPPORTED
        positional = self.command in (CMD_NAV_WAYPOINT, CMD_NAV_TAKEOFF, CMD_NAV_LAND)
        if positional and self.frame not in (
            FRAME_GLOBAL,
            FRAME_GLOBAL_RELATIVE_ALT,
            FRAME_GLOBAL_INT,
            FRAME_GLOBAL_RELATIVE_ALT_INT,
        ):
            return MISSION_UNSUPPORTED_FRAME
        if positional and not -90e7 <= self.x <= 90e7:
            return MISSION_INVALID_PARAM5_X
        if positional and not -180e7 <= self.y <= 180e7:
            return MISSION_INVALID_PARAM6_Y
        if self.command == CMD_NAV_WAYPOINT and (self.x == 0 and self.y == 0):
            return MISSION_INVALID_PARAM5_X
        if positional and not math.isfinite(self.z):
            return MISSION_ERROR
        return MISSION_ACCEPTED


@dataclass
class _Param:
    """One parameter: what it drives (`key`), its value in SI units and the range a PARAM_SET may set, and how it
    travels: wire value = value × scale (ArduPilot's centimetres), as `param_type`."""

    key: str
    value: float
    low: float
    high: float
    scale: float = 1.0
    param_type: int = mavlink.MAV_PARAM_TYPE_REAL32
    writable: bool = True


@dataclass
class _Transfer:
    """A mission upload or download in progress (vehicle side)."""

    kind: Literal["upload", "download"]
    peer: tuple[int, int]
    mission_type: int
    count: int
    next_seq: int = 0
    deadline: float = 0.0
    retries: int = 0
    items: list | None = None


class SimulatedVehicle:
    """A MAVLink 2 vehicle flying a platform model; runs in a thread (`start`/`stop`, or `with`) or in the caller (`run`).

    `on_event(text)` is called (in the vehicle's thread) once per state change: arming, mode, take-off, landing,
    mission upload, item reached, battery failsafe.

    `clock()` is the wall clock, in seconds (default `time.monotonic`). The loop paces simulated time against
    it (`speedup` simulated seconds per clock second; if the vehicle falls more than a clock second behind,
    simulated time slips rather than races), and the mission-protocol timeouts and the minimum heartbeat rate
    are measured on it. A test can pass a fake clock and advance it by hand to drive simulated time exactly.
    """

    def __init__(
        self,
        config: SitlConfig,
        on_event: Callable[[str], None] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.config = config
        self._clock = (
            clock  # the wall clock: paces the simulation (speedup) and times the protocol; injectable for tests
        )
        self.model = PlatformModel.preset(config.platform)
        self.errors = config.errors if config.errors is not None else ErrorModel.per_vehicle(config.sysid)
        self._error_state = ErrorState(self.errors)
        self._rng = np.random.default_rng([self.errors.seed, 61])
        self._on_event = on_event
        self._fixed_wing = not self.model.can_hover
        self._mav_type = _PLATFORM_MAV_TYPE[self.model.kind]
        self._table = "px4" if config.autopilot == "px4" else ("plane" if self._fixed_wing else "copter")
        self._dt = 1.0 / config.physics_rate_hz
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._conn = None
        self._last_command: tuple[tuple, int] | None = None  # (sender, command, params), result: for resends
        self._state = VehicleState(mode=_initial_mode(config.autopilot).value)
        self._mode = _initial_mode(config.autopilot)
        self._mission: list[MissionItem] = []
        self._current = 0
        self._mission_done = False
        self._mission_started = False
        self._item_phase = 0  # within the current item: e.g. climb, then go; reached, then hold
        self._phase_until = 0.0
        self._transfer: _Transfer | None = None
        self._hold_point: np.ndarray | None = None
        self._guided_target: np.ndarray | None = None
        self._landed_since: float | None = None
        self._has_flown = False
        self._rtl_phase = 0
        self._intervals = self._default_intervals()
        self._next_due: dict[int, float] = {}
        self._last_heartbeat_wall = 0.0
        self._prev_velocity = np.zeros(3)
        self._prev_q = self._state.attitude_ned_frd
        self._true_gyro = np.zeros(3)
        self._true_accel = np.array([0.0, 0.0, -GRAVITY])
        self._truth_t: list[float] = [0.0]
        self._truth_p: list[np.ndarray] = [self._state.position_ned_m.copy()]
        self._truth_q: list[np.ndarray] = [self._state.attitude_ned_frd.copy()]
        self._params = self._parameter_table()
        self.counters = {"received": 0, "ignored_other_target": 0, "commands": 0, "commands_resent": 0}

    # --- public ----------------------------------------------------------------------------------

    @property
    def home_lla(self) -> tuple[float, float, float]:
        """Home as (lat, lon, alt AMSL m)."""
        return (self.config.home_lat, self.config.home_lon, self.config.home_alt_m)

    @property
    def state(self) -> VehicleState:
        """A snapshot of the true state (local NED about home)."""
        with self._lock:
            return self._state

    @property
    def time_s(self) -> float:
        """Simulated seconds since boot (time_boot_ms / 1000 of every message)."""
        return self.state.time_s

    @property
    def mode(self) -> Mode:
        return self._mode

    @property
    def mission(self) -> list[MissionItem]:
        with self._lock:
            return list(self._mission)

    @property
    def truth(self):
        """The true trajectory so far: `mapping.pose.Trajectory`, local ENU (about home) world-from-body (FLU),
        at every physics step, times in simulated seconds since boot."""
        times, p, q = self._truth_arrays()
        return Trajectory(times, quat_ned_frd_to_enu_flu(q), ned2enu(p))

    def truth_geodetic(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The true track so far as (times s, lat deg, lon deg, alt AMSL m)."""
        times, p, _ = self._truth_arrays()
        lat, lon, alt = self._ned_to_lla(p)
        return times, lat, lon, alt

    def start(self) -> SimulatedVehicle:
        """Open the link and run the simulation in a background thread."""
        self._open()
        self._thread = threading.Thread(target=self._loop, name=f"sitl-{self.config.sysid}", daemon=True)
        self._thread.start()
        return self

    def run(self) -> None:
        """Open the link and run in this thread until `stop()` (e.g. from a signal handler)."""
        self._open()
        self._loop()

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout_s)
            self._thread = None

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def _mode_name(self, mode: Mode) -> str:
        """`mode` as the imitated autopilot names it (agents.mavlink.modes' names: MISSION, LOITER, AUTO, GUIDED...)."""
        return _MODE_NAMES[self._table][mode]

    # --- the loop -----------------------------------------------------------------------------------

    def _open(self) -> None:
        from pymavlink import mavutil

        dialect = "ardupilotmega" if self.config.autopilot == "ardupilot" else "common"
        try:
            conn = mavutil.mavlink_connection(
                self.config.connect,
                source_system=self.config.sysid,
                source_component=self.config.compid,
                dialect=dialect,
            )
        except OSError as exc:
            raise SitlError(f"cannot open {self.config.connect}: {exc}") from None
        if conn.WIRE_PROTOCOL_VERSION != "2.0":
            conn.close()
            raise SitlError("pymavlink was imported for MAVLink 1; set MAVLINK20=1 before importing it")
        if self.config.signing_key_hex:
            conn.setup_signing(bytes.fromhex(self.config.signing_key_hex), sign_outgoing=True)
        self._conn = conn
        self._event(f"{self._mode_name(self._mode)} on {self.config.connect}, "
                    f"{self.model.name} sysid {self.config.sysid}, {self.config.autopilot}, speedup {self.config.speedup:g}")  # fmt: skip

    def _loop(self) -> None:
        conn = self._conn
        wall0 = self._clock()
        sim0 = self._state.time_s
        try:
            self._send_streams(force=True)
            while not self._stop.is_set():
                self._receive()
                self._service_transfer()
                self._advance()
                self._send_streams()
                target = wall0 + (self._state.time_s - sim0) / self.config.speedup
                now = self._clock()
                if now - target > 1.0:  # cannot keep up: let the simulated clock slip rather than race to catch up
                    wall0, sim0 = now, self._state.time_s
                while not self._stop.is_set():
                    wait = target - self._clock()
                    if wait <= 0:
                        break
                    if conn.select(min(wait, 0.05)):
                        self._receive()
        finally:
            conn.close()

    def _advance(self) -> None:
        target, speed = self._guidance(self._state)
        before = self._state  # guidance may have changed it (a speed setpoint)
        new = step(self.model, before, target, self._dt, speed_mps=speed)
        if self._fixed_wing and target is None and before.loiter_center_ned is None and self._hold_point is not None:
            new = replace(new, loiter_center_ned=self._hold_point.copy())  # orbit the hold point, not a point abeam
        dq = quat_multiply(quat_conjugate(before.attitude_ned_frd), new.attitude_ned_frd)
        self._true_gyro = quat_to_rotvec(dq) / self._dt
        accel = (new.velocity_ned_mps - before.velocity_ned_mps) / self._dt
        self._true_accel = quat_rotate(quat_conjugate(new.attitude_ned_frd), accel - np.array([0.0, 0.0, GRAVITY]))
        with self._lock:
            self._state = replace(new, mode=self._mode.value)
            self._truth_t.append(new.time_s)
            self._truth_p.append(new.position_ned_m.copy())
            self._truth_q.append(new.attitude_ned_frd.copy())
        self._after_step(before, self._state)

    def _after_step(self, before: VehicleState, now: VehicleState) -> None:
        if before.landed and not now.landed:
            self._has_flown = True
            self._event("took off")
        if now.landed and not before.landed:
            self._landed_since = now.time_s
            self._event("landed")
        disarm_after = self.config.auto_disarm_s
        landed_for = now.time_s - self._landed_since if self._landed_since is not None else -1.0
        if now.armed and now.landed and self._has_flown and disarm_after is not None and landed_for >= disarm_after:
            self._set_armed(False, "auto-disarmed after landing")
        if (
            now.armed
            and not now.landed
            and now.battery_fraction < self.model.reserve_fraction
            and self._mode not in (Mode.RTL, Mode.LAND)
        ):
            self._event(f"battery at {100 * now.battery_fraction:.0f} %: failsafe RTL")
            self._set_mode(Mode.RTL)

    # --- guidance: the target of each mode ------------------------------------------------------------

    def _guidance(self, s: VehicleState) -> tuple[np.ndarray | None, float | None]:
        if not s.armed:
            return None, None
        mode = self._mode
        if mode in (Mode.MANUAL, Mode.HOLD) or (mode == Mode.GUIDED and self._guided_target is None):
            return self._hold(s), None
        if mode == Mode.GUIDED:
            if self._reached_altitude(s, self._guided_target):
                return self._hold(s, self._guided_target), None
            return self._guided_target, None
        if mode == Mode.TAKEOFF:
            goal = (
                self._guided_target
                if self._guided_target is not None
                else self._climb_target(s, self.config.takeoff_alt_m)
            )
            self._guided_target = goal
            if self._reached_altitude(s, goal):
                self._guided_target = None
                self._set_mode(Mode.HOLD, point=goal)
                return self._hold(s), None
            return self._takeoff_heading_target(s, goal), None
        if mode == Mode.LAND:
            return self._land_target(s, s.position_ned_m), None
        if mode == Mode.RTL:
            return self._rtl_target(s), None
        return self._mission_target(s)

    def _hold(self, s: VehicleState, point: np.ndarray | None = None) -> np.ndarray | None:
        if point is not None:
            self._hold_point = np.asarray(point, dtype=np.float64).copy()
        if self._hold_point is None:
            self._hold_point = s.position_ned_m.copy()
        if s.landed:
            return None
        return None if self._fixed_wing else self._hold_point  # a fixed-wing holds by orbiting the point

    def _climb_target(self, s: VehicleState, altitude_m: float) -> np.ndarray:
        return np.array([s.position_ned_m[0], s.position_ned_m[1], -altitude_m])

    def _takeoff_heading_target(self, s: VehicleState, goal: np.ndarray) -> np.ndarray:
        """Rotorcraft climb straight up; a fixed-wing climbs out ahead on its heading."""
        if not self._fixed_wing:
            return goal
        ahead = s.position_ned_m[:2] + 1000.0 * np.array([math.cos(s.heading_rad), math.sin(s.heading_rad)])
        return np.array([ahead[0], ahead[1], goal[2]])

    def _reached_altitude(self, s: VehicleState, goal: np.ndarray) -> bool:
        return s.altitude_m >= -goal[2] - (5.0 if self._fixed_wing else 1.0)

    def _acceptance(self, item: MissionItem | None = None) -> float:
        radius = item.param2 if item is not None and item.command == CMD_NAV_WAYPOINT and item.param2 > 0 else 0.0
        default = self.model.min_turn_radius_m if self._fixed_wing else self._param("acceptance")
        return max(radius, default)

    def _horizontal(self, s: VehicleState, goal: np.ndarray) -> float:
        return float(np.hypot(*(goal[:2] - s.position_ned_m[:2])))

    def _land_target(self, s: VehicleState, point: np.ndarray) -> np.ndarray:
        """Rotorcraft: go over the point, then descend; a fixed-wing descends toward it as it flies there."""
        if s.landed:
            return np.array([point[0], point[1], 0.0])
        if not self._fixed_wing and self._horizontal(s, point) > self._acceptance():
            return np.array([point[0], point[1], s.position_ned_m[2]])
        return np.array([point[0], point[1], 0.0])

    def _rtl_target(self, s: VehicleState) -> np.ndarray | None:
        home = np.zeros(3)
        altitude = max(s.altitude_m, self._param("rtl_alt"))
        if self._rtl_phase == 0:  # climb to the return altitude where we are
            if s.landed:
                return None  # RTL on the ground: stay
            if s.altitude_m >= self._param("rtl_alt") - 1.0 or self._fixed_wing:
                self._rtl_phase = 1
                self._rtl_alt = altitude
            else:
                return self._climb_target(s, self._param("rtl_alt"))
        if self._rtl_phase == 1:  # fly home at that altitude
            goal = np.array([0.0, 0.0, -self._rtl_alt])
            if self._horizontal(s, goal) <= self._acceptance():
                self._rtl_phase = 2
                self._event("home reached")
            return goal
        if self._fixed_wing:  # loiter over home
            self._hold_point = np.array([0.0, 0.0, -self._rtl_alt])
            return None
        return self._land_target(s, home)

    # --- mission execution ----------------------------------------------------------------------------

    def _item_ned(self, item: MissionItem, s: VehicleState) -> np.ndarray:
        """An item's position in local NED; lat/lon 0 (take-off, land) means "here"."""
        altitude = float(item.z)
        if item.frame in (FRAME_GLOBAL, FRAME_GLOBAL_INT):
            altitude -= self.config.home_alt_m
        if item.x == 0 and item.y == 0:
            return np.array([s.position_ned_m[0], s.position_ned_m[1], -altitude])
        n, e, d = self._lla_to_ned(item.x * 1e-7, item.y * 1e-7, self.config.home_alt_m + altitude)
        return np.array([n, e, d])

    def _home_offset(self) -> int:
        """1 where seq 0 is home (ArduPilot), else 0."""
        return 1 if self.config.autopilot == "ardupilot" else 0

    def _flyable(self) -> bool:
        """The mission has an item to fly (beyond ArduPilot's home)."""
        return len(self._mission) > self._home_offset()

    def _first_item(self) -> int:
        """The seq a mission starts at: 1 on ArduPilot (0 is home), else 0."""
        return self._home_offset() if self._flyable() else 0

    def _home_item(self, uploaded: MissionItem) -> MissionItem:
        """ArduPilot's seq 0: the vehicle's home (absolute altitude), whatever was uploaded there."""
        lat, lon, alt = self.home_lla
        return MissionItem(0, FRAME_GLOBAL_INT, CMD_NAV_WAYPOINT, uploaded.current, 1, 0.0, 0.0, 0.0, 0.0,
                           round(lat * 1e7), round(lon * 1e7), float(alt), uploaded.mission_type)  # fmt: skip

    def _mission_target(self, s: VehicleState) -> tuple[np.ndarray | None, float | None]:
        if self._mission_done or not self._flyable():
            return self._hold(s), None
        item = self._mission[self._current]
        if item.command == CMD_DO_CHANGE_SPEED:
            if item.param2 > 0:
                speed = float(np.clip(item.param2, self.model.min_speed_mps, self.model.max_speed_mps))
                self._state = replace(self._state, speed_setpoint_mps=speed)
            self._item_reached(s)
            return self._mission_target(self._state) if not self._mission_done else (self._hold(s), None)
        goal = self._item_ned(item, s) if item.command != CMD_NAV_RTL else np.zeros(3)
        cmd = item.command
        # Take-off: an explicit NAV_TAKEOFF, or the climb PX4 inserts when a mission starts on the ground.
        if self._item_phase == 0 and (cmd == CMD_NAV_TAKEOFF or (s.landed and cmd == CMD_NAV_WAYPOINT)):
            altitude = -goal[2] if cmd == CMD_NAV_TAKEOFF else max(self._param("takeoff_alt"), -goal[2])
            self._takeoff_goal = self._climb_target(s, altitude)
            self._item_phase = -1
        if self._item_phase == -1:
            if not self._reached_altitude(s, self._takeoff_goal):
                return self._takeoff_heading_target(s, self._takeoff_goal), None
            if cmd == CMD_NAV_TAKEOFF:
                self._item_reached(s)
                return (self._hold(s, self._takeoff_goal), None) if self._mission_done else self._mission_target(s)
            self._item_phase = 0
        if item.command == CMD_NAV_WAYPOINT:
            if self._item_phase == 0:
                vertical_ok = abs(goal[2] - s.position_ned_m[2]) <= (5.0 if self._fixed_wing else 1.0)
                if self._horizontal(s, goal) <= self._acceptance(item) and vertical_ok:
                    hold = item.param1 if not self._fixed_wing and item.param1 > 0 else 0.0
                    self._send_item_reached(item.seq)
                    self._item_phase, self._phase_until = 2, s.time_s + hold
                return goal, None
            if s.time_s >= self._phase_until:  # held for param1 seconds: next item
                self._advance_item(s)
                return (self._hold(s, goal), None) if self._mission_done else self._mission_target(s)
            return goal, None
        if item.command == CMD_NAV_LAND:
            if s.landed:
                self._item_reached(s)
                return None, None
            return self._land_target(s, goal), None
        # NAV_RETURN_TO_LAUNCH: climb, return at the RTL altitude, report, then land (rotorcraft) or loiter
        if self._item_phase == 0:
            self._rtl_phase = 0
            self._item_phase = 1
        if self._item_phase == 1:
            target = self._rtl_target(s)
            if self._rtl_phase == 2:
                self._send_item_reached(item.seq)
                self._item_phase = 2
            return target, None
        target = self._rtl_target(s)
        if s.landed or self._fixed_wing:
            self._advance_item(s)
        return target, None

    def _item_reached(self, s: VehicleState) -> None:
        self._send_item_reached(self._mission[self._current].seq)
        self._advance_item(s)

    def _advance_item(self, s: VehicleState) -> None:
        item = self._mission[self._current]
        self._item_phase = 0
        if self._current + 1 >= len(self._mission):
            self._mission_done = True
            self._hold_point = s.position_ned_m.copy() if item.command != CMD_NAV_WAYPOINT else self._item_ned(item, s)
            self._event("mission complete")
            self._send_mission_current()
            return
        if not item.autocontinue:
            self._set_mode(Mode.HOLD)
        self._current += 1
        self._send_mission_current()

    def _send_item_reached(self, seq: int) -> None:
        if seq not in self.config.drop_item_reached:  # (a test's simulated loss)
            self._conn.mav.mission_item_reached_send(seq)
        self._event(f"mission item {seq} reached")

    # --- state changes ----------------------------------------------------------------------------------

    def _event(self, text: str) -> None:
        if self._on_event is not None:
            self._on_event(f"[t={self._state.time_s:9.2f} s] {text}")
        if self._conn is not None:
            self._conn.mav.statustext_send(6, text[:50].encode())  # MAV_SEVERITY_INFO

    def _set_armed(self, armed: bool, why: str = "") -> None:
        if self._state.armed == armed:
            return
        with self._lock:
            self._state = replace(self._state, armed=armed)
        if armed:
            self._has_flown = False
            self._landed_since = self._state.time_s if self._state.landed else None
        self._event(("armed" if armed else "disarmed") + (f" ({why})" if why else ""))

    def _set_mode(self, mode: Mode, point: np.ndarray | None = None) -> None:
        if mode in (Mode.HOLD, Mode.MANUAL, Mode.GUIDED, Mode.LAND):
            self._hold_point = (
                np.asarray(point, dtype=np.float64).copy() if point is not None else self._state.position_ned_m.copy()
            )
            with self._lock:
                self._state = replace(self._state, loiter_center_ned=None)
        if mode == Mode.RTL:
            self._rtl_phase = 0
        if mode != Mode.GUIDED and mode != Mode.TAKEOFF:
            self._guided_target = None
        if mode == Mode.MISSION and self._mission_done:
            self._current, self._mission_done, self._item_phase = self._first_item(), False, 0
        if mode == self._mode:
            return
        self._mode = mode
        with self._lock:
            self._state = replace(self._state, mode=mode.value)
        self._event(f"mode {self._mode_name(mode)}")
        self._send_heartbeat()

    # --- receiving ----------------------------------------------------------------------------------------

    def _receive(self) -> None:
        while True:
            try:
                msg = self._conn.recv_match(blocking=False)
            except (OSError, ValueError):  # a peer went away (ICMP port unreachable on udpout) or a garbled packet
                msg = None
            if msg is None:
                return
            kind = msg.get_type()
            if kind == "BAD_DATA":
                continue
            if msg.get_srcSystem() == self.config.sysid and msg.get_srcComponent() == self.config.compid:
                continue  # our own echo
            target = getattr(msg, "target_system", None)
            if target is not None and target not in (0, self.config.sysid):
                self.counters["ignored_other_target"] += 1
                continue
            component = getattr(msg, "target_component", None)
            if component is not None and component not in (0, self.config.compid):
                self.counters["ignored_other_target"] += 1
                continue
            self.counters["received"] += 1
            handler = self._HANDLERS.get(kind)
            if handler is not None:
                handler(self, msg)

    def _peer(self, msg) -> tuple[int, int]:
        return msg.get_srcSystem(), msg.get_srcComponent()

    # --- commands -------------------------------------------------------------------------------------------

    def _on_command_long(self, msg) -> None:
        params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        # MAVLink's command protocol: a sender that missed the ACK resends with confirmation > 0. The command
        # already ran, so answer with the same result instead of running it again (a second RTL after the
        # vehicle landed and disarmed would be DENIED, and a second MISSION_START would restart the mission).
        key = (self._peer(msg), msg.command, tuple(params))
        if msg.confirmation > 0 and self._last_command is not None and self._last_command[0] == key:
            self.counters["commands_resent"] += 1
            sysid, compid = self._peer(msg)
            self._conn.mav.command_ack_send(msg.command, self._last_command[1], 0, 0, sysid, compid)
            return
        result = self._command(msg, msg.command, params, frame=None)
        self._last_command = (key, result)

    def _on_command_int(self, msg) -> None:
        params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.x * 1e-7, msg.y * 1e-7, msg.z]
        self._command(msg, msg.command, params, frame=msg.frame)

    def _command(self, msg, command: int, p: list[float], frame: int | None) -> int:
        self.counters["commands"] += 1
        handler = self._COMMANDS.get(command)
        result = handler(self, p, frame, msg) if handler is not None else RESULT_UNSUPPORTED
        sysid, compid = self._peer(msg)
        self._conn.mav.command_ack_send(command, result, 0, 0, sysid, compid)
        if result == RESULT_ACCEPTED and command == CMD_REQUEST_MESSAGE:
            self._send_requested(int(p[0]))
        elif result == RESULT_ACCEPTED and command in _ANSWERS:
            self._send_requested(_ANSWERS[command])
        return result

    def _cmd_arm(self, p, frame, msg) -> int:
        s = self._state
        if p[0] >= 0.5:
            if s.armed:
                return RESULT_ACCEPTED
            if self._arm_refusal() is not None:
                return RESULT_DENIED
            self._set_armed(True)
            return RESULT_ACCEPTED
        if not s.armed:
            return RESULT_ACCEPTED
        if not s.landed and round(p[1]) != _FORCE_DISARM:
            return RESULT_DENIED  # no disarming in the air without the force magic
        self._set_armed(False, "commanded" if s.landed else "forced in flight")
        return RESULT_ACCEPTED

    def _arm_refusal(self) -> str | None:
        """Why arming would be DENIED now (the pre-arm checks: SYS_STATUS's PREARM_CHECK health), or None."""
        if self._state.battery_fraction <= self.model.reserve_fraction:
            return "battery at its reserve"
        if self.config.autopilot == "ardupilot" and self._mode in (Mode.MISSION, Mode.RTL, Mode.LAND):
            return "mode not armable"  # ArduPilot's words
        return None

    def _cmd_takeoff(self, p, frame, msg) -> int:
        s = self._state
        if not s.armed:
            return RESULT_DENIED
        if not s.landed:
            return RESULT_DENIED
        altitude = p[6]
        if not math.isfinite(altitude) or (self.config.autopilot == "px4" and frame is None and altitude <= 0):
            altitude_rel = self._param("takeoff_alt")
        elif self.config.autopilot == "px4" and frame in (None, FRAME_GLOBAL, FRAME_GLOBAL_INT):
            altitude_rel = altitude - self.config.home_alt_m  # PX4: param7 is AMSL
        else:
            altitude_rel = altitude  # ArduPilot (and relative frames): above home
        if altitude_rel <= 0.5:
            return RESULT_DENIED
        goal = self._climb_target(s, altitude_rel)
        if self.config.autopilot == "ardupilot" and not self._fixed_wing:
            if self._mode != Mode.GUIDED:
                return RESULT_FAILED  # ArduCopter takes off only in GUIDED
            self._guided_target = goal
            return RESULT_ACCEPTED
        self._set_mode(Mode.TAKEOFF)
        self._guided_target = goal
        return RESULT_ACCEPTED

    def _cmd_land(self, p, frame, msg) -> int:
        if self.config.autopilot == "ardupilot" and self._fixed_wing:
            return RESULT_UNSUPPORTED  # ArduPlane lands through a mission's NAV_LAND
        if not self._state.armed:
            return RESULT_DENIED
        self._set_mode(Mode.LAND)
        return RESULT_ACCEPTED

    def _cmd_rtl(self, p, frame, msg) -> int:
        if not self._state.armed:
            return RESULT_DENIED
        self._set_mode(Mode.RTL)
        return RESULT_ACCEPTED

    def _cmd_mission_start(self, p, frame, msg) -> int:
        if not self._flyable():
            return RESULT_DENIED
        if not self._state.armed:
            return RESULT_DENIED
        first = max(int(p[0]) if math.isfinite(p[0]) else 0, self._first_item())  # ArduPilot: 0 is home, start at 1
        if not 0 <= first < len(self._mission):
            return RESULT_DENIED
        if self.config.autopilot == "ardupilot" and self._mode == Mode.MISSION and not self._mission_done:
            return RESULT_ACCEPTED  # ArduPilot starts or resumes: a mission already running in AUTO goes on
        self._current, self._mission_done, self._item_phase = first, False, 0
        self._set_mode(Mode.MISSION)
        self._send_mission_current()
        return RESULT_ACCEPTED

    def _cmd_set_mode(self, p, frame, msg) -> int:
        name = mode_from_set_mode(self.config.autopilot, self._mav_type, p[0], p[1], p[2])
        mode = _SELECTABLE[self._table].get(name) if name is not None else None
        if mode is None:
            return RESULT_UNSUPPORTED
        if mode == Mode.MISSION and not self._flyable():
            return RESULT_DENIED
        if mode == Mode.LAND and self.config.autopilot == "ardupilot" and self._fixed_wing:
            return RESULT_UNSUPPORTED
        if mode == Mode.TAKEOFF:
            self._guided_target = None
        self._set_mode(mode)
        if mode == Mode.MISSION:
            self._send_mission_current()
        return RESULT_ACCEPTED

    def _cmd_change_speed(self, p, frame, msg) -> int:
        speed = p[1]
        if not math.isfinite(speed) or speed <= 0:
            return RESULT_DENIED
        speed = float(np.clip(speed, self.model.min_speed_mps, self.model.max_speed_mps))
        with self._lock:
            self._state = replace(self._state, speed_setpoint_mps=speed)
        self._event(f"speed {speed:g} m/s")
        return RESULT_ACCEPTED

    def _cmd_request_message(self, p, frame, msg) -> int:
        return RESULT_ACCEPTED if int(p[0]) in self._REQUESTABLE else RESULT_UNSUPPORTED

    def _cmd_ok(self, p, frame, msg) -> int:
        return RESULT_ACCEPTED

    def _cmd_set_interval(self, p, frame, msg) -> int:
        msgid, interval_us = int(p[0]), p[1]
        if msgid not in self._intervals or msgid == MSG["HEARTBEAT"]:
            return RESULT_UNSUPPORTED
        if interval_us == -1:
            self._intervals[msgid] = None
        elif interval_us == 0:
            self._intervals[msgid] = self._default_intervals()[msgid]
        elif interval_us > 0:
            self._intervals[msgid] = interval_us * 1e-6
        else:
            return RESULT_DENIED
        self._next_due[msgid] = self._state.time_s
        return RESULT_ACCEPTED

    _COMMANDS: ClassVar[dict[int, Callable]] = {
        CMD_ARM: _cmd_arm, CMD_NAV_TAKEOFF: _cmd_takeoff, CMD_NAV_LAND: _cmd_land, CMD_NAV_RTL: _cmd_rtl,
        CMD_MISSION_START: _cmd_mission_start, CMD_DO_SET_MODE: _cmd_set_mode, CMD_DO_CHANGE_SPEED: _cmd_change_speed,
        CMD_REQUEST_MESSAGE: _cmd_request_message, CMD_REQUEST_CAPABILITIES: _cmd_ok, CMD_GET_HOME: _cmd_ok,
        CMD_SET_INTERVAL: _cmd_set_interval, CMD_REQUEST_PROTOCOL_VERSION: _cmd_ok,
    }  # fmt: skip

    # --- mission protocol (vehicle side) ---------------------------------------------------------------

    def _on_mission_count(self, msg) -> None:
        peer, mission_type = self._peer(msg), getattr(msg, "mission_type", 0)
        if mission_type != MISSION_TYPE_MISSION:  # no fence or rally storage: only an empty one is accepted
            result = MISSION_ACCEPTED if msg.count == 0 else MISSION_UNSUPPORTED
            self._conn.mav.mission_ack_send(*peer, result, mission_type)
            return
        if msg.count == 0:
            self._clear_mission()
            self._conn.mav.mission_ack_send(*peer, MISSION_ACCEPTED, mission_type)
            return
        self._transfer = _Transfer("upload", peer, mission_type, msg.count, items=[])
        self._request_next()

    def _request_next(self) -> None:
        t = self._transfer
        self._conn.mav.mission_request_int_send(t.peer[0], t.peer[1], t.next_seq, t.mission_type)
        t.deadline = self._clock() + self.config.protocol_timeout_s

    def _on_mission_item(self, msg) -> None:
        t = self._transfer
        if t is None or t.kind != "upload" or self._peer(msg) != t.peer:
            return
        if msg.seq != t.next_seq:  # a duplicate or one from the future: ask again for the one we need
            self._request_next()
            return
        item = MissionItem.from_message(msg)
        if msg.seq == 0 and self._home_offset():
            item = self._home_item(item)  # ArduPilot: seq 0 is home
        check = item.check()
        if check != MISSION_ACCEPTED:
            self._conn.mav.mission_ack_send(t.peer[0], t.peer[1], check, t.mission_type)
            self._event(f"mission upload refused at item {msg.seq} (MAV_MISSION_RESULT {check})")
            self._transfer = None
            return
        t.items.append(item)
        t.next_seq += 1
        t.retries = 0
        if t.next_seq < t.count:
            self._request_next()
            return
        with self._lock:
            self._mission = t.items
        self._current, self._mission_done, self._item_phase = self._first_item(), False, 0
        self._transfer = None
        self._conn.mav.mission_ack_send(t.peer[0], t.peer[1], MISSION_ACCEPTED, t.mission_type)
        self._event(f"mission uploaded: {len(t.items)} items")
        if self._mode == Mode.MISSION:
            self._send_mission_current()

    def _on_mission_request_list(self, msg) -> None:
        peer, mission_type = self._peer(msg), getattr(msg, "mission_type", 0)
        count = len(self._mission) if mission_type == MISSION_TYPE_MISSION else 0
        self._conn.mav.mission_count_send(peer[0], peer[1], count, mission_type)
        if count:
            self._transfer = _Transfer(
                "download", peer, mission_type, count, deadline=self._clock() + self.config.protocol_timeout_s
            )

    def _on_mission_request(self, msg) -> None:
        peer, mission_type = self._peer(msg), getattr(msg, "mission_type", 0)
        if mission_type != MISSION_TYPE_MISSION or not 0 <= msg.seq < len(self._mission):
            self._conn.mav.mission_ack_send(peer[0], peer[1], MISSION_INVALID_SEQUENCE, mission_type)
            return
        i = self._mission[msg.seq]
        if msg.get_type() == "MISSION_REQUEST":  # the deprecated float form
            self._conn.mav.mission_item_send(peer[0], peer[1], i.seq, i.frame, i.command, int(i.seq == self._current), i.autocontinue,
                                             i.param1, i.param2, i.param3, i.param4, i.x * 1e-7, i.y * 1e-7, i.z, i.mission_type)  # fmt: skip
        else:
            self._conn.mav.mission_item_int_send(peer[0], peer[1], i.seq, i.frame, i.command, int(i.seq == self._current), i.autocontinue,
                                                 i.param1, i.param2, i.param3, i.param4, i.x, i.y, i.z, i.mission_type)  # fmt: skip
        if self._transfer is not None and self._transfer.kind == "download":
            self._transfer.next_seq = msg.seq + 1
            self._transfer.deadline = self._clock() + self.config.protocol_timeout_s

    def _on_mission_ack(self, msg) -> None:
        if self._transfer is not None and self._transfer.kind == "download" and self._peer(msg) == self._transfer.peer:
            self._transfer = None  # the ground station has the whole mission

    def _on_mission_clear_all(self, msg) -> None:
        peer, mission_type = self._peer(msg), getattr(msg, "mission_type", 0)
        if mission_type in (MISSION_TYPE_MISSION, MISSION_TYPE_ALL):
            self._clear_mission()
        self._conn.mav.mission_ack_send(peer[0], peer[1], MISSION_ACCEPTED, mission_type)

    def _on_mission_set_current(self, msg) -> None:
        if 0 <= msg.seq < len(self._mission):
            seq = max(msg.seq, self._first_item())  # ArduPilot: home (0) cannot be current
            self._current, self._mission_done, self._item_phase = seq, False, 0
        self._send_mission_current()

    def _clear_mission(self) -> None:
        with self._lock:
            self._mission = []
        self._current, self._mission_done, self._item_phase = 0, False, 0
        self._event("mission cleared")
        if self._mode == Mode.MISSION:
            self._set_mode(Mode.HOLD)

    def _service_transfer(self) -> None:
        """Vehicle-side timeouts: re-request a missing upload item (or re-send the download's count), then give up."""
        t = self._transfer
        if t is None or self._clock() < t.deadline:
            return
        if t.retries >= self.config.protocol_retries:
            if t.kind == "upload":
                self._conn.mav.mission_ack_send(t.peer[0], t.peer[1], MISSION_CANCELLED, t.mission_type)
                self._event(f"mission upload timed out at item {t.next_seq}")
            self._transfer = None
            return
        t.retries += 1
        if t.kind == "upload":
            self._request_next()
        elif t.next_seq == 0:  # the count may have been lost
            self._conn.mav.mission_count_send(t.peer[0], t.peer[1], t.count, t.mission_type)
            t.deadline = self._clock() + self.config.protocol_timeout_s
        else:
            self._transfer = None  # downloads are driven by the ground station: it re-requests

    # --- parameters -----------------------------------------------------------------------------------

    def _parameter_table(self) -> dict[str, _Param]:
        """A few parameters that drive the simulation, in the autopilot's own names, with the ranges a PARAM_SET
        may set (PX4's NAV_ACC_RAD range; the others sensible bounds of this simulation)."""
        c, m = self.config, self.model
        altitude = {"low": 1.0, "high": 1000.0}
        table = {
            "takeoff_alt": _Param("takeoff_alt", c.takeoff_alt_m, **altitude),
            "rtl_alt": _Param("rtl_alt", c.rtl_alt_m, **altitude),
            "acceptance": _Param("acceptance", c.acceptance_radius_m, 0.05, 200.0),
            "cruise": _Param("cruise", m.cruise_speed_mps, m.min_speed_mps or 0.1, m.max_speed_mps),
            "sysid": _Param("sysid", float(c.sysid), 1.0, 255.0, writable=False),  # fixed for the vehicle's life
        }
        if c.autopilot == "px4":
            speed = "FW_AIRSPD_TRIM" if self._fixed_wing else "MPC_XY_CRUISE"
            names = {"MIS_TAKEOFF_ALT": "takeoff_alt", "RTL_RETURN_ALT": "rtl_alt", "NAV_ACC_RAD": "acceptance",
                     speed: "cruise", "MAV_SYS_ID": "sysid"}  # fmt: skip
            table["sysid"] = replace(table["sysid"], param_type=mavlink.MAV_PARAM_TYPE_INT32)
        else:
            rtl = "RTL_ALTITUDE" if self._fixed_wing else "RTL_ALT"
            names = {"PILOT_TKOFF_ALT": "takeoff_alt", rtl: "rtl_alt", "WPNAV_RADIUS": "acceptance",
                     "WPNAV_SPEED": "cruise", "SYSID_THISMAV": "sysid"}  # fmt: skip
            centimetres = {"takeoff_alt", "acceptance", "cruise"} | ({"rtl_alt"} if not self._fixed_wing else set())
            for key in centimetres:
                table[key] = replace(table[key], scale=100.0)
            table["sysid"] = replace(table["sysid"], param_type=mavlink.MAV_PARAM_TYPE_INT16)  # AP_Int16
        return {name: table[key] for name, key in names.items()}

    def _param(self, key: str) -> float:
        for param in self._params.values():
            if param.key == key:
                return param.value
        raise KeyError(key)

    def _wire_value(self, param: _Param) -> float:
        """PARAM_VALUE.param_value: REAL32 as is; an integer as the autopilot encodes it (its AUTOPILOT_VERSION
        says which): PX4 copies the int's bytes into the float (PARAM_ENCODE_BYTEWISE), ArduPilot casts it
        (PARAM_ENCODE_C_CAST)."""
        value = param.value * param.scale
        if param.param_type == mavlink.MAV_PARAM_TYPE_REAL32:
            return float(value)
        if self.config.autopilot == "px4":
            return struct.unpack("<f", struct.pack("<i", round(value)))[0]
        return float(round(value))

    def _send_param(self, index: int) -> None:
        name = list(self._params)[index]
        param = self._params[name]
        count = len(self._params)
        self._conn.mav.param_value_send(name.encode(), self._wire_value(param), param.param_type, count, index)

    def _on_param_request_list(self, msg) -> None:
        for index in range(len(self._params)):
            self._send_param(index)

    def _on_param_request_read(self, msg) -> None:
        name = _param_name(msg)
        names = list(self._params)
        if msg.param_index >= 0 and msg.param_index < len(names):
            self._send_param(msg.param_index)
        elif name in self._params:
            self._send_param(names.index(name))  # an unknown name gets no answer, as on PX4

    def _on_param_set(self, msg) -> None:
        """Set a writable parameter to a finite value within its range. Every PARAM_SET of a known parameter is
        answered with PARAM_VALUE holding the value now in force, as PX4 and ArduPilot do: a refused one (out
        of range, NaN, read-only) thus reads back unchanged. An unknown name gets no answer, as on PX4."""
        name = _param_name(msg)
        if name not in self._params:
            return
        param = self._params[name]
        value = msg.param_value / param.scale  # (the only integer parameter is read-only: no decoding needed)
        if param.writable and math.isfinite(value) and param.low <= value <= param.high:
            param.value = value
            if param.key == "cruise":
                with self._lock:
                    self._state = replace(self._state, speed_setpoint_mps=value)
        else:
            self._event(f"PARAM_SET {name} {msg.param_value:g} refused")
        self._send_param(list(self._params).index(name))

    _HANDLERS: ClassVar[dict[str, Callable]] = {
        "COMMAND_LONG": _on_command_long, "COMMAND_INT": _on_command_int,
        "MISSION_COUNT": _on_mission_count, "MISSION_ITEM_INT": _on_mission_item, "MISSION_ITEM": _on_mission_item,
        "MISSION_REQUEST_LIST": _on_mission_request_list, "MISSION_REQUEST_INT": _on_mission_request,
        "MISSION_REQUEST": _on_mission_request, "MISSION_ACK": _on_mission_ack, "MISSION_CLEAR_ALL": _on_mission_clear_all,
        "MISSION_SET_CURRENT": _on_mission_set_current, "PARAM_REQUEST_LIST": _on_param_request_list,
        "PARAM_REQUEST_READ": _on_param_request_read, "PARAM_SET": _on_param_set,
    }  # fmt: skip

    # --- sending ---------------------------------------------------------------------------------------

    def _default_intervals(self) -> dict[int, float | None]:
        telemetry = 1.0 / self.config.telemetry_rate_hz
        imu = 1.0 / self.errors.imu_rate_hz if self.config.raw_sensors else None
        gnss = 1.0 / self.errors.gnss_rate_hz if self.config.raw_sensors else None
        return {
            MSG["HEARTBEAT"]: 1.0, MSG["SYS_STATUS"]: 1.0, MSG["BATTERY_STATUS"]: 1.0, MSG["EXTENDED_SYS_STATE"]: 1.0,
            MSG["MISSION_CURRENT"]: 1.0, MSG["HOME_POSITION"]: 5.0, MSG["GLOBAL_POSITION_INT"]: telemetry,
            MSG["LOCAL_POSITION_NED"]: telemetry, MSG["ATTITUDE_QUATERNION"]: telemetry, MSG["ATTITUDE"]: telemetry,
            MSG["SIM_STATE"]: telemetry, MSG["HIGHRES_IMU"]: imu, MSG["GPS_RAW_INT"]: gnss,
            MSG["VFR_HUD"]: 1.0 / self.config.vfr_hud_rate_hz,
        }  # fmt: skip

    def _send_streams(self, force: bool = False) -> None:
        t = self._state.time_s
        due = []
        for msgid, period in self._intervals.items():
            if period is None:
                continue
            if force or t + 1e-9 >= self._next_due.get(msgid, 0.0):
                due.append(msgid)
                self._next_due[msgid] = max(self._next_due.get(msgid, t) + period, t + 0.5 * period)
        now = self._clock()
        if MSG["HEARTBEAT"] not in due and now - self._last_heartbeat_wall >= 1.0:
            due.append(MSG["HEARTBEAT"])  # at least 1 Hz of wall time, whatever the speed-up
        estimate = None
        for msgid in due:
            if msgid in _ESTIMATE_MSGS:
                if estimate is None:
                    estimate = self._estimate()
                self._send_estimate(msgid, *estimate)
            else:
                self._SENDERS[msgid](self)

    def _send_requested(self, msgid: int) -> None:
        if msgid in _ESTIMATE_MSGS:
            self._send_estimate(msgid, *self._estimate())
        else:
            self._SENDERS[msgid](self)

    def _send_heartbeat(self) -> None:
        s = self._state
        name = self._mode_name(self._mode)
        base = base_mode_of(self.config.autopilot, self._mav_type, name, s.armed)  # the autopilot's flags for the mode
        autopilot = 12 if self.config.autopilot == "px4" else 3  # MAV_AUTOPILOT_PX4, _ARDUPILOTMEGA
        status = 4 if s.armed else 3  # ACTIVE, STANDBY
        if s.armed and s.battery_fraction < self.model.reserve_fraction:
            status = 5  # CRITICAL
        custom = custom_mode_of(self.config.autopilot, self._mav_type, name)
        self._conn.mav.heartbeat_send(self._mav_type, autopilot, base, custom, status)
        self._last_heartbeat_wall = self._clock()

    def _send_sys_status(self) -> None:
        s = self._state
        volts = self.model.battery_voltage_v(s.battery_fraction)
        amps = self._power_w(s) / volts
        sensors = _SENSORS | _SENSOR_BATTERY | _PREARM
        healthy = sensors if s.armed or self._arm_refusal() is None else sensors & ~_PREARM
        self._conn.mav.sys_status_send(sensors, sensors, healthy, 200, int(volts * 1000), int(amps * 100),
                                       round(100 * s.battery_fraction), 0, 0, 0, 0, 0, 0)  # fmt: skip

    def _power_w(self, s: VehicleState) -> float:
        if not s.armed:
            return 0.0
        if s.landed:
            return self.model.idle_power_w
        return self.model.power_w(float(np.hypot(*s.velocity_ned_mps[:2])), -float(s.velocity_ned_mps[2]))

    def _send_battery_status(self) -> None:
        s = self._state
        volts = self.model.battery_voltage_v(s.battery_fraction)
        power = self._power_w(s)
        used_wh = (1.0 - s.battery_fraction) * self.model.battery_wh
        cells = [int(volts / self.model.battery_cells * 1000)] * min(self.model.battery_cells, 10)
        cells += [65535] * (10 - len(cells))
        remaining = self.model.endurance_s(battery_fraction=s.battery_fraction) if s.armed else 0
        self._conn.mav.battery_status_send(
            0,
            0,
            3,
            32767,
            cells,
            int(power / volts * 100),
            int(used_wh / volts * 1000),
            int(used_wh * 36),
            round(100 * s.battery_fraction),
            int(remaining),
            1 if s.battery_fraction > self.model.reserve_fraction else 3,
        )  # fmt: skip  (id, ALL, LIPO, no temperature, ..., charge state OK or CRITICAL)

    def _send_extended_sys_state(self) -> None:
        s = self._state
        if s.landed:
            landed = 1  # ON_GROUND
        elif self._mode == Mode.LAND or (self._mode == Mode.RTL and self._rtl_phase == 2 and not self._fixed_wing):
            landed = 4  # LANDING
        elif self._mode == Mode.TAKEOFF:
            landed = 3  # TAKEOFF
        else:
            landed = 2  # IN_AIR
        self._conn.mav.extended_sys_state_send(0, landed)

    def _send_mission_current(self) -> None:
        """MISSION_CURRENT with its MAVLink 2 extensions: total (ArduPilot: home excluded; UINT16_MAX: no mission),
        mission_state (MISSION_STATE) and mission_mode (1: in mission mode, 2: suspended)."""
        total = len(self._mission) - self._home_offset()
        if not self._flyable():
            total, state = 0xFFFF, 1  # NO_MISSION
        elif self._mission_done:
            state = 5  # COMPLETE
        elif self._mode == Mode.MISSION:
            state = 3  # ACTIVE
        else:
            state = 2 if self._current == self._first_item() else 4  # NOT_STARTED, PAUSED
        self._conn.mav.mission_current_send(self._current, total, state, 1 if self._mode == Mode.MISSION else 2)

    def _send_home(self) -> None:
        lat, lon, alt = self.home_lla
        self._conn.mav.home_position_send(round(lat * 1e7), round(lon * 1e7), round(alt * 1000),
                                          0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(self._state.time_s * 1e6))  # fmt: skip

    def _send_autopilot_version(self) -> None:
        capabilities = (
            1 | 2 | 4 | 8 | 8192
        )  # MAV_PROTOCOL_CAPABILITY_ MISSION_FLOAT, PARAM_FLOAT, MISSION_INT, COMMAND_INT, MAVLINK2
        capabilities |= (
            mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
            if self.config.autopilot == "px4"
            else mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
        )  # how integer parameters travel
        version = (
            (1 << 24) | (14 << 16) | (0 << 8) | 255
        )  # 1.14.0 "official" (PX4's encoding); a fake but sensible number
        uid = 0x5F5F000000000000 | self.config.sysid
        self._conn.mav.autopilot_version_send(
            capabilities, version, version, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0x534B, 0x5349, uid
        )

    def _estimate(self):
        s = self._state
        position, q = estimated_pose(s.position_ned_m, s.attitude_ned_frd, s.time_s, self.errors, self._error_state)
        velocity = s.velocity_ned_mps + self._rng.normal(0.0, self.errors.velocity_noise_mps, 3)
        return position, q, velocity

    def _send_estimate(self, msgid: int, position, q, velocity) -> None:
        s = self._state
        ms = int(s.time_s * 1000) & 0xFFFFFFFF
        rates = self._true_gyro  # the estimator's rates are bias-compensated
        if msgid == MSG["GLOBAL_POSITION_INT"]:
            lat, lon, alt = self._ned_to_lla(position)
            heading = math.degrees(euler_from_quat_ned(q)[2]) % 360.0
            self._conn.mav.global_position_int_send(
                ms, round(float(lat) * 1e7), round(float(lon) * 1e7), round(float(alt) * 1000),
                round(-position[2] * 1000), *(round(v * 100) for v in velocity), round(heading * 100) % 36000,
            )  # fmt: skip
        elif msgid == MSG["LOCAL_POSITION_NED"]:
            self._conn.mav.local_position_ned_send(ms, *(float(v) for v in position), *(float(v) for v in velocity))
        elif msgid == MSG["ATTITUDE_QUATERNION"]:
            self._conn.mav.attitude_quaternion_send(ms, *(float(v) for v in q), *(float(v) for v in rates))
        elif msgid == MSG["VFR_HUD"]:
            self._send_vfr_hud(position, q, velocity)
        else:
            self._conn.mav.attitude_send(ms, *euler_from_quat_ned(q), *(float(v) for v in rates))

    def _send_vfr_hud(self, position, q, velocity) -> None:
        """VFR_HUD from the estimate: still air, so airspeed is the fixed-wing's held speed (rotorcraft: ground
        speed, as ArduCopter's estimate gives); throttle is the power drawn as a share of that at full speed."""
        s = self._state
        ground_speed = float(np.hypot(velocity[0], velocity[1]))
        airspeed = s.speed_mps if self._fixed_wing else ground_speed
        heading = round(math.degrees(euler_from_quat_ned(q)[2])) % 360
        full = self.model.power_w(self.model.max_speed_mps)
        throttle = round(float(np.clip(100.0 * self._power_w(s) / full, 0.0, 100.0))) if s.armed and not s.landed else 0
        _lat, _lon, alt = self._ned_to_lla(position)
        self._conn.mav.vfr_hud_send(float(airspeed), ground_speed, heading, throttle, float(alt), -float(velocity[2]))

    def _send_protocol_version(self) -> None:
        send_protocol_version(self._conn.mav)  # MAVLink 2, and MAVLink 1 (pymavlink decodes both)

    def _send_sim_state(self) -> None:
        """SIM_STATE: the simulator's TRUTH (simulation only; a real autopilot has none to send)."""
        s = self._state
        lat, lon, alt = self._ned_to_lla(s.position_ned_m)
        lat, lon = float(lat), float(lon)
        self._conn.mav.sim_state_send(
            *(float(v) for v in s.attitude_ned_frd), *euler_from_quat_ned(s.attitude_ned_frd),
            *(float(v) for v in self._true_accel), *(float(v) for v in self._true_gyro),
            lat, lon, float(alt), 0.0, 0.0, *(float(v) for v in s.velocity_ned_mps),
            round(lat * 1e7), round(lon * 1e7),
        )  # fmt: skip

    def _send_highres_imu(self) -> None:
        s = self._state
        gyro, accel = corrupt_imu(self._true_gyro, self._true_accel, self.errors, self._rng)
        mag = quat_rotate(quat_conjugate(s.attitude_ned_frd), _EARTH_FIELD_GAUSS)
        altitude = self.config.home_alt_m + s.altitude_m
        pressure = 1013.25 * (1.0 - 2.25577e-5 * altitude) ** 5.25588  # hPa, ISA troposphere
        airspeed = s.speed_mps if self._fixed_wing else 0.0
        diff = 0.5 * 1.225 * airspeed**2 / 100.0  # hPa
        self._conn.mav.highres_imu_send(int(s.time_s * 1e6), *(float(v) for v in accel), *(float(v) for v in gyro),
                                        *(float(v) for v in mag), pressure, diff, altitude, 15.0, 0x1FFF, 0)  # fmt: skip

    def _send_gps_raw(self) -> None:
        s = self._state
        fix, sigma = gnss_fix(s.position_ned_m, s.time_s, self.errors, self._error_state)
        lat, lon, alt = self._ned_to_lla(fix)
        velocity = s.velocity_ned_mps + self._rng.normal(0.0, self.errors.velocity_noise_mps, 3)
        ground_speed = float(np.hypot(*velocity[:2]))
        cog = (math.degrees(math.atan2(velocity[1], velocity[0])) % 360.0) if ground_speed > 0.2 else 0.0
        self._conn.mav.gps_raw_int_send(
            int(s.time_s * 1e6), 3, round(float(lat) * 1e7), round(float(lon) * 1e7), round(float(alt) * 1000),
            80, 120, round(ground_speed * 100), round(cog * 100) % 36000, 14, round(float(alt) * 1000),
            round(sigma[0] * 1000), round(sigma[2] * 1000), round(self.errors.velocity_noise_mps * 1000), 0,
        )  # fmt: skip

    _SENDERS: ClassVar[dict[int, Callable]] = {
        MSG["HEARTBEAT"]: _send_heartbeat, MSG["SYS_STATUS"]: _send_sys_status, MSG["BATTERY_STATUS"]: _send_battery_status,
        MSG["EXTENDED_SYS_STATE"]: _send_extended_sys_state, MSG["MISSION_CURRENT"]: _send_mission_current,
        MSG["HOME_POSITION"]: _send_home, MSG["AUTOPILOT_VERSION"]: _send_autopilot_version,
        MSG["SIM_STATE"]: _send_sim_state, MSG["HIGHRES_IMU"]: _send_highres_imu, MSG["GPS_RAW_INT"]: _send_gps_raw,
        MSG["PROTOCOL_VERSION"]: _send_protocol_version,
    }  # fmt: skip
    _REQUESTABLE = set(_SENDERS) | set(_ESTIMATE_MSGS)

    # --- frames ------------------------------------------------------------------------------------------

    def _ned_to_lla(self, ned: np.ndarray):
        ned = np.asarray(ned, dtype=np.float64)
        lon, lat, h = enu2geodetic(
            ned[..., 1],
            ned[..., 0],
            -ned[..., 2],
            LonLatAlt(self.config.home_lon, self.config.home_lat, self.config.home_alt_m),
        )
        return lat, lon, h

    def _lla_to_ned(self, lat: float, lon: float, alt: float) -> tuple[float, float, float]:
        e, n, u = geodetic2enu(
            lon, lat, alt, LonLatAlt(self.config.home_lon, self.config.home_lat, self.config.home_alt_m)
        )
        return float(n), float(e), -float(u)

    def _truth_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        with self._lock:
            times = np.array(self._truth_t)
            p = np.array(self._truth_p)
            q = np.array(self._truth_q)
        return times, p, q


def _param_name(msg) -> str:
    """PARAM_REQUEST_READ / PARAM_SET's param_id as text (pymavlink gives str or bytes, NUL-padded)."""
    name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
    return name.rstrip("\x00")


# Earth's magnetic field over southern Sweden, NED, gauss (WMM, roughly): what the magnetometer reads.
_EARTH_FIELD_GAUSS = np.array([0.16, 0.01, 0.48])
