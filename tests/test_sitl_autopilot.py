"""The SITL's pure autopilot step: mission items, phases and the return to launch, without a link or a clock."""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

import numpy as np
import pytest

from agents.mavlink.link import mavlink
from agents.mavlink.mission import MissionItem
from agents.platforms import VehicleState
from agents.sitl.autopilot import (
    Airframe,
    CurrentChanged,
    Event,
    ItemReached,
    Mission,
    Mode,
    ModeSet,
    NavState,
    Phase,
    RtlLeg,
    SpeedSetpoint,
    step,
)
from agents.sitl.home_frame import HomeFrame
from mapping.geo import LonLatAlt

HOME = LonLatAlt(lon=15.0, lat=58.5, alt_m=100.0)
FRAME = HomeFrame(HOME)
ROTOR = Airframe(fixed_wing=False, turn_radius_m=0.0, min_speed_mps=0.0, max_speed_mps=10.0, acceptance_m=2.0,
                 takeoff_alt_m=10.0, rtl_alt_m=30.0, frame=FRAME)  # fmt: skip
REL = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT


def at(north: float, east: float, up: float, **fields) -> VehicleState:
    """An armed vehicle at (north, east, up) metres about home."""
    fields.setdefault("landed", up == 0.0)
    return VehicleState(position_ned_m=np.array([north, east, -up]), armed=True, **fields)


def waypoint(seq: int, north: float, east: float, up: float, **fields) -> MissionItem:
    """A NAV_WAYPOINT (north, east) metres from home, `up` metres above it."""
    lat, lon = FRAME.to_geodetic([north, east, 0.0]).lat, FRAME.to_geodetic([north, east, 0.0]).lon
    return MissionItem(seq=seq, command=mavlink.MAV_CMD_NAV_WAYPOINT, frame=REL, x=round(float(lat) * 1e7),
                       y=round(float(lon) * 1e7), z=up, **fields)  # fmt: skip


def takeoff(seq: int, up: float) -> MissionItem:
    return MissionItem(seq=seq, command=mavlink.MAV_CMD_NAV_TAKEOFF, frame=REL, x=0, y=0, z=up)


def kinds(effects) -> list[type]:
    return [type(e) for e in effects]


def test_takeoff_climbs_to_the_items_altitude_then_advances():
    mission = Mission((takeoff(0, 15.0), waypoint(1, 40.0, 0.0, 15.0)))
    nav = NavState(mode=Mode.MISSION)
    climbing = step(nav, at(0.0, 0.0, 0.0), mission, ROTOR)
    assert climbing.nav.phase == Phase.CLIMB and climbing.effects == ()
    np.testing.assert_allclose(climbing.target, [0.0, 0.0, -15.0])  # straight up, to the item's 15 m
    assert nav.phase == Phase.START  # the input is not changed
    halfway = step(climbing.nav, at(0.0, 0.0, 8.0), mission, ROTOR)
    assert halfway.nav.phase == Phase.CLIMB and halfway.nav.current == 0
    up = step(halfway.nav, at(0.0, 0.0, 14.5), mission, ROTOR)  # within 1 m: reached
    assert kinds(up.effects) == [ItemReached, CurrentChanged]
    assert up.effects[0].seq == 0 and up.effects[1].nav.current == 1
    assert up.nav.current == 1 and up.nav.phase == Phase.START
    np.testing.assert_allclose(up.target, [40.0, 0.0, -15.0], atol=0.01)  # on to the waypoint, in the same step


def test_a_first_waypoint_on_the_ground_climbs_to_the_takeoff_altitude_first():
    mission = Mission((waypoint(0, 40.0, 0.0, 5.0),))
    out = step(NavState(mode=Mode.MISSION), at(0.0, 0.0, 0.0), mission, ROTOR)
    assert out.nav.phase == Phase.CLIMB
    np.testing.assert_allclose(out.target, [0.0, 0.0, -10.0])  # max(take-off altitude, the waypoint's)


def test_a_reached_waypoint_is_reported_held_then_the_sequence_advances():
    mission = Mission((waypoint(0, 40.0, 0.0, 20.0, param1=3.0), waypoint(1, 40.0, 40.0, 20.0)))
    nav = NavState(mode=Mode.MISSION)
    far = step(nav, at(0.0, 0.0, 20.0, time_s=1.0), mission, ROTOR)
    assert far.effects == () and far.nav.phase == Phase.START
    np.testing.assert_allclose(far.target, [40.0, 0.0, -20.0], atol=0.01)
    there = step(far.nav, at(39.0, 0.5, 20.2, time_s=5.0), mission, ROTOR)  # inside the 2 m radius
    assert kinds(there.effects) == [ItemReached] and there.effects[0].seq == 0
    assert there.nav.phase == Phase.REACHED and there.nav.phase_until == pytest.approx(8.0)  # holds param1 = 3 s
    holding = step(there.nav, at(39.0, 0.5, 20.2, time_s=7.9), mission, ROTOR)
    assert holding.effects == () and holding.nav.current == 0
    on = step(holding.nav, at(39.0, 0.5, 20.2, time_s=8.0), mission, ROTOR)
    assert kinds(on.effects) == [CurrentChanged] and on.nav.current == 1
    np.testing.assert_allclose(on.target, [40.0, 40.0, -20.0], atol=0.01)


def test_the_last_item_completes_the_mission_and_holds_over_it():
    mission = Mission((waypoint(0, 10.0, 0.0, 20.0),))
    reached = step(NavState(mode=Mode.MISSION), at(10.0, 0.0, 20.0), mission, ROTOR)
    done = step(reached.nav, at(10.0, 0.0, 20.0), mission, ROTOR)
    assert kinds(done.effects) == [Event, CurrentChanged] and done.effects[0].text == "mission complete"
    assert done.nav.mission_done and done.effects[1].nav.mission_done
    np.testing.assert_allclose(done.target, [10.0, 0.0, -20.0], atol=0.01)  # holds the waypoint


def test_an_item_without_autocontinue_ends_in_hold_and_a_speed_item_sets_the_speed():
    speed = MissionItem(seq=1, command=mavlink.MAV_CMD_DO_CHANGE_SPEED, frame=REL, x=0, y=0, z=0.0, param2=99.0)
    mission = Mission((waypoint(0, 10.0, 0.0, 20.0, autocontinue=0), speed, waypoint(2, 0.0, 0.0, 20.0)))
    reached = step(NavState(mode=Mode.MISSION), at(10.0, 0.0, 20.0), mission, ROTOR)
    paused = step(reached.nav, at(10.0, 0.0, 20.0), mission, ROTOR)
    assert kinds(paused.effects)[:3] == [ModeSet, CurrentChanged, SpeedSetpoint]
    assert paused.effects[0].mode == Mode.HOLD and paused.effects[0].changed
    assert paused.effects[2].speed_mps == 10.0  # clipped to the maximum
    assert paused.nav.mode == Mode.HOLD and paused.nav.current == 2  # the speed item was done in the same step


def test_rtl_climbs_then_goes_home_then_lands():
    nav = NavState(mode=Mode.RTL)
    low = step(nav, at(100.0, 50.0, 12.0), Mission(), ROTOR)
    assert low.nav.rtl_leg == RtlLeg.CLIMB
    np.testing.assert_allclose(low.target, [100.0, 50.0, -30.0])  # up to the RTL altitude first, where it is
    high = step(low.nav, at(100.0, 50.0, 40.0), Mission(), ROTOR)
    assert high.nav.rtl_leg == RtlLeg.HOME and high.nav.rtl_alt_m == 40.0  # above it: return at 40 m
    np.testing.assert_allclose(high.target, [0.0, 0.0, -40.0])
    home = step(high.nav, at(1.0, 0.5, 40.0), Mission(), ROTOR)
    assert home.nav.rtl_leg == RtlLeg.OVER_HOME and [e.text for e in home.effects] == ["home reached"]
    landing = step(home.nav, at(1.0, 0.5, 40.0), Mission(), ROTOR)
    np.testing.assert_allclose(landing.target, [0.0, 0.0, 0.0])  # over home: straight down


def test_a_fixed_wing_returns_at_its_altitude_and_loiters_over_home():
    wing = Airframe(fixed_wing=True, turn_radius_m=50.0, min_speed_mps=14.0, max_speed_mps=30.0, acceptance_m=2.0,
                    takeoff_alt_m=10.0, rtl_alt_m=30.0, frame=FRAME)  # fmt: skip
    low = step(NavState(mode=Mode.RTL), at(300.0, 0.0, 20.0), Mission(), wing)
    assert low.nav.rtl_leg == RtlLeg.HOME and low.nav.rtl_alt_m == 30.0  # no climb in place: it climbs on the way
    over = step(low.nav, at(40.0, 0.0, 30.0), Mission(), wing)  # within its turn radius
    assert over.nav.rtl_leg == RtlLeg.OVER_HOME
    loiter = step(over.nav, at(40.0, 0.0, 30.0), Mission(), wing)
    assert loiter.target is None  # orbit the hold point ...
    np.testing.assert_allclose(loiter.nav.hold_point, [0.0, 0.0, -30.0])  # ... over home


def test_a_mission_rtl_item_is_reached_over_home_and_completes_once_landed():
    rtl = MissionItem(seq=0, command=mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, frame=REL, x=0, y=0, z=0.0)
    mission = Mission((rtl,))
    going = step(NavState(mode=Mode.MISSION), at(50.0, 0.0, 35.0), mission, ROTOR)
    assert going.nav.phase == Phase.RETURN and going.effects == ()
    over = step(going.nav, at(0.5, 0.0, 35.0), mission, ROTOR)
    assert kinds(over.effects) == [Event, ItemReached] and over.nav.phase == Phase.REACHED
    down = step(over.nav, at(0.0, 0.0, 0.0), mission, ROTOR)
    assert down.nav.mission_done


def test_disarmed_there_is_no_target_and_nothing_changes():
    nav = NavState(mode=Mode.MISSION)
    out = step(nav, VehicleState(), Mission((waypoint(0, 10.0, 0.0, 20.0),)), ROTOR)
    assert out.target is None and out.nav is nav and out.effects == ()
