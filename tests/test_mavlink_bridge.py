"""The MAVLink bridge against MAVSDK 4.x's server plugins acting as the autopilot (PyPI `mavsdk`).

The autopilot side is MAVSDK's own MissionRawServer, ActionServer and TelemetryServer:
MAVSDK implements the mission protocol, the command ACKs and the telemetry messages,
and the small simulation below only moves a point. It climbs after an ACKed take-off,
flies the uploaded items in mission mode, and marks each item complete when its
simulated position reaches it (MAVSDK then sends MISSION_ITEM_REACHED and
MISSION_CURRENT). MAVSDK does not ACK MISSION_START, which the bridge must survive.

Real MAVLink 2 over loopback UDP: the autopilot sends to the bridge's `udpin:` port.
"""

from __future__ import annotations

import math
import os
import threading
import time

os.environ["MAVLINK20"] = "1"

import numpy as np
import pytest
from mavlink_peers import free_udp_port, wait_until
from pymavlink import mavutil

from agents.mavlink import (
    BridgeConfig,
    LinkError,
    MavlinkBridge,
    MavlinkLink,
    MissionError,
    parse_connection,
)
from agents.mavlink.link import DEFAULT_SOURCE_COMPONENT, DEFAULT_SOURCE_SYSTEM
from agents.mavlink.telemetry import Home, enu_about
from mapping.geo import LonLatAlt, enu2geodetic
from mapping.pose import quat_rotate
from tst.model import Waypoint

mavsdk = pytest.importorskip("mavsdk", reason="MAVSDK 4.x (PyPI mavsdk) is not installed")
from mavsdk import ComponentType, Configuration, Mavsdk
from mavsdk.plugins.action_server.action_server import (
    ActionServer,
    AllowableFlightModes,
    FlightMode,
)
from mavsdk.plugins.mission_raw_server.mission_raw_server import MissionRawServer
from mavsdk.plugins.telemetry_server.telemetry_server import (
    AngularVelocityBody,
    EulerAngle,
    Heading,
    Position,
    TelemetryServer,
    VelocityNed,
)

HOME = Home(lon_deg=15.0, lat_deg=58.5, alt_amsl_m=90.0)


@pytest.fixture(autouse=True, scope="module")
def quiet_mavsdk():
    """MAVSDK's C++ core logs every discovered component at Debug level to stdout/stderr; keep warnings and errors.

    `mavsdk.log_subscribe(callback)`: the callback returns True to suppress MAVSDK's own printing of a line."""
    mavsdk.log_subscribe(lambda level, message, file, line: level < mavsdk.LogLevel.WARN)
    yield
    mavsdk.log_unsubscribe()


MAV = mavutil.mavlink
NAV_TAKEOFF, NAV_WAYPOINT = MAV.MAV_CMD_NAV_TAKEOFF, MAV.MAV_CMD_NAV_WAYPOINT


class MavsdkAutopilot:
    """A point vehicle behind MAVSDK's autopilot-side plugins: climbs, flies the mission, marks items complete."""

    def __init__(
        self,
        port: int,
        speed_mps: float = 20.0,
        climb_mps: float = 10.0,
        rate_hz: float = 25.0,
        complete_last: bool = True,
    ) -> None:
        self.port, self.speed, self.climb, self.dt = port, speed_mps, climb_mps, 1.0 / rate_hz
        self.complete_last = complete_last  # False: arrive at the last item but never mark it complete (a lost message)
        self.enu = np.zeros(3)
        self.velocity = np.zeros(3)
        self.armed = self.taking_off = False
        self.mode = FlightMode.READY
        self.items: list = []
        self.current = 0
        self.completed: list[int] = []
        self.events: list[str] = []
        self._pending_modes: list[FlightMode] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()

    def __enter__(self) -> MavsdkAutopilot:
        self.mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.AUTOPILOT))
        self.mavsdk.add_any_connection(f"udpout://127.0.0.1:{self.port}")
        component = self.mavsdk.server_component()
        self.mission = MissionRawServer(component)
        self.action = ActionServer(component)
        self.telemetry = TelemetryServer(component)
        self.action.set_armable(True, True)
        self.action.set_allow_takeoff(True)
        self.action.set_allowable_flight_modes(AllowableFlightModes(*([True] * 7)))
        self.mission.subscribe_incoming_mission(self._on_mission)
        self.action.subscribe_arm_disarm(self._on_arm)
        self.action.subscribe_takeoff(self._on_takeoff)
        self.action.subscribe_flight_mode_change(self._on_mode)
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.mavsdk.destroy()

    # MAVSDK callbacks (its threads)
    def _on_mission(self, result, plan, _):
        with self._lock:
            self.items, self.current = list(plan.mission_items), 0
            self.events.append("mission")

    def _on_arm(self, result, arm, _):
        with self._lock:
            self.armed = bool(arm.arm)
            self.events.append("arm" if arm.arm else "disarm")

    def _on_takeoff(self, result, takeoff, _):
        with self._lock:
            self.taking_off = True
            self.events.append("takeoff")

    def _on_mode(self, result, mode, _):
        with self._lock:
            self._pending_modes.append(mode)  # reported back from the loop: set_flight_mode here re-enters
            self.events.append(f"mode {mode.name}")

    # the simulation
    def _target(self) -> np.ndarray | None:
        if self.mode == FlightMode.MISSION and self.current < len(self.items):
            item = self.items[self.current]
            if item.command == NAV_TAKEOFF:
                return np.array([self.enu[0], self.enu[1], item.z])
            if item.command == NAV_WAYPOINT:
                return enu_about(HOME, lon_deg=item.y / 1e7, lat_deg=item.x / 1e7, alt_amsl_m=HOME.alt_amsl_m + item.z)
            return self.enu.copy()  # DO_ items: done where it is
        if self.taking_off and self.items:
            return np.array([self.enu[0], self.enu[1], self.items[0].z])
        return None

    def _step(self) -> None:
        with self._lock:
            while self._pending_modes:
                self.mode = self._pending_modes.pop(0)
                self.action.set_flight_mode_internal(self.mode)
            target = self._target() if self.armed else None
            self.velocity = np.zeros(3)
            if target is not None:
                delta = target - self.enu
                dist = float(np.linalg.norm(delta))
                speed = self.speed if np.linalg.norm(delta[:2]) > 0.1 else self.climb
                step = min(dist, speed * self.dt)
                if dist > 1e-9:
                    self.velocity = delta / dist * step / self.dt
                    self.enu = self.enu + delta / dist * step
                last = self.current == len(self.items) - 1
                if (
                    self.mode == FlightMode.MISSION
                    and dist - step < 0.3
                    and self.current < len(self.items)
                    and (self.complete_last or not last)
                ):
                    self.mission.set_current_item_complete()
                    self.completed.append(self.current)
                    self.current += 1
            e, n, u = self.enu
            lon, lat, alt = (
                float(v) for v in enu2geodetic(e, n, u, LonLatAlt(HOME.lon_deg, HOME.lat_deg, HOME.alt_amsl_m))
            )
            heading = (
                math.degrees(math.atan2(self.velocity[0], self.velocity[1])) % 360 if np.any(self.velocity[:2]) else 0.0
            )
            self.telemetry.publish_position(
                Position(lat, lon, alt, alt - HOME.alt_amsl_m),
                VelocityNed(float(self.velocity[1]), float(self.velocity[0]), float(-self.velocity[2])),
                Heading(heading),
            )
            self.telemetry.publish_attitude(EulerAngle(0.0, 0.0, heading, 0), AngularVelocityBody(0.0, 0.0, 0.0))

    def _run(self) -> None:
        while not self._stop.wait(self.dt):
            self._step()


def _leg(n: int) -> list[Waypoint]:
    """Waypoints north of home, then one to the north-east: (east, north) metres, 15 m above take-off."""
    offsets = [(0.0, 25.0), (0.0, 50.0), (20.0, 60.0)][:n]
    out = []
    for e, north in offsets:
        lon, lat, _ = enu2geodetic(e, north, 0.0, LonLatAlt(HOME.lon_deg, HOME.lat_deg, HOME.alt_amsl_m))
        out.append(Waypoint(lon=float(lon), lat=float(lat), alt=15.0))
    return out


# MAVSDK's TelemetryServer sends no HOME_POSITION: a short home grace, or every flight waits out the default 1.5 s
FAST = BridgeConfig(
    start_ack_timeout_s=1.0, takeoff_timeout_s=20.0, link_timeout_s=2.0, command_retries=1, home_grace_s=0.2
)


@pytest.fixture()
def autopilot_and_bridge():
    port = free_udp_port()
    with MavsdkAutopilot(port) as autopilot, MavlinkBridge(f"udpin:127.0.0.1:{port}", config=FAST) as bridge:
        yield autopilot, bridge


def test_bridge_flies_a_mission_against_mavsdk_and_follows_every_item_reached(autopilot_and_bridge):
    autopilot, bridge = autopilot_and_bridge
    vehicle = bridge.wait_heartbeat(timeout_s=10)
    assert vehicle.autopilot == "generic"  # MAVSDK says MAV_AUTOPILOT_GENERIC and speaks PX4's custom modes
    poses = bridge.poses()
    waypoints = _leg(3)
    progress = []

    report = bridge.fly_waypoints(waypoints, on_progress=lambda item, _: progress.append(item.seq), timeout_s=60)

    # The upload was accepted: MAVSDK holds exactly what was planned (take-off first, then the waypoints).
    assert [it.command for it in autopilot.items] == [NAV_TAKEOFF] + [NAV_WAYPOINT] * 3
    assert [(it.x, it.y, it.z) for it in autopilot.items[1:]] == [
        (round(w.lat * 1e7), round(w.lon * 1e7), w.alt) for w in waypoints
    ]
    # Arm and take-off were ACKed; MISSION_START was not, and the start was confirmed otherwise.
    assert report.arm.accepted and report.arm.acked
    assert report.takeoff.accepted and report.takeoff.acked
    assert report.start.ack == "unknown"
    assert report.start.confirmed_by in ("mode", "mission_current", "item_reached", "position")
    assert autopilot.events.index("arm") < autopilot.events.index("takeoff") < autopilot.events.index("mode MISSION")
    # MISSION_ITEM_REACHED for every item, in order, each once, and the callback saw the same.
    assert report.completed and not report.aborted
    assert report.reached_seqs == [0, 1, 2, 3] == progress
    assert report.waypoints_reached == [0, 1, 2]
    assert [r.kind for r in report.reached] == ["takeoff", "waypoint", "waypoint", "waypoint"]
    assert all(r.time_s is not None for r in report.reached)

    # The pose stream is ENU about home, body FLU: up is +z, north is +y, and the nose points along the track.
    samples = poses.samples
    poses.close()
    z = np.array([s.position_enu_m[2] for s in samples])
    assert z.max() == pytest.approx(15.0, abs=1.0) and z[0] < 1.0
    north_leg = [s for s in samples if s.position_enu_m[2] > 14.0 and 5.0 < s.position_enu_m[1] < 45.0]
    assert north_leg, "no samples on the northward leg"
    y = np.array([s.position_enu_m[1] for s in north_leg])
    assert np.all(np.diff(y) >= -1e-6) and y[-1] - y[0] > 10.0  # moving north shows growing +y
    assert max(abs(s.position_enu_m[0]) for s in north_leg) < 0.5  # and no east drift
    for s in north_leg:
        assert s.velocity_enu_mps[1] > 0 and abs(s.velocity_enu_mps[0]) < 0.5
        nose = quat_rotate(s.quaternion_enu_flu, np.array([1.0, 0.0, 0.0]))
        np.testing.assert_allclose(nose, [0.0, 1.0, 0.0], atol=1e-3)
        left = quat_rotate(s.quaternion_enu_flu, np.array([0.0, 1.0, 0.0]))
        np.testing.assert_allclose(left, [-1.0, 0.0, 0.0], atol=1e-3)  # FLU's y is left: west when facing north
    last = enu_about(
        HOME, lon_deg=waypoints[-1].lon, lat_deg=waypoints[-1].lat, alt_amsl_m=HOME.alt_amsl_m + waypoints[-1].alt
    )
    assert np.linalg.norm(samples[-1].position_enu_m - last) < 1.0
    # Vehicle time: the samples are on MAVSDK's boot clock, increasing.
    times = np.array([s.time_s for s in samples])
    assert np.all(np.diff(times) >= 0)
    assert bridge.truth_poses(wait_s=0.5) is None  # MAVSDK sends no SIM_STATE: no truth stream


def test_speed_item_is_uploaded_and_reached_in_sequence(autopilot_and_bridge):
    autopilot, bridge = autopilot_and_bridge
    bridge.wait_heartbeat(timeout_s=10)
    report = bridge.fly_waypoints(_leg(1), speed_mps=12.0, timeout_s=60)
    assert [it.command for it in autopilot.items] == [NAV_TAKEOFF, MAV.MAV_CMD_DO_CHANGE_SPEED, NAV_WAYPOINT]
    assert autopilot.items[1].param2 == pytest.approx(12.0)
    assert report.reached_seqs == [0, 1, 2]
    assert [r.kind for r in report.reached] == ["takeoff", "speed", "waypoint"]


def test_abort_commands_return_to_launch(autopilot_and_bridge):
    _, bridge = autopilot_and_bridge
    bridge.wait_heartbeat(timeout_s=10)
    result = bridge.abort()
    assert result.acked  # MAVSDK ACKs RTL (or the RTL mode change it falls back to)
    assert wait_until(lambda: bridge.mode == "RTL", 5.0)


@pytest.mark.slow  # ~9 s: a MAVSDK flight plus the grace period
def test_without_mission_state_a_lost_last_item_is_concluded_from_the_position():
    # MAVSDK's MISSION_CURRENT has no mission_state; this autopilot flies to the last waypoint and stays there,
    # but its MISSION_ITEM_REACHED for it never comes.
    port = free_udp_port()
    with (
        MavsdkAutopilot(port, complete_last=False) as autopilot,
        MavlinkBridge(f"udpin:127.0.0.1:{port}", config=FAST) as bridge,
    ):
        bridge.wait_heartbeat(timeout_s=10)
        poses = bridge.poses()
        waypoints = _leg(2)
        concluded = {}  # seq -> the vehicle time of the latest pose when the bridge counted it reached
        report = bridge.fly_waypoints(
            waypoints,
            timeout_s=60,
            on_progress=lambda item, _: concluded.setdefault(item.seq, bridge.latest_pose.time_s),
        )
        samples = poses.samples
        poses.close()
    assert autopilot.completed == [0, 1]  # the take-off and the first waypoint only
    assert report.completed and not report.aborted and report.completed_by == "position"
    assert report.reached_seqs == [0, 1, 2] and report.inferred_seqs == [2]
    # concluded once the vehicle had been within the acceptance radius for the grace period (vehicle time)
    goal = enu_about(
        HOME, lon_deg=waypoints[-1].lon, lat_deg=waypoints[-1].lat, alt_amsl_m=HOME.alt_amsl_m + waypoints[-1].alt
    )
    arrived = min(
        s.time_s for s in samples if np.linalg.norm(s.position_enu_m[:2] - goal[:2]) <= FAST.acceptance_radius_m
    )
    assert FAST.reached_grace_s - 0.1 <= concluded[2] - arrived < FAST.reached_grace_s + 1.0


@pytest.mark.slow  # ~10 s: it has to wait out its own flight timeout
def test_a_flight_that_overruns_its_timeout_is_aborted_to_rtl():
    port = free_udp_port()
    with (
        MavsdkAutopilot(port, speed_mps=0.5) as autopilot,
        MavlinkBridge(f"udpin:127.0.0.1:{port}", config=FAST) as bridge,
    ):
        bridge.wait_heartbeat(timeout_s=10)
        # 25 m at 0.5 m/s cannot make it; the timeout counts from the upload, so it leaves the 1.5 s climb room
        report = bridge.fly_waypoints(_leg(1), timeout_s=5.0)
        assert report.aborted and not report.completed and report.abort_reason.startswith("timeout")
        assert report.reached_seqs == [0]  # the take-off, then no waypoint
        assert wait_until(lambda: bridge.mode == "RTL", 5.0)
        assert "mode RETURN_TO_LAUNCH" in autopilot.events


# ---------------------------------------------------------------------------
# Bad input


@pytest.mark.parametrize(
    "connection, named",
    [
        ("", "empty"),
        ("udpin:127.0.0.1", "no port"),
        ("udpin:127.0.0.1:abc", "'abc' is not an integer"),
        ("udpin:127.0.0.1:70000", "70000 is outside"),
        ("udpin::14550", "no host"),
        ("udpin:300.1.2.3:14550", "not a valid IPv4"),
        ("bogus:127.0.0.1:14550", "unknown scheme 'bogus'"),
        ("127.0.0.1:14550", "unknown scheme '127.0.0.1'"),
        ("/dev/ttyUSB0:fast", "baud rate 'fast'"),
    ],
)
def test_bad_connection_strings_raise_link_error_naming_the_problem(connection, named):
    with pytest.raises(LinkError, match=named):
        parse_connection(connection)
    with pytest.raises(LinkError, match=named):
        MavlinkBridge(connection)


def test_a_missing_serial_device_is_a_link_error():
    with pytest.raises(LinkError, match="does not exist"):
        MavlinkLink("serial:/dev/skyfuse-no-such-tty:57600").open()


def test_good_connection_strings_parse():
    assert str(parse_connection("udpout:127.0.0.1:14550")) == "udpout:127.0.0.1:14550"
    assert parse_connection("tcp:localhost:5760").port == 5760
    assert parse_connection("/dev/ttyACM0,115200").baud == 115200
    assert parse_connection("serial:/dev/ttyUSB1").device == "/dev/ttyUSB1"


def test_an_empty_leaf_is_refused_before_anything_is_sent(autopilot_and_bridge):
    autopilot, bridge = autopilot_and_bridge
    bridge.wait_heartbeat(timeout_s=10)
    with pytest.raises(MissionError, match="at least one waypoint"):
        bridge.upload_mission([])
    assert "mission" not in autopilot.events


# ---------------------------------------------------------------------------
# The link on its own: filtering and liveness, with plain pymavlink peers


def _sender(port: int, sysid: int):
    from pymavlink import mavutil

    return mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=sysid, source_component=1)


def _heartbeat(conn) -> None:
    from pymavlink import mavutil

    m = mavutil.mavlink
    conn.mav.heartbeat_send(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_PX4, 0, 0, m.MAV_STATE_ACTIVE)


def test_link_keeps_only_its_target_system():
    port = free_udp_port()
    mine, other = _sender(port, 1), _sender(port, 2)
    seen = []
    try:
        with MavlinkLink(f"udpin:127.0.0.1:{port}", target_system=1, heartbeat_hz=0) as link:
            link.subscribe(lambda m: seen.append(m.get_srcSystem()))
            for _ in range(20):
                _heartbeat(other)
                _heartbeat(mine)
                time.sleep(0.01)
            assert wait_until(lambda: link.counters.received >= 20 and link.counters.other_system >= 20, 5.0)
    finally:
        mine.close()
        other.close()
    assert set(seen) == {1}


def test_link_reports_loss_after_silence_reopens_and_regains():
    port = free_udp_port()
    peer = _sender(port, 1)
    lost, regained = threading.Event(), threading.Event()
    try:
        with MavlinkLink(
            f"udpin:127.0.0.1:{port}", link_timeout_s=0.5, reconnect_interval_s=0.2, heartbeat_hz=0
        ) as link:
            link.on_link_lost(lost.set)
            link.on_link_regained(regained.set)
            _heartbeat(peer)
            assert wait_until(lambda: link.alive, 5.0)
            assert lost.wait(10.0) and not link.alive  # silence: one link-lost event
            assert wait_until(lambda: link.counters.reconnects >= 1, 5.0)  # reopened while lost
            assert not regained.is_set()
            # Any message counts as alive, not only HEARTBEAT.
            assert wait_until(lambda: (peer.mav.system_time_send(0, 0), regained.is_set())[1], 10.0)
            assert link.alive and link.counters.links_lost == 1
    finally:
        peer.close()


# ---------------------------------------------------------------------------
# Mission-protocol corners, against a scripted pymavlink vehicle


GCS = (DEFAULT_SOURCE_SYSTEM, DEFAULT_SOURCE_COMPONENT)  # the bridge's identity, which the vehicle answers


class ScriptedVehicle:
    """A pymavlink endpoint that answers the mission protocol as told: legacy requests, a lost COUNT, a refusal."""

    def __init__(self, port: int, *, legacy: bool = False, ignore_first_count: bool = False, refuse: int | None = None):
        from pymavlink import mavutil

        self.m = mavutil.mavlink
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
        self.legacy, self.ignore_first_count, self.refuse = legacy, ignore_first_count, refuse
        self.counts_seen = 0
        self.items: dict[int, object] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> ScriptedVehicle:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.conn.close()

    def _request(self, seq: int) -> None:
        if self.legacy:
            self.conn.mav.mission_request_send(245, 190, seq, MAV.MAV_MISSION_TYPE_MISSION)
        else:
            self.conn.mav.mission_request_int_send(245, 190, seq, MAV.MAV_MISSION_TYPE_MISSION)

    def _run(self) -> None:
        m, count, last_hb = self.m, 0, 0.0
        while not self._stop.is_set():
            if time.monotonic() - last_hb > 0.2:
                self.conn.mav.heartbeat_send(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_PX4, 0, 0, m.MAV_STATE_STANDBY)
                last_hb = time.monotonic()
            msg = self.conn.recv_match(
                type=["MISSION_COUNT", "MISSION_ITEM", "MISSION_ITEM_INT"], blocking=True, timeout=0.05
            )
            if msg is None:
                continue
            if msg.get_type() == "MISSION_COUNT":
                self.counts_seen += 1
                if self.ignore_first_count and self.counts_seen == 1:
                    continue
                if self.refuse is not None:
                    self.conn.mav.mission_ack_send(245, 190, self.refuse, MAV.MAV_MISSION_TYPE_MISSION)
                    continue
                count = msg.count
                self._request(0)
            else:
                self.items[msg.seq] = msg
                if msg.seq + 1 < count:
                    self._request(msg.seq + 1)
                else:
                    self.conn.mav.mission_ack_send(245, 190, m.MAV_MISSION_ACCEPTED, MAV.MAV_MISSION_TYPE_MISSION)


def _upload_to(vehicle_behaviour: dict):
    """Upload a 4-item mission to a scripted vehicle; returns (vehicle, plan or the exception raised)."""
    port = free_udp_port()
    config = BridgeConfig(mission_timeout_s=0.3, mission_retries=3)
    with (
        ScriptedVehicle(port, **vehicle_behaviour) as vehicle,
        MavlinkBridge(f"udpin:127.0.0.1:{port}", config=config) as bridge,
    ):
        bridge.wait_heartbeat(timeout_s=10)
        try:
            return vehicle, bridge.upload_mission(_leg(3))
        except Exception as exc:  # noqa: BLE001 - the tests below assert on it
            return vehicle, exc


def test_legacy_mission_request_is_answered_with_float_mission_items():
    vehicle, plan = _upload_to({"legacy": True})
    assert len(vehicle.items) == len(plan) == 4
    for seq, item in enumerate(plan.items):
        got = vehicle.items[seq]
        assert got.get_type() == "MISSION_ITEM" and got.command == item.command
        assert got.x == pytest.approx(item.lat_deg, abs=1e-5) and got.y == pytest.approx(item.lon_deg, abs=1e-5)
        assert got.frame == MAV.MAV_FRAME_GLOBAL_RELATIVE_ALT  # the float form of the _INT frame


def test_a_lost_mission_count_is_resent():
    vehicle, _ = _upload_to({"ignore_first_count": True})
    assert vehicle.counts_seen == 2 and sorted(vehicle.items) == [0, 1, 2, 3]
    assert all(vehicle.items[i].get_type() == "MISSION_ITEM_INT" for i in range(4))


def test_a_refused_mission_names_the_mission_result():
    from agents.mavlink import MissionTransferError

    _, error = _upload_to({"refuse": mavutil.mavlink.MAV_MISSION_NO_SPACE})
    assert isinstance(error, MissionTransferError) and "MAV_MISSION_NO_SPACE" in str(error)
