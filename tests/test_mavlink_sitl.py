"""The bridge against the skyfuse SITL run in-process (a thread): lost MISSION_ITEM_REACHED, cancelling a flight.

The vehicle (`agents.sitl.SimulatedVehicle`) talks real MAVLink 2 over loopback UDP to the bridge's `udpin:`
port. Its test-only option `drop_item_reached` withholds the MISSION_ITEM_REACHED of chosen items, as a lossy
link would; the bridge must conclude those items from MISSION_CURRENT and complete the flight anyway, promptly
in simulated time. Times compared are simulated (the vehicle's clock: time_boot_ms, and the SITL's own event
log), never wall time; the wall-clock flight timeout is only the safety net that a broken bridge would hit.
"""

from __future__ import annotations

import os
import re
import threading

os.environ["MAVLINK20"] = "1"

import pytest
from mavlink_peers import free_udp_port, wait_until

from agents.mavlink import BridgeConfig, MavlinkBridge
from agents.mavlink.telemetry import Home
from agents.sitl import ErrorModel, Mode, SimulatedVehicle, SitlConfig
from mapping.geo import LonLatAlt, enu2geodetic
from tst.model import Waypoint

HOME = Home(lon_deg=15.0, lat_deg=58.5, alt_amsl_m=100.0)
SYSID = 3
SAFETY_TIMEOUT_S = 120.0  # wall seconds: only a bridge that waits for the lost message gets here


def waypoints(*east_north: tuple[float, float], alt: float = 10.0) -> list[Waypoint]:
    out = []
    for e, n in east_north:
        lon, lat, _ = enu2geodetic(e, n, 0.0, LonLatAlt(HOME.lon_deg, HOME.lat_deg, HOME.alt_amsl_m))
        out.append(Waypoint(lon=float(lon), lat=float(lat), alt=alt))
    return out


class EventLog:
    """The SITL's state changes with their simulated times ("[t=   12.34 s] mission item 3 reached")."""

    def __init__(self) -> None:
        self.lines: list[str] = []

    def __call__(self, line: str) -> None:
        self.lines.append(line)

    def time_of(self, text: str) -> float:
        for line in self.lines:
            if line.endswith("] " + text):
                return float(re.match(r"\[t=\s*([0-9.]+) s\]", line).group(1))
        raise AssertionError(f"the SITL never logged {text!r}; it logged {self.lines}")


@pytest.fixture
def fly():
    """start(**sitl_fields, bridge=BridgeConfig) → (vehicle, bridge, events); both stopped afterwards."""
    started = []

    def start(bridge_config: BridgeConfig | None = None, **fields):
        fields.setdefault("raw_sensors", False)  # the bridge needs no IMU/GNSS streams here; less UDP traffic
        port = free_udp_port()
        bridge = MavlinkBridge(f"udpin:127.0.0.1:{port}", target_system=SYSID, config=bridge_config)
        events = EventLog()
        config = SitlConfig(connect=f"udpout:127.0.0.1:{port}", sysid=SYSID, home_lat=HOME.lat_deg, home_lon=HOME.lon_deg,
                            home_alt_m=HOME.alt_amsl_m, errors=ErrorModel.perfect(), **fields)  # fmt: skip
        vehicle = SimulatedVehicle(config, on_event=events)
        started.append((vehicle, bridge))
        vehicle.start()
        bridge.wait_heartbeat(timeout_s=10)
        return vehicle, bridge, events

    yield start
    for vehicle, bridge in started:
        bridge.close()
        vehicle.stop()


def test_a_lost_item_reached_is_inferred_from_mission_current_moving_past_it(fly):
    # mission: 0 take-off, 1..3 waypoints; the vehicle flies item 2 but its MISSION_ITEM_REACHED never arrives
    _vehicle, bridge, events = fly(platform="quad", speedup=10, drop_item_reached=(2,))
    progress = []

    report = bridge.fly_waypoints(
        waypoints((0, 15), (15, 15), (15, 0)),
        timeout_s=SAFETY_TIMEOUT_S,
        on_progress=lambda item, _: progress.append((item.seq, item.inferred)),
    )

    assert report.completed and not report.aborted
    assert report.reached_seqs == [0, 1, 2, 3] and [seq for seq, _ in progress] == [0, 1, 2, 3]
    assert report.inferred_seqs == [2] and dict(progress)[2] is True  # flagged, and the others are not
    assert report.waypoints_reached == [0, 1, 2]
    assert report.completed_by == "item_reached"  # the last one did arrive
    # concluded as soon as the vehicle moved on to item 3: within a simulated second of reaching item 2
    inferred = report.reached[2]
    assert abs(inferred.time_s - events.time_of("mission item 2 reached")) < 1.0  # (vehicle time: latest telemetry)
    assert inferred.time_s <= report.reached[3].time_s


def test_a_lost_last_item_reached_completes_the_flight_from_mission_state_complete(fly):
    _vehicle, bridge, events = fly(platform="quad", speedup=10, drop_item_reached=(2,))

    report = bridge.fly_waypoints(waypoints((0, 15), (10, 15)), timeout_s=SAFETY_TIMEOUT_S)

    assert report.completed and not report.aborted
    assert report.reached_seqs == [0, 1, 2] and report.inferred_seqs == [2]
    assert report.completed_by == "mission_state"  # MISSION_CURRENT.mission_state == MISSION_STATE_COMPLETE
    assert abs(report.reached[-1].time_s - events.time_of("mission complete")) < 1.0  # simulated seconds


@pytest.mark.parametrize(("action", "mode"), [("rtl", Mode.RTL), ("land", Mode.LAND)])
def test_a_cancelled_flight_aborts_at_once_and_says_why(fly, action, mode):
    vehicle, bridge, events = fly(bridge_config=BridgeConfig(abort_action=action), platform="quad", speedup=10)
    cancel = threading.Event()

    def on_progress(item, _report):
        if item.kind == "waypoint":  # the first waypoint is reached: the operator cancels
            cancel.set()

    report = bridge.fly_waypoints(
        waypoints((0, 15), (0, 60), (40, 60)), timeout_s=SAFETY_TIMEOUT_S, on_progress=on_progress, cancel=cancel
    )

    assert report.aborted and report.abort_reason == "cancelled" and not report.completed
    assert report.reached_seqs == [0, 1] and report.waypoints_reached == [0]
    assert wait_until(lambda: vehicle.mode == mode, 5.0)  # the abort action was commanded
    # it returned promptly: the abort was commanded within a simulated second of the cancel
    cancelled_at = events.time_of("mission item 1 reached")
    assert events.time_of(f"mode {'RTL' if action == 'rtl' else 'LAND'}") - cancelled_at < 1.0
    assert not any(line.endswith("mission item 2 reached") for line in events.lines)


def test_a_flight_cancelled_before_it_starts_commands_nothing(fly):
    vehicle, bridge, _ = fly(platform="quad", speedup=10)
    cancel = threading.Event()
    cancel.set()

    report = bridge.fly_waypoints(waypoints((0, 15)), timeout_s=SAFETY_TIMEOUT_S, cancel=cancel)

    assert report.aborted and report.abort_reason == "cancelled" and report.reached == []
    assert report.arm is None and not vehicle.state.armed


@pytest.mark.parametrize(("after", "mode"), [("rtl", Mode.RTL), ("land", Mode.LAND), ("hold", Mode.MISSION)])
def test_after_the_last_item_the_bridge_commands_what_it_was_configured_to(fly, after, mode):
    vehicle, bridge, events = fly(bridge_config=BridgeConfig(after_mission=after), platform="quad", speedup=10)

    report = bridge.fly_waypoints(waypoints((0, 15)), timeout_s=SAFETY_TIMEOUT_S)

    assert report.completed and not report.aborted
    if after == "hold":
        assert report.after_mission is None  # nothing commanded: the vehicle holds at the end, on its own
    else:
        assert report.after_mission is not None and report.after_mission.accepted
        # commanded at once: within a simulated second of the last item
        assert events.time_of(f"mode {after.upper()}") - events.time_of("mission item 1 reached") < 1.0
    assert wait_until(lambda: vehicle.mode == mode, 5.0)
    if after != "hold":
        assert wait_until(lambda: vehicle.state.landed, 60.0)  # RTL and land both end on the ground (rotorcraft)


def test_a_refused_after_mission_command_is_reported_not_raised(fly):
    # ArduPlane lands only through a mission's NAV_LAND: NAV_LAND is UNSUPPORTED and it has no LAND mode
    vehicle, bridge, _ = fly(bridge_config=BridgeConfig(after_mission="land"), platform="techpod",
                             autopilot="ardupilot", speedup=20)  # fmt: skip

    report = bridge.fly_waypoints(waypoints((0, 300), alt=40.0), timeout_s=SAFETY_TIMEOUT_S)

    assert report.completed and report.after_mission is not None and not report.after_mission.accepted
    assert report.after_mission.result == "unsupported"
