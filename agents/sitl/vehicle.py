"""The simulated MAVLink 2 vehicle (SITL): a platform model flown by a small autopilot, over real MAVLink.

No PX4 or ArduPilot SITL can be installed here, so skyfuse ships this one
(issue 6). It flies `agents.platforms` kinematics and speaks the parts of
MAVLink that ground stations and mavsdk_server rely on. Its parts:

- `autopilot`: the pure `step(nav, vehicle, mission, airframe) → Guidance`,
  the modes and the mission items' phases;
- `mission_server`: the mission protocol (upload, download, clear, set current);
- `commands`: COMMAND_LONG / COMMAND_INT and their COMMAND_ACKs;
- `parameters`: the few real parameters, in the imitated autopilot's names;
- `streams`: which messages go out at which rates, and what they say;
- `truth`: the true track and IMU; `errors`: what the estimate and the raw
  sensors make of them; `home_frame`: local NED about home ↔ WGS84.

This module is the loop that ties them together: receive, service the mission
transfer, step the autopilot and the kinematics, send what is due, pace.

Time: simulated seconds from boot, `time_s`; every message carries it
(time_boot_ms, time_usec). With `speedup` K the simulated clock runs K×
wall time. Protocol timeouts (mission retries) are in wall seconds, since the
peer on the other end lives in wall time.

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

import os
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from typing import Self

import numpy as np

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink is imported anywhere through this module

from agents.mavlink.link import mavlink
from agents.mavlink.mission import MissionItem
from agents.platforms import PlatformModel, VehicleState
from agents.platforms import step as fly
from agents.sitl import autopilot
from agents.sitl.autopilot import (
    MODE_NAMES,
    Airframe,
    CurrentChanged,
    Effect,
    Event,
    ItemReached,
    Mode,
    ModeSet,
    NavState,
    SpeedSetpoint,
    initial_mode,
    with_mode,
)
from agents.sitl.commands import Commands
from agents.sitl.config import SitlConfig, SitlError
from agents.sitl.errors import ErrorModel
from agents.sitl.home_frame import HomeFrame
from agents.sitl.mission_server import MissionServer
from agents.sitl.parameters import Parameters
from agents.sitl.streams import Streams
from agents.sitl.truth import TruthRecorder
from mapping.geo import LonLatAlt
from mapping.pose import Trajectory, ned2enu, quat_ned_frd_to_enu_flu

_PLATFORM_MAV_TYPE = {"rotary": mavlink.MAV_TYPE_HELICOPTER, "fixed_wing": mavlink.MAV_TYPE_FIXED_WING,
                      "multicopter": mavlink.MAV_TYPE_QUADROTOR}  # fmt: skip
_HOLDING_MODES = (Mode.HOLD, Mode.MANUAL, Mode.GUIDED, Mode.LAND)  # entering one ends any loiter about a centre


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
        self.clock = clock  # the wall clock: paces the simulation (speedup) and times the protocol; injectable
        self.model = PlatformModel.preset(config.platform)
        self.errors = config.errors if config.errors is not None else ErrorModel.per_vehicle(config.sysid)
        self.fixed_wing = not self.model.can_hover
        self.mav_type = _PLATFORM_MAV_TYPE[self.model.kind]
        self.table = "px4" if config.autopilot == "px4" else ("plane" if self.fixed_wing else "copter")
        self.frame = HomeFrame(config.home)
        self._on_event = on_event
        self._dt = 1.0 / config.physics_rate_hz
        self._lock = threading.Lock()  # guards `_state`, which other threads read
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.conn = None
        self._state = VehicleState(mode=initial_mode(config.autopilot).value)
        self.nav = NavState(mode=initial_mode(config.autopilot))
        self._landed_since: float | None = None
        self._has_flown = False
        self.recorder = TruthRecorder(self._state)
        self.params = Parameters(config, self.model)
        self.missions = MissionServer(config, clock, hooks=self)
        self.streams = Streams(self, clock)
        self.commands = Commands(self)
        self.counters = {"received": 0, "ignored_other_target": 0, "commands": 0, "commands_resent": 0}

    # --- public ----------------------------------------------------------------------------------

    @property
    def home(self) -> LonLatAlt:
        """Home (lon, lat degrees; alt AMSL m)."""
        return self.config.home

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
        return self.nav.mode

    @property
    def mission(self) -> list[MissionItem]:
        return list(self.missions.mission.items)

    @property
    def truth(self) -> Trajectory:
        """The true trajectory so far: `mapping.pose.Trajectory`, local ENU (about home) world-from-body (FLU),
        at every physics step, times in simulated seconds since boot."""
        times, p, q = self.recorder.arrays()
        return Trajectory(times, quat_ned_frd_to_enu_flu(q), ned2enu(p))

    def truth_geodetic(self) -> tuple[np.ndarray, LonLatAlt]:
        """The true track so far: (times s, LonLatAlt of arrays: lon, lat degrees, alt AMSL m)."""
        times, p, _ = self.recorder.arrays()
        return times, self.frame.to_geodetic(p)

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
        self.conn = conn
        self.event(f"{self.mode_name(self.nav.mode)} on {self.config.connect}, "
                   f"{self.model.name} sysid {self.config.sysid}, {self.config.autopilot}, speedup {self.config.speedup:g}")  # fmt: skip

    def _loop(self) -> None:
        conn = self.conn
        wall0 = self.clock()
        sim0 = self._state.time_s
        try:
            self.streams.send_due(force=True)
            while not self._stop.is_set():
                self._receive()
                self.missions.service(conn.mav)
                self._advance()
                self.streams.send_due()
                target = wall0 + (self._state.time_s - sim0) / self.config.speedup
                now = self.clock()
                if now - target > 1.0:  # cannot keep up: let the simulated clock slip rather than race to catch up
                    wall0, sim0 = now, self._state.time_s
                while not self._stop.is_set():
                    wait = target - self.clock()
                    if wait <= 0:
                        break
                    if conn.select(min(wait, 0.05)):
                        self._receive()
        finally:
            conn.close()

    def _advance(self) -> None:
        """One physics step: the autopilot's target (and what it does on the way), then the kinematics."""
        guidance = autopilot.step(self.nav, self._state, self.missions.mission, self.airframe())
        for effect in guidance.effects:
            self.nav = effect.nav  # as it was when the effect happened
            self._apply(effect)
        self.nav = guidance.nav
        before = self._state  # the effects may have changed it (a speed setpoint, a loiter ended)
        new = fly(self.model, before, guidance.target, self._dt)
        hold = self.nav.hold_point
        if self.fixed_wing and guidance.target is None and before.loiter_center_ned is None and hold is not None:
            new = replace(new, loiter_center_ned=hold.copy())  # orbit the hold point, not a point abeam
        self.recorder.record(before, new, self._dt)
        with self._lock:
            self._state = replace(new, mode=self.nav.mode.value)
        self._after_step(before, self._state)

    def _apply(self, effect: Effect) -> None:
        if isinstance(effect, ItemReached):
            if effect.seq not in self.config.drop_item_reached:  # (a test's simulated loss)
                self.conn.mav.mission_item_reached_send(effect.seq)
            self.event(f"mission item {effect.seq} reached")
        elif isinstance(effect, CurrentChanged):
            self.streams.send_mission_current()
        elif isinstance(effect, ModeSet):
            self._announce_mode(effect.mode, effect.changed)
        elif isinstance(effect, SpeedSetpoint):
            self.update_state(speed_setpoint_mps=effect.speed_mps)
        elif isinstance(effect, Event):
            self.event(effect.text)

    def _after_step(self, before: VehicleState, now: VehicleState) -> None:
        if before.landed and not now.landed:
            self._has_flown = True
            self.event("took off")
        if now.landed and not before.landed:
            self._landed_since = now.time_s
            self.event("landed")
        disarm_after = self.config.auto_disarm_s
        landed_for = now.time_s - self._landed_since if self._landed_since is not None else -1.0
        if now.armed and now.landed and self._has_flown and disarm_after is not None and landed_for >= disarm_after:
            self.set_armed(False, "auto-disarmed after landing")
        low = now.battery_fraction < self.model.reserve_fraction
        if now.armed and not now.landed and low and self.nav.mode not in (Mode.RTL, Mode.LAND):
            self.event(f"battery at {100 * now.battery_fraction:.0f} %: failsafe RTL")
            self.set_mode(Mode.RTL)

    def _receive(self) -> None:
        while True:
            try:
                msg = self.conn.recv_match(blocking=False)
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
            component = getattr(msg, "target_component", None)
            if (target is not None and target not in (0, self.config.sysid)) or (
                component is not None and component not in (0, self.config.compid)
            ):
                self.counters["ignored_other_target"] += 1
                continue
            self.counters["received"] += 1
            self._dispatch(kind, msg)

    def _dispatch(self, kind: str, msg) -> None:
        mav = self.conn.mav
        if kind == "COMMAND_LONG":
            self.commands.on_command_long(msg)
        elif kind == "COMMAND_INT":
            self.commands.on_command_int(msg)
        elif kind in MissionServer.HANDLERS:
            MissionServer.HANDLERS[kind](self.missions, mav, msg)
        elif kind == "PARAM_REQUEST_LIST":
            self.params.on_request_list(mav, msg)
        elif kind == "PARAM_REQUEST_READ":
            self.params.on_request_read(mav, msg)
        elif kind == "PARAM_SET":
            self.params.on_set(mav, msg, on_cruise=lambda speed: self.update_state(speed_setpoint_mps=speed),
                               event=self.event)  # fmt: skip

    # --- for the parts: state changes ----------------------------------------------------------------------

    def airframe(self) -> Airframe:
        """The vehicle and its parameters as the autopilot's step sees them now."""
        m, p = self.model, self.params
        return Airframe(fixed_wing=self.fixed_wing, turn_radius_m=m.min_turn_radius_m, min_speed_mps=m.min_speed_mps,
                        max_speed_mps=m.max_speed_mps, acceptance_m=p.value("acceptance"),
                        takeoff_alt_m=p.value("takeoff_alt"), rtl_alt_m=p.value("rtl_alt"), frame=self.frame)  # fmt: skip

    def mode_name(self, mode: Mode) -> str:
        """`mode` as the imitated autopilot names it (agents.mavlink.modes' names: MISSION, LOITER, AUTO, GUIDED...)."""
        return MODE_NAMES[self.table][mode]

    def update_state(self, **changes) -> None:
        with self._lock:
            self._state = replace(self._state, **changes)

    def event(self, text: str) -> None:
        if self._on_event is not None:
            self._on_event(f"[t={self._state.time_s:9.2f} s] {text}")
        if self.conn is not None:
            self.conn.mav.statustext_send(mavlink.MAV_SEVERITY_INFO, text[:50].encode())

    def set_armed(self, armed: bool, why: str = "") -> None:
        if self._state.armed == armed:
            return
        self.update_state(armed=armed)
        if armed:
            self._has_flown = False
            self._landed_since = self._state.time_s if self._state.landed else None
        self.event(("armed" if armed else "disarmed") + (f" ({why})" if why else ""))

    def set_mode(self, mode: Mode, point: np.ndarray | None = None) -> None:
        changed = mode != self.nav.mode
        self.nav = with_mode(self.nav, mode, self._state.position_ned_m, self.missions.mission, point)
        self._announce_mode(mode, changed)

    def _announce_mode(self, mode: Mode, changed: bool) -> None:
        if mode in _HOLDING_MODES:
            self.update_state(loiter_center_ned=None)
        if changed:
            self.update_state(mode=mode.value)
            self.event(f"mode {self.mode_name(mode)}")
            self.streams.send_heartbeat()

    def arm_refusal(self) -> str | None:
        """Why arming would be DENIED now (the pre-arm checks: SYS_STATUS's PREARM_CHECK health), or None."""
        if self._state.battery_fraction <= self.model.reserve_fraction:
            return "battery at its reserve"
        if self.config.autopilot == "ardupilot" and self.nav.mode in (Mode.MISSION, Mode.RTL, Mode.LAND):
            return "mode not armable"  # ArduPilot's words
        return None

    # --- mission hooks (agents.sitl.mission_server.MissionHooks) -----------------------------------------------

    def mission_uploaded(self) -> None:
        self.nav = self.nav.restarted(self.missions.mission.first_item)
        if self.nav.mode == Mode.MISSION:
            self.streams.send_mission_current()

    def mission_cleared(self) -> None:
        self.nav = self.nav.restarted(0)
        self.event("mission cleared")
        if self.nav.mode == Mode.MISSION:
            self.set_mode(Mode.HOLD)

    def mission_set_current(self, seq: int | None) -> None:
        if seq is not None:
            self.nav = self.nav.restarted(seq)
        self.streams.send_mission_current()

    def current_seq(self) -> int:
        return self.nav.current
