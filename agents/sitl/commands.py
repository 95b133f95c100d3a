"""The SITL's command protocol: COMMAND_LONG and COMMAND_INT → what the vehicle does → COMMAND_ACK.

ARM/DISARM, NAV_TAKEOFF, NAV_LAND, NAV_RETURN_TO_LAUNCH, MISSION_START,
DO_SET_MODE, DO_CHANGE_SPEED, and the requests (REQUEST_MESSAGE,
REQUEST_AUTOPILOT_CAPABILITIES, GET_HOME_POSITION, REQUEST_PROTOCOL_VERSION,
SET_MESSAGE_INTERVAL). Every command gets a COMMAND_ACK: ACCEPTED, DENIED (not
now: e.g. take off while disarmed), FAILED, or UNSUPPORTED (unknown); a request
is answered with its message after the ACK. A COMMAND_LONG resent with
confirmation > 0 after a lost ACK is answered with the first result, not run
twice. The PX4 / ArduPilot differences (take-off altitudes, ArduCopter's
GUIDED take-off, ArduPlane's landing, ArduPilot's resumable AUTO) are here.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np

from agents.mavlink.link import mavlink
from agents.mavlink.modes import mode_from_set_mode
from agents.sitl.autopilot import SELECTABLE, Mode, climb_target
from agents.sitl.streams import ANSWERS

if TYPE_CHECKING:
    from agents.sitl.vehicle import SimulatedVehicle

_FORCE_DISARM = 21196  # param2 magic of MAV_CMD_COMPONENT_ARM_DISARM (no enum names it)
_ACCEPTED, _DENIED = mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_DENIED


class Commands:
    """Runs commands on `vehicle`; remembers the last COMMAND_LONG and its result, to answer a resend."""

    def __init__(self, vehicle: SimulatedVehicle):
        self.vehicle = vehicle
        self.last: tuple[tuple, int] | None = None  # ((sender, command, params), result)

    def on_command_long(self, msg) -> None:
        v = self.vehicle
        params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        # MAVLink's command protocol: a sender that missed the ACK resends with confirmation > 0. The command
        # already ran, so answer with the same result instead of running it again (a second RTL after the
        # vehicle landed and disarmed would be DENIED, and a second MISSION_START would restart the mission).
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        key = (peer, msg.command, tuple(params))
        if msg.confirmation > 0 and self.last is not None and self.last[0] == key:
            v.counters["commands_resent"] += 1
            v.conn.mav.command_ack_send(msg.command, self.last[1], 0, 0, *peer)
            return
        result = self._run(msg, msg.command, params, frame=None)
        self.last = (key, result)

    def on_command_int(self, msg) -> None:
        params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.x * 1e-7, msg.y * 1e-7, msg.z]
        self._run(msg, msg.command, params, frame=msg.frame)

    def _run(self, msg, command: int, p: list[float], frame: int | None) -> int:
        v = self.vehicle
        v.counters["commands"] += 1
        handler = self.HANDLERS.get(command)
        result = handler(self, p, frame) if handler is not None else mavlink.MAV_RESULT_UNSUPPORTED
        v.conn.mav.command_ack_send(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
        if result == _ACCEPTED and command == mavlink.MAV_CMD_REQUEST_MESSAGE:
            v.streams.send(int(p[0]))
        elif result == _ACCEPTED and command in ANSWERS:
            v.streams.send(ANSWERS[command])
        return result

    # --- each command: its MAV_RESULT ---------------------------------------------------------------------

    def arm(self, p, frame) -> int:
        v = self.vehicle
        s = v.state
        if p[0] >= 0.5:
            if s.armed:
                return _ACCEPTED
            if v.arm_refusal() is not None:
                return _DENIED
            v.set_armed(True)
            return _ACCEPTED
        if not s.armed:
            return _ACCEPTED
        if not s.landed and round(p[1]) != _FORCE_DISARM:
            return _DENIED  # no disarming in the air without the force magic
        v.set_armed(False, "commanded" if s.landed else "forced in flight")
        return _ACCEPTED

    def takeoff(self, p, frame) -> int:
        v = self.vehicle
        s, px4 = v.state, v.config.autopilot == "px4"
        if not s.armed:
            return _DENIED
        if not s.landed:
            return _DENIED
        altitude = p[6]
        if not math.isfinite(altitude) or (px4 and frame is None and altitude <= 0):
            altitude_rel = v.params.value("takeoff_alt")
        elif px4 and frame in (None, mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT):
            altitude_rel = altitude - v.config.home_alt_m  # PX4: param7 is AMSL
        else:
            altitude_rel = altitude  # ArduPilot (and relative frames): above home
        if altitude_rel <= 0.5:
            return _DENIED
        goal = climb_target(s, altitude_rel)
        if not px4 and not v.fixed_wing:
            if v.nav.mode != Mode.GUIDED:
                return mavlink.MAV_RESULT_FAILED  # ArduCopter takes off only in GUIDED
            v.nav = replace(v.nav, guided_target=goal)
            return _ACCEPTED
        v.set_mode(Mode.TAKEOFF)
        v.nav = replace(v.nav, guided_target=goal)
        return _ACCEPTED

    def land(self, p, frame) -> int:
        v = self.vehicle
        if v.config.autopilot == "ardupilot" and v.fixed_wing:
            return mavlink.MAV_RESULT_UNSUPPORTED  # ArduPlane lands through a mission's NAV_LAND
        if not v.state.armed:
            return _DENIED
        v.set_mode(Mode.LAND)
        return _ACCEPTED

    def rtl(self, p, frame) -> int:
        v = self.vehicle
        if not v.state.armed:
            return _DENIED
        v.set_mode(Mode.RTL)
        return _ACCEPTED

    def mission_start(self, p, frame) -> int:
        v = self.vehicle
        mission = v.missions.mission
        if not mission.flyable:
            return _DENIED
        if not v.state.armed:
            return _DENIED
        first = max(int(p[0]) if math.isfinite(p[0]) else 0, mission.first_item)  # ArduPilot: 0 is home
        if not 0 <= first < len(mission.items):
            return _DENIED
        if v.config.autopilot == "ardupilot" and v.nav.mode == Mode.MISSION and not v.nav.mission_done:
            return _ACCEPTED  # ArduPilot starts or resumes: a mission already running in AUTO goes on
        v.nav = v.nav.restarted(first)
        v.set_mode(Mode.MISSION)
        v.streams.send_mission_current()
        return _ACCEPTED

    def set_mode(self, p, frame) -> int:
        v = self.vehicle
        name = mode_from_set_mode(v.config.autopilot, v.mav_type, p[0], p[1], p[2])
        mode = SELECTABLE[v.table].get(name) if name is not None else None
        if mode is None:
            return mavlink.MAV_RESULT_UNSUPPORTED
        if mode == Mode.MISSION and not v.missions.mission.flyable:
            return _DENIED
        if mode == Mode.LAND and v.config.autopilot == "ardupilot" and v.fixed_wing:
            return mavlink.MAV_RESULT_UNSUPPORTED
        if mode == Mode.TAKEOFF:
            v.nav = replace(v.nav, guided_target=None)
        v.set_mode(mode)
        if mode == Mode.MISSION:
            v.streams.send_mission_current()
        return _ACCEPTED

    def change_speed(self, p, frame) -> int:
        v = self.vehicle
        speed = p[1]
        if not math.isfinite(speed) or speed <= 0:
            return _DENIED
        speed = float(np.clip(speed, v.model.min_speed_mps, v.model.max_speed_mps))
        v.update_state(speed_setpoint_mps=speed)
        v.event(f"speed {speed:g} m/s")
        return _ACCEPTED

    def request_message(self, p, frame) -> int:
        return _ACCEPTED if int(p[0]) in self.vehicle.streams.REQUESTABLE else mavlink.MAV_RESULT_UNSUPPORTED

    def ok(self, p, frame) -> int:
        return _ACCEPTED

    def set_interval(self, p, frame) -> int:
        return self.vehicle.streams.set_interval(int(p[0]), p[1])

    HANDLERS = {
        mavlink.MAV_CMD_COMPONENT_ARM_DISARM: arm, mavlink.MAV_CMD_NAV_TAKEOFF: takeoff,
        mavlink.MAV_CMD_NAV_LAND: land, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: rtl,
        mavlink.MAV_CMD_MISSION_START: mission_start, mavlink.MAV_CMD_DO_SET_MODE: set_mode,
        mavlink.MAV_CMD_DO_CHANGE_SPEED: change_speed, mavlink.MAV_CMD_REQUEST_MESSAGE: request_message,
        mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: ok, mavlink.MAV_CMD_GET_HOME_POSITION: ok,
        mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: set_interval, mavlink.MAV_CMD_REQUEST_PROTOCOL_VERSION: ok,
    }  # fmt: skip
