"""The SITL's autopilot, pure: `step(nav, vehicle, mission, airframe) → Guidance`, the target of one physics step.

`NavState` is what the autopilot remembers between steps: the mode, the current
mission item and where the vehicle is within it (`Phase`), the hold point, the
guided target and the leg of a return (`RtlLeg`). `step` reads it with the true
vehicle state and the mission and returns the kinematic target (local NED, or
None to hold or loiter), the next `NavState`, and the `Effect`s the vehicle
must carry out in order (MISSION_ITEM_REACHED, MISSION_CURRENT, a mode change,
a speed setpoint, a status text). Each effect carries the `NavState` as it was
when the effect happened, so MISSION_CURRENT reports that moment, not the end
of the step. Nothing here touches the link or the clock.

Modes (`Mode`) are behaviours; how the imitated autopilot numbers and names
them is `MODE_NAMES` / `SELECTABLE` over `agents.mavlink.modes`' tables.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field, replace

import numpy as np

from agents.mavlink.link import mavlink
from agents.mavlink.mission import MissionItem
from agents.platforms import VehicleState
from agents.sitl.home_frame import HomeFrame


class Mode(str, enum.Enum):
    """What the simulated vehicle does (its behaviours). How a mode is numbered and named on the wire is the
    imitated autopilot's, from the bridge's one mode table (`agents.mavlink.modes`): see `MODE_NAMES`.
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
MODE_NAMES = {
    "px4": {Mode.MANUAL: "POSCTL", Mode.HOLD: "LOITER", Mode.TAKEOFF: "TAKEOFF", Mode.MISSION: "MISSION",
            Mode.RTL: "RTL", Mode.LAND: "LAND", Mode.GUIDED: "LOITER"},
    "copter": {Mode.MANUAL: "STABILIZE", Mode.MISSION: "AUTO", Mode.GUIDED: "GUIDED", Mode.HOLD: "LOITER",
               Mode.RTL: "RTL", Mode.LAND: "LAND", Mode.TAKEOFF: "GUIDED"},
    "plane": {Mode.MANUAL: "MANUAL", Mode.MISSION: "AUTO", Mode.RTL: "RTL", Mode.HOLD: "LOITER",
              Mode.TAKEOFF: "TAKEOFF", Mode.GUIDED: "GUIDED", Mode.LAND: "AUTO"},
}  # fmt: skip
# The behaviour for each mode a ground station may select (DO_SET_MODE); other modes are UNSUPPORTED.
SELECTABLE = {
    "px4": {"MANUAL": Mode.MANUAL, "ALTCTL": Mode.MANUAL, "POSCTL": Mode.MANUAL, "READY": Mode.HOLD,
            "LOITER": Mode.HOLD, "TAKEOFF": Mode.TAKEOFF, "MISSION": Mode.MISSION, "RTL": Mode.RTL, "LAND": Mode.LAND},
    "copter": {"STABILIZE": Mode.MANUAL, "ALT_HOLD": Mode.MANUAL, "AUTO": Mode.MISSION, "GUIDED": Mode.GUIDED,
               "LOITER": Mode.HOLD, "BRAKE": Mode.HOLD, "RTL": Mode.RTL, "LAND": Mode.LAND},
    "plane": {"MANUAL": Mode.MANUAL, "STABILIZE": Mode.MANUAL, "FBWA": Mode.MANUAL, "CIRCLE": Mode.HOLD,
              "AUTO": Mode.MISSION, "RTL": Mode.RTL, "LOITER": Mode.HOLD, "TAKEOFF": Mode.TAKEOFF, "GUIDED": Mode.GUIDED},
}  # fmt: skip
_HOLDING_MODES = (Mode.HOLD, Mode.MANUAL, Mode.GUIDED, Mode.LAND)  # entering one sets the hold point


def initial_mode(autopilot: str) -> Mode:
    """PX4 boots (without RC) holding; ArduPilot boots in STABILIZE (Copter) or MANUAL (Plane)."""
    return Mode.HOLD if autopilot == "px4" else Mode.MANUAL


class Phase(enum.Enum):
    """Where the vehicle is within the current mission item."""

    START = "start"  # not begun: this step decides whether to climb first
    CLIMB = "climb"  # climbing to the take-off altitude (NAV_TAKEOFF, or before a first waypoint on the ground)
    RETURN = "return"  # NAV_RETURN_TO_LAUNCH: flying the return's legs
    REACHED = "reached"  # reached: holding for param1 (waypoint), or landing / loitering over home (return)


class RtlLeg(enum.Enum):
    """The legs of a return to launch."""

    CLIMB = "climb"  # to the return altitude, where the vehicle is
    HOME = "home"  # home at that altitude
    OVER_HOME = "over_home"  # land (rotorcraft) or loiter (fixed-wing)


@dataclass(frozen=True)
class Mission:
    """The stored mission as the autopilot flies it. `home_offset` is 1 where seq 0 is home (ArduPilot)."""

    items: tuple[MissionItem, ...] = ()
    home_offset: int = 0

    @property
    def flyable(self) -> bool:
        """There is an item to fly (beyond ArduPilot's home)."""
        return len(self.items) > self.home_offset

    @property
    def first_item(self) -> int:
        """The seq a mission starts at: 1 on ArduPilot (0 is home), else 0."""
        return self.home_offset if self.flyable else 0


@dataclass(frozen=True)
class Airframe:
    """What the autopilot knows of the vehicle and its parameters, for one step."""

    fixed_wing: bool
    turn_radius_m: float  # a fixed-wing's acceptance radius
    min_speed_mps: float
    max_speed_mps: float
    acceptance_m: float  # rotorcraft's acceptance radius (NAV_ACC_RAD / WPNAV_RADIUS)
    takeoff_alt_m: float  # above home, when a command gives none
    rtl_alt_m: float  # minimum return altitude above home
    frame: HomeFrame


@dataclass(frozen=True)
class NavState:
    """The autopilot's memory between steps (positions local NED, m)."""

    mode: Mode
    current: int = 0
    mission_done: bool = False
    phase: Phase = Phase.START
    phase_until: float = 0.0  # simulated time a reached waypoint is held until
    takeoff_goal: np.ndarray | None = None
    hold_point: np.ndarray | None = None
    guided_target: np.ndarray | None = None
    rtl_leg: RtlLeg = RtlLeg.CLIMB
    rtl_alt_m: float = 0.0  # the altitude of the return's HOME leg

    def restarted(self, seq: int) -> NavState:
        """At the start of item `seq`, the mission not done."""
        return replace(self, current=seq, mission_done=False, phase=Phase.START)


# --- effects: what the vehicle does for the autopilot, in order ----------------------------------------------


@dataclass(frozen=True)
class ItemReached:
    nav: NavState
    seq: int


@dataclass(frozen=True)
class CurrentChanged:
    """Send MISSION_CURRENT (as of `nav`)."""

    nav: NavState


@dataclass(frozen=True)
class ModeSet:
    """A mode was set (`changed`: a different one): clear the loiter centre, announce it."""

    nav: NavState
    mode: Mode
    changed: bool


@dataclass(frozen=True)
class SpeedSetpoint:
    nav: NavState
    speed_mps: float


@dataclass(frozen=True)
class Event:
    nav: NavState
    text: str


Effect = ItemReached | CurrentChanged | ModeSet | SpeedSetpoint | Event


@dataclass(frozen=True)
class Guidance:
    """One step's answer: the kinematic target (None: hold or loiter), the next NavState, the effects in order."""

    target: np.ndarray | None
    nav: NavState
    effects: tuple[Effect, ...] = field(default=())


def with_mode(nav: NavState, mode: Mode, position: np.ndarray, mission: Mission, point=None) -> NavState:
    """`nav` in `mode`: entering a holding mode holds `point` (default: `position`), RTL starts with its climb,
    leaving GUIDED / TAKEOFF forgets the guided target, and MISSION after a completed mission restarts it."""
    if mode in _HOLDING_MODES:
        hold = point if point is not None else position
        nav = replace(nav, hold_point=np.asarray(hold, dtype=np.float64).copy())
    if mode == Mode.RTL:
        nav = replace(nav, rtl_leg=RtlLeg.CLIMB)
    if mode not in (Mode.GUIDED, Mode.TAKEOFF):
        nav = replace(nav, guided_target=None)
    if mode == Mode.MISSION and nav.mission_done:
        nav = nav.restarted(mission.first_item)
    return replace(nav, mode=mode)


def step(nav: NavState, vehicle: VehicleState, mission: Mission, airframe: Airframe) -> Guidance:
    """The target of one physics step for `vehicle` in `nav`'s mode; see the module's docstring."""
    run = _Step(nav, mission, airframe)
    target = run.guidance(vehicle)
    return Guidance(target, run.nav, tuple(run.effects))


# --- geometry ---------------------------------------------------------------------------------------------------


def climb_target(s: VehicleState, altitude_m: float) -> np.ndarray:
    """Straight up (or down) to `altitude_m` above home, where the vehicle is."""
    return np.array([s.position_ned_m[0], s.position_ned_m[1], -altitude_m])


def horizontal_m(s: VehicleState, goal: np.ndarray) -> float:
    return float(np.hypot(*(goal[:2] - s.position_ned_m[:2])))


def reached_altitude(s: VehicleState, goal: np.ndarray, fixed_wing: bool) -> bool:
    return s.altitude_m >= -goal[2] - (5.0 if fixed_wing else 1.0)


def acceptance_m(airframe: Airframe, item: MissionItem | None = None) -> float:
    """A waypoint's acceptance radius: its param2 if larger than the vehicle's own (fixed-wing: its turn radius)."""
    radius = (
        item.param2 if item is not None and item.command == mavlink.MAV_CMD_NAV_WAYPOINT and item.param2 > 0 else 0.0
    )
    default = airframe.turn_radius_m if airframe.fixed_wing else airframe.acceptance_m
    return max(radius, default)


def item_ned(item: MissionItem, s: VehicleState, frame: HomeFrame) -> np.ndarray:
    """An item's position in local NED; lat/lon 0 (take-off, land) means "here"."""
    altitude = float(item.z)
    if item.frame in (mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT):
        altitude -= frame.home.alt_m
    if item.x == 0 and item.y == 0:
        return np.array([s.position_ned_m[0], s.position_ned_m[1], -altitude])
    return frame.to_ned(lon=item.y * 1e-7, lat=item.x * 1e-7, alt_m=frame.home.alt_m + altitude)


# --- the step ---------------------------------------------------------------------------------------------------


class _Step:
    """One step's working copy: `nav` is replaced as the step goes, effects are appended in order."""

    def __init__(self, nav: NavState, mission: Mission, airframe: Airframe):
        self.nav = nav
        self.mission = mission
        self.airframe = airframe
        self.fixed_wing = airframe.fixed_wing
        self.effects: list[Effect] = []

    def _set(self, **changes) -> None:
        self.nav = replace(self.nav, **changes)

    def _set_mode(self, mode: Mode, s: VehicleState, point=None) -> None:
        changed = mode != self.nav.mode
        self.nav = with_mode(self.nav, mode, s.position_ned_m, self.mission, point)
        self.effects.append(ModeSet(self.nav, mode, changed))

    def guidance(self, s: VehicleState) -> np.ndarray | None:
        if not s.armed:
            return None
        mode, nav = self.nav.mode, self.nav
        if mode in (Mode.MANUAL, Mode.HOLD) or (mode == Mode.GUIDED and nav.guided_target is None):
            return self._hold(s)
        if mode == Mode.GUIDED:
            if reached_altitude(s, nav.guided_target, self.fixed_wing):
                return self._hold(s, nav.guided_target)
            return nav.guided_target
        if mode == Mode.TAKEOFF:
            goal = nav.guided_target if nav.guided_target is not None else climb_target(s, self.airframe.takeoff_alt_m)
            self._set(guided_target=goal)
            if reached_altitude(s, goal, self.fixed_wing):
                self._set(guided_target=None)
                self._set_mode(Mode.HOLD, s, point=goal)
                return self._hold(s)
            return self._takeoff_heading_target(s, goal)
        if mode == Mode.LAND:
            return self._land_target(s, s.position_ned_m)
        if mode == Mode.RTL:
            return self._rtl_target(s)
        return self._mission_target(s)

    def _hold(self, s: VehicleState, point: np.ndarray | None = None) -> np.ndarray | None:
        if point is not None:
            self._set(hold_point=np.asarray(point, dtype=np.float64).copy())
        if self.nav.hold_point is None:
            self._set(hold_point=s.position_ned_m.copy())
        if s.landed:
            return None
        return None if self.fixed_wing else self.nav.hold_point  # a fixed-wing holds by orbiting the point

    def _takeoff_heading_target(self, s: VehicleState, goal: np.ndarray) -> np.ndarray:
        """Rotorcraft climb straight up; a fixed-wing climbs out ahead on its heading."""
        if not self.fixed_wing:
            return goal
        ahead = s.position_ned_m[:2] + 1000.0 * np.array([math.cos(s.heading_rad), math.sin(s.heading_rad)])
        return np.array([ahead[0], ahead[1], goal[2]])

    def _land_target(self, s: VehicleState, point: np.ndarray) -> np.ndarray:
        """Rotorcraft: go over the point, then descend; a fixed-wing descends toward it as it flies there."""
        if s.landed:
            return np.array([point[0], point[1], 0.0])
        if not self.fixed_wing and horizontal_m(s, point) > acceptance_m(self.airframe):
            return np.array([point[0], point[1], s.position_ned_m[2]])
        return np.array([point[0], point[1], 0.0])

    def _rtl_target(self, s: VehicleState) -> np.ndarray | None:
        rtl_alt = self.airframe.rtl_alt_m
        if self.nav.rtl_leg == RtlLeg.CLIMB:
            if s.landed:
                return None  # RTL on the ground: stay
            if s.altitude_m >= rtl_alt - 1.0 or self.fixed_wing:
                self._set(rtl_leg=RtlLeg.HOME, rtl_alt_m=max(s.altitude_m, rtl_alt))
            else:
                return climb_target(s, rtl_alt)
        if self.nav.rtl_leg == RtlLeg.HOME:
            goal = np.array([0.0, 0.0, -self.nav.rtl_alt_m])
            if horizontal_m(s, goal) <= acceptance_m(self.airframe):
                self._set(rtl_leg=RtlLeg.OVER_HOME)
                self.effects.append(Event(self.nav, "home reached"))
            return goal
        if self.fixed_wing:  # loiter over home
            self._set(hold_point=np.array([0.0, 0.0, -self.nav.rtl_alt_m]))
            return None
        return self._land_target(s, np.zeros(3))

    def _mission_target(self, s: VehicleState) -> np.ndarray | None:
        if self.nav.mission_done or not self.mission.flyable:
            return self._hold(s)
        item = self.mission.items[self.nav.current]
        cmd = item.command
        if cmd == mavlink.MAV_CMD_DO_CHANGE_SPEED:
            if item.param2 > 0:
                speed = float(np.clip(item.param2, self.airframe.min_speed_mps, self.airframe.max_speed_mps))
                self.effects.append(SpeedSetpoint(self.nav, speed))
            self._item_reached(s)
            return self._mission_target(s) if not self.nav.mission_done else self._hold(s)
        goal = item_ned(item, s, self.airframe.frame) if cmd != mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH else np.zeros(3)
        # Take-off: an explicit NAV_TAKEOFF, or the climb PX4 inserts when a mission starts on the ground.
        takeoff = cmd == mavlink.MAV_CMD_NAV_TAKEOFF
        if self.nav.phase == Phase.START and (takeoff or (s.landed and cmd == mavlink.MAV_CMD_NAV_WAYPOINT)):
            altitude = -goal[2] if takeoff else max(self.airframe.takeoff_alt_m, -goal[2])
            self._set(takeoff_goal=climb_target(s, altitude), phase=Phase.CLIMB)
        if self.nav.phase == Phase.CLIMB:
            if not reached_altitude(s, self.nav.takeoff_goal, self.fixed_wing):
                return self._takeoff_heading_target(s, self.nav.takeoff_goal)
            if takeoff:
                self._item_reached(s)
                return self._hold(s, self.nav.takeoff_goal) if self.nav.mission_done else self._mission_target(s)
            self._set(phase=Phase.START)
        if cmd == mavlink.MAV_CMD_NAV_WAYPOINT:
            if self.nav.phase == Phase.START:
                vertical_ok = abs(goal[2] - s.position_ned_m[2]) <= (5.0 if self.fixed_wing else 1.0)
                if horizontal_m(s, goal) <= acceptance_m(self.airframe, item) and vertical_ok:
                    hold = item.param1 if not self.fixed_wing and item.param1 > 0 else 0.0
                    self.effects.append(ItemReached(self.nav, item.seq))
                    self._set(phase=Phase.REACHED, phase_until=s.time_s + hold)
                return goal
            if s.time_s >= self.nav.phase_until:  # held for param1 seconds: next item
                self._advance_item(s)
                return self._hold(s, goal) if self.nav.mission_done else self._mission_target(s)
            return goal
        if cmd == mavlink.MAV_CMD_NAV_LAND:
            if s.landed:
                self._item_reached(s)
                return None
            return self._land_target(s, goal)
        # NAV_RETURN_TO_LAUNCH: climb, return at the RTL altitude, report, then land (rotorcraft) or loiter
        if self.nav.phase == Phase.START:
            self._set(rtl_leg=RtlLeg.CLIMB, phase=Phase.RETURN)
        if self.nav.phase == Phase.RETURN:
            target = self._rtl_target(s)
            if self.nav.rtl_leg == RtlLeg.OVER_HOME:
                self.effects.append(ItemReached(self.nav, item.seq))
                self._set(phase=Phase.REACHED)
            return target
        target = self._rtl_target(s)
        if s.landed or self.fixed_wing:
            self._advance_item(s)
        return target

    def _item_reached(self, s: VehicleState) -> None:
        self.effects.append(ItemReached(self.nav, self.mission.items[self.nav.current].seq))
        self._advance_item(s)

    def _advance_item(self, s: VehicleState) -> None:
        item = self.mission.items[self.nav.current]
        self._set(phase=Phase.START)
        if self.nav.current + 1 >= len(self.mission.items):
            last_waypoint = item.command == mavlink.MAV_CMD_NAV_WAYPOINT
            hold = item_ned(item, s, self.airframe.frame) if last_waypoint else s.position_ned_m.copy()
            self._set(mission_done=True, hold_point=hold)
            self.effects.append(Event(self.nav, "mission complete"))
            self.effects.append(CurrentChanged(self.nav))
            return
        if not item.autocontinue:
            self._set_mode(Mode.HOLD, s)
        self._set(current=self.nav.current + 1)
        self.effects.append(CurrentChanged(self.nav))
