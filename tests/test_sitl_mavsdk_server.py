"""mavsdk_server (PyPI mavsdk-grpc), a ground-station stack no one here wrote, flies `skyfuse sitl`.

It connects, reads position and attitude, uploads a mission with mission_raw, downloads it back, arms, starts
it, and sees MISSION_ITEM_REACHED for every item (both as raw MAVLink through mavlink_direct and as
mission_raw's progress). It also sees what ground stations expect (issue 10): health.is_armable (SYS_STATUS's
PREARM_CHECK), fixedwing_metrics (VFR_HUD), MAV_SYS_ID as an integer parameter, and PROTOCOL_VERSION after
MAV_CMD_REQUEST_PROTOCOL_VERSION. Both processes run in their own process groups and are stopped in the fixture.
"""

from __future__ import annotations

import asyncio
import importlib.resources
import math
import subprocess

import pytest
from mavlink_peers import free_tcp_port, free_udp_port, sitl_command, stop_group
from pymavlink import mavutil

mavsdk_grpc = pytest.importorskip(
    "mavsdk_grpc", reason="PyPI mavsdk-grpc (which bundles mavsdk_server) is not installed"
)

M = mavutil.mavlink
HOME = (58.5, 15.0, 100.0)


def mavsdk_server_binary() -> str:
    path = importlib.resources.files(mavsdk_grpc.bin) / "mavsdk_server"
    try:
        probe = subprocess.run([str(path), "--help"], capture_output=True, timeout=20, check=False)
    except (OSError, subprocess.TimeoutExpired) as exc:
        pytest.skip(f"mavsdk_server cannot run here: {exc}")
    if b"Usage" not in probe.stdout + probe.stderr:
        pytest.skip(f"mavsdk_server cannot run here (exit {probe.returncode})")
    return str(path)


@pytest.fixture
def sitl_and_server():
    """`skyfuse sitl` sending to a UDP port on which mavsdk_server listens; yields the gRPC port."""
    server = mavsdk_server_binary()
    udp, grpc = free_udp_port(), free_tcp_port()
    procs = []
    try:
        procs.append(subprocess.Popen(
            sitl_command(udp, ",".join(str(v) for v in HOME), "--platform", "rmax", "--sysid", "1", speedup=25),
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
        ))  # fmt: skip
        procs.append(subprocess.Popen(
            [server, "-p", str(grpc), f"udpin://127.0.0.1:{udp}"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
        ))  # fmt: skip
        yield grpc
    finally:
        for proc in procs:
            stop_group(proc)


def square_mission(MissionItem):
    """Four waypoints 40 m apart at 20 m above home, in MAV_FRAME_GLOBAL_RELATIVE_ALT_INT."""
    metres_lat = 1.0 / 111_195.0
    metres_lon = metres_lat / math.cos(math.radians(HOME[0]))
    corners = [(40, 0), (40, 40), (0, 40), (0, 0)]
    return [
        MissionItem(seq, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_CMD_NAV_WAYPOINT, int(seq == 0), 1,
                    0.0, 0.0, 0.0, float("nan"), round((HOME[0] + n * metres_lat) * 1e7),
                    round((HOME[1] + e * metres_lon) * 1e7), 20.0, M.MAV_MISSION_TYPE_MISSION)
        for seq, (n, e) in enumerate(corners)
    ]  # fmt: skip


async def first(stream, condition=lambda _: True):
    async for value in stream:
        if condition(value):
            return value


async def fly(grpc_port: int) -> dict:
    import json

    from mavsdk_grpc import System
    from mavsdk_grpc.mission_raw import MissionItem

    drone = System(mavsdk_server_address="127.0.0.1", port=grpc_port)
    await drone.connect()
    await asyncio.wait_for(first(drone.core.connection_state(), lambda s: s.is_connected), 20)
    seen: dict = {}
    seen["position"] = await asyncio.wait_for(first(drone.telemetry.position()), 10)
    seen["attitude"] = await asyncio.wait_for(first(drone.telemetry.attitude_quaternion()), 10)
    seen["mode_before"] = str(await asyncio.wait_for(first(drone.telemetry.flight_mode()), 10))

    mission = square_mission(MissionItem)
    await asyncio.wait_for(drone.mission_raw.upload_mission(mission), 20)
    seen["downloaded"] = await asyncio.wait_for(drone.mission_raw.download_mission(), 20)

    reached: list[int] = []
    progress: list[tuple[int, int]] = []

    async def watch_reached():
        async for message in drone.mavlink_direct.message("MISSION_ITEM_REACHED"):
            reached.append(json.loads(message.fields_json)["seq"])
            if len(reached) == len(mission):
                return

    async def watch_progress():
        async for p in drone.mission_raw.mission_progress():
            progress.append((p.current, p.total))
            if p.current == p.total == len(mission):
                return

    watchers = [asyncio.ensure_future(watch_reached()), asyncio.ensure_future(watch_progress())]
    await asyncio.sleep(0.5)  # let the subscriptions reach mavsdk_server before the flight starts
    await asyncio.wait_for(drone.action.arm(), 10)
    await asyncio.wait_for(drone.mission_raw.start_mission(), 10)
    seen["mode_flying"] = str(
        await asyncio.wait_for(first(drone.telemetry.flight_mode(), lambda m: str(m) == "MISSION"), 10)
    )
    try:
        await asyncio.wait_for(asyncio.gather(*watchers), 40)
    finally:
        for w in watchers:
            w.cancel()
    seen["reached"], seen["progress"], seen["mission"] = reached, progress, mission
    seen["in_air"] = await asyncio.wait_for(first(drone.telemetry.in_air()), 10)
    return seen


async def expectations(grpc_port: int) -> dict:
    """What a MAVSDK ground station reads before and during a take-off: health, VFR_HUD, a parameter, the protocol."""
    import json

    from mavsdk_grpc import System
    from mavsdk_grpc.mavlink_direct import MavlinkMessage

    drone = System(mavsdk_server_address="127.0.0.1", port=grpc_port)
    await drone.connect()
    await asyncio.wait_for(first(drone.core.connection_state(), lambda s: s.is_connected), 20)
    seen: dict = {"armable": await asyncio.wait_for(first(drone.telemetry.health(), lambda h: h.is_armable), 10)}
    seen["sysid"] = await asyncio.wait_for(drone.param.get_param_int("MAV_SYS_ID"), 10)  # WRONG_TYPE if a float

    answers: list = []

    async def watch_protocol_version():
        async for message in drone.mavlink_direct.message("PROTOCOL_VERSION"):
            answers.append(json.loads(message.fields_json))
            return

    watcher = asyncio.ensure_future(watch_protocol_version())
    await asyncio.sleep(0.5)  # let the subscription reach mavsdk_server
    request = {"target_system": 1, "target_component": 1, "command": M.MAV_CMD_REQUEST_PROTOCOL_VERSION, "confirmation": 0,
               "param1": 1, "param2": 0, "param3": 0, "param4": 0, "param5": 0, "param6": 0, "param7": 0}  # fmt: skip
    await drone.mavlink_direct.send_message(MavlinkMessage("COMMAND_LONG", 0, 0, 1, 1, json.dumps(request)))
    try:
        await asyncio.wait_for(watcher, 10)
    finally:
        watcher.cancel()
    seen["protocol_version"] = answers[0]

    seen["hud_on_ground"] = await asyncio.wait_for(first(drone.telemetry.fixedwing_metrics()), 10)
    await asyncio.wait_for(drone.action.arm(), 10)
    await asyncio.wait_for(drone.action.takeoff(), 10)
    seen["hud_climbing"] = await asyncio.wait_for(
        first(drone.telemetry.fixedwing_metrics(), lambda m: m.climb_rate_m_s > 1.0), 20
    )
    return seen


def test_mavsdk_server_sees_what_ground_stations_expect_of_skyfuse_sitl(sitl_and_server):
    seen = asyncio.run(asyncio.wait_for(expectations(sitl_and_server), 90))

    assert seen["armable"].is_armable  # SYS_STATUS: PREARM_CHECK present, enabled and healthy
    assert seen["sysid"] == 1
    assert (seen["protocol_version"]["version"], seen["protocol_version"]["min_version"],
            seen["protocol_version"]["max_version"]) == (200, 100, 200)  # fmt: skip
    ground, climbing = seen["hud_on_ground"], seen["hud_climbing"]
    assert ground.throttle_percentage == 0.0 and abs(ground.absolute_altitude_m - HOME[2]) < 5.0
    assert climbing.throttle_percentage > 0.0 and climbing.absolute_altitude_m > ground.absolute_altitude_m


def test_mavsdk_server_flies_a_mission_raw_mission_on_skyfuse_sitl(sitl_and_server):
    seen = asyncio.run(asyncio.wait_for(fly(sitl_and_server), 90))

    position, attitude = seen["position"], seen["attitude"]
    assert (
        abs(position.latitude_deg - HOME[0]) < 1e-4 and abs(position.longitude_deg - HOME[1]) < 1e-4
    )  # within the bias
    assert abs(position.absolute_altitude_m - HOME[2]) < 5.0
    assert math.isclose(math.sqrt(attitude.w**2 + attitude.x**2 + attitude.y**2 + attitude.z**2), 1.0, abs_tol=1e-4)
    assert seen["mode_before"] == "HOLD"  # PX4 AUTO.LOITER, as MAVSDK names it
    assert seen["mode_flying"] == "MISSION"

    sent = [(i.seq, i.frame, i.command, i.x, i.y, i.z) for i in seen["mission"]]
    assert [(i.seq, i.frame, i.command, i.x, i.y, i.z) for i in seen["downloaded"]] == sent

    assert seen["reached"] == [0, 1, 2, 3]  # MISSION_ITEM_REACHED for every item, in order
    assert seen["progress"][-1] == (4, 4)  # mission_raw: finished
    currents = [c for c, _ in seen["progress"]]
    assert currents == sorted(currents) and {1, 2, 3, 4} <= set(currents)
    assert seen["in_air"] is True  # it holds at the last waypoint
