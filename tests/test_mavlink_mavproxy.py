"""The bridge flies a leaf on `skyfuse sitl` through MAVProxy, a MAVLink router no one here wrote.

    skyfuse sitl --mavlink udpout:A  →  mavproxy.py --master=udpin:A --out=udpout:B  →  MavlinkBridge("udpin:B")

MAVProxy runs headless (`--daemon --non-interactive --default-modules=`) in its
own process group, as does the SITL; both are stopped with SIGTERM to the group
(then SIGKILL) whatever the test's outcome. Real MAVLink 2 over loopback UDP.
"""

from __future__ import annotations

import os
import subprocess

os.environ["MAVLINK20"] = "1"

import numpy as np
import pytest
from mavlink_peers import executable, free_udp_ports, log_tail, peer_process, sitl_command

from agents.mavlink import BridgeConfig, MavlinkBridge
from agents.mavlink.telemetry import Home, enu_about
from mapping.geo import enu2geodetic
from tst.geojson import GeoPolygon
from tst.model import ScanMapSingleNode, ScanMapSingleParams, Waypoint

HOME = Home(lon_deg=15.0, lat_deg=58.5, alt_amsl_m=100.0)
SYSID = 7


def _missing() -> str | None:
    """Why the stack cannot run here, or None."""
    if executable("mavproxy.py") is None:
        return "MAVProxy (PyPI mavproxy) is not installed: no mavproxy.py"
    skyfuse = executable("skyfuse")
    if skyfuse is None:
        return "the skyfuse console script is not installed"
    probe = subprocess.run([skyfuse, "sitl", "--help"], capture_output=True, timeout=60, check=False)
    if probe.returncode != 0:
        return "`skyfuse sitl` is not registered (engineer P's services/sitl_cli.py is missing)"
    return None


def _leaf(altitude_m: float = 12.0) -> ScanMapSingleNode:
    """A small scan-map-single leaf: a lawnmower over a 30 m × 40 m box north-east of home."""

    def lonlat(e: float, n: float) -> tuple[float, float]:
        lon, lat, _ = enu2geodetic(e, n, 0.0, HOME.lonlatalt)
        return float(lon), float(lat)

    corners = [lonlat(0, 10), lonlat(30, 10), lonlat(30, 50), lonlat(0, 50)]
    path = [
        Waypoint(lon=lon, lat=lat, alt=altitude_m)
        for lon, lat in (lonlat(0, 10), lonlat(0, 50), lonlat(15, 50), lonlat(15, 10))
    ]
    return ScanMapSingleNode(
        params=ScanMapSingleParams(
            region=GeoPolygon(coordinates=[[list(c) for c in corners + corners[:1]]]),
            altitude_m=altitude_m,
            speed_mps=8.0,
            path=path,
        )
    )


@pytest.fixture(params=["px4", "ardupilot"])
def stack(request, tmp_path):
    if (reason := _missing()) is not None:
        pytest.skip(reason)
    sitl_port, bridge_port = free_udp_ports(2)
    home = f"{HOME.lat_deg},{HOME.lon_deg},{HOME.alt_amsl_m}"
    sitl = sitl_command(sitl_port, home, "--platform", "quad", "--sysid", str(SYSID), "--autopilot", request.param,
                        speedup=4)  # fmt: skip
    router = [
        executable("mavproxy.py"),
        f"--master=udpin:127.0.0.1:{sitl_port}",
        f"--out=udpout:127.0.0.1:{bridge_port}",
        "--daemon",
        "--non-interactive",
        "--default-modules=",
        f"--state-basedir={tmp_path}",
    ]
    config = BridgeConfig(heartbeat_timeout_s=30.0, takeoff_timeout_s=60.0)
    with (
        peer_process(router, tmp_path / "mavproxy.log", cwd=tmp_path) as mavproxy,
        peer_process(sitl, tmp_path / "sitl.log", cwd=tmp_path) as vehicle,
        MavlinkBridge(f"udpin:127.0.0.1:{bridge_port}", target_system=SYSID, config=config) as bridge,
    ):
        try:
            yield request.param, bridge
        finally:
            if mavproxy.poll() is not None or vehicle.poll() is not None:
                print(
                    "mavproxy:\n" + log_tail(tmp_path / "mavproxy.log") + "\nsitl:\n" + log_tail(tmp_path / "sitl.log")
                )


def test_bridge_flies_a_leaf_on_the_sitl_through_mavproxy(stack):
    autopilot, bridge = stack
    vehicle = bridge.wait_heartbeat()
    assert (vehicle.system_id, vehicle.autopilot) == (SYSID, autopilot)  # detected from HEARTBEAT.autopilot
    modes: list[str] = []
    bridge.link.subscribe(lambda _: modes.append(bridge.mode), types=["HEARTBEAT"])
    item_reached: list[int] = []  # what the vehicle itself sent, through the router
    bridge.link.subscribe(lambda m: item_reached.append(m.seq), types=["MISSION_ITEM_REACHED"])
    poses = bridge.poses()
    truth = bridge.truth_poses(wait_s=10.0)
    assert truth is not None, "the SITL sends SIM_STATE (simulation truth), and MAVProxy forwards it"
    leaf = _leaf()

    report = bridge.fly_leaf(leaf, timeout_s=240.0)

    # Mission: (ArduPilot: home at seq 0,) take-off, speed, then the leaf's path; every item reached once, in order.
    home = ["home"] if autopilot == "ardupilot" else []
    assert [it.kind for it in report.mission.items] == home + ["takeoff", "speed"] + ["waypoint"] * len(
        leaf.params.path
    )
    assert report.completed and not report.aborted
    # ArduPilot stores home at seq 0 and never flies it: the vehicle reports items from 1; PX4 flies from 0.
    first = 1 if autopilot == "ardupilot" else 0
    assert report.reached_seqs == list(range(first, len(report.mission.items))) and report.inferred_seqs == []
    if autopilot == "ardupilot":  # MISSION_START in AUTO resumes the running mission: each item reported once
        assert item_reached == report.reached_seqs
    else:  # PX4's MISSION_START (re)starts at its param1 (0), so the take-off after AUTO.MISSION may repeat
        assert list(dict.fromkeys(item_reached)) == report.reached_seqs
    assert report.waypoints_reached == list(range(len(leaf.params.path)))
    # The modes each autopilot is driven through: PX4 AUTO.MISSION; ArduPilot GUIDED (arm, take off), then AUTO.
    flown = [m for i, m in enumerate(modes) if i == 0 or m != modes[i - 1]]
    if autopilot == "ardupilot":
        assert flown.index("GUIDED") < flown.index("AUTO")
    else:
        assert "MISSION" in flown
    # The SITL ACKs every command, MISSION_START included.
    assert report.arm.accepted and report.takeoff.accepted
    assert (report.start.ack, report.start.confirmed_by) == ("accepted", "ack")
    # What the vehicle holds is what was uploaded (a download through the router).
    held = bridge.download_mission()
    assert [(i.seq, i.command, i.frame, i.x, i.y, i.z) for i in held] == [
        (i.seq, i.command, i.frame, i.x, i.y, i.z) for i in report.mission.items
    ]

    # Truth ends at the last waypoint (ENU about home, z up); the estimate is near it, off by the error model.
    last = leaf.params.path[-1]
    goal = enu_about(HOME, lon_deg=last.lon, lat_deg=last.lat, alt_amsl_m=HOME.alt_amsl_m + last.alt)
    end_truth = truth.samples[-1].position_enu_m
    assert np.linalg.norm(end_truth[:2] - goal[:2]) < 2 * bridge.config.acceptance_radius_m + 1.0
    assert end_truth[2] == pytest.approx(last.alt, abs=1.5)
    end_estimate = poses.samples[-1].position_enu_m
    assert np.linalg.norm(end_estimate - end_truth) < 15.0
    # The northward first leg is +y in both streams.
    north = [
        s
        for s in truth.samples
        if s.position_enu_m[2] > 10.0 and 15.0 < s.position_enu_m[1] < 45.0 and abs(s.position_enu_m[0]) < 3.0
    ]
    assert north and all(s.velocity_enu_mps[1] > 0 for s in north)
    poses.close()
    truth.close()
