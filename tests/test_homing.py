"""The way home: a leaf carries its homing routed round the no-fly zones, and `skyfuse fly` flies it.

The planner routes the way home clear of the zones grown by the keep-out margin
(`delegation.coverage`, step 6). The leaf keeps that route's bends in
`params.homing`; the mission is the path, then those bends, and the on-complete
RTL then flies only the route's last leg, which has home in sight. Checked in
metres (the mission's UTM zone) with shapely distances on every leg, densely
sampled: from the take-off at home through every mission item read back from the
vehicle (MISSION_REQUEST_LIST), and the RTL leg home.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import threading
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")

import numpy as np
import pytest
import shapely
from pymavlink import mavutil

sys.path.insert(0, str(Path(__file__).parent))
from mavlink_peers import free_udp_port, log_tail, peer_process, sitl_command, skyfuse, wait_until

from agents.mavlink import MavlinkBridge
from agents.mavlink.mission import survey_mission
from delegation.cando import can_do
from delegation.context import DelegationContext
from delegation.plan import plan_mission
from delegation.profiles import Fleet, LonLat
from mapping.geo import LonLatAlt, geometry_lonlat2utm, geometry_utm2lonlat, utm_crs_for_bounds
from services.inputs import read_model, read_tst
from tst.model import node_from_dict
from tst.serialization import dumps, json_schema, loads

mavlink = mavutil.mavlink
ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "examples" / "motala"
DENSE_DEG = 0.5  # arc samples for the fixed-wing's turns
TOL = 0.02  # m: mission items hold positions to 1e-7°, about a centimetre
NAV = (mavlink.MAV_CMD_NAV_TAKEOFF, mavlink.MAV_CMD_NAV_WAYPOINT)  # the items that move the vehicle


def leaves(plan):
    return {n.agent: n for _, n in plan.walk() if n.kind == "scan-map-single" and n.agent}


def utm_xy(lon, lat, crs) -> np.ndarray:
    return np.array(geometry_lonlat2utm(shapely.Point(lon, lat), crs).coords[0])


def zones_of(goal, crs):
    return shapely.union_all([geometry_lonlat2utm(a.to_shapely(), crs) for a in goal.params.no_fly])


def with_zone(goal, zone, crs):
    data = goal.model_dump(mode="json")
    data["params"]["no_fly"].append(shapely.geometry.mapping(geometry_utm2lonlat(zone, crs)))
    return node_from_dict(data)


def closest_approach(lonlat_legs, crs, zones) -> float:
    """The least distance to the zones along a polyline of (lon, lat), sampled every metre, m."""
    xy = np.column_stack(geometry_lonlat2utm(shapely.LineString(lonlat_legs), crs).xy)
    dense = shapely.segmentize(shapely.LineString(xy), 1.0)
    return float(shapely.distance(shapely.points(shapely.get_coordinates(dense)), zones).min())


def flown_with_rtl(items, home_lonlat) -> list[tuple[float, float]]:
    """Take-off at home, every item that moves the vehicle in order, then RTL's straight leg home."""
    moves = [(i.y / 1e7, i.x / 1e7) for i in items if i.command in NAV]
    return [home_lonlat, *moves, home_lonlat]


def straight_home_cuts_the_margin(leaf, agent, crs, zones) -> bool:
    end, home = leaf.params.path[-1], (agent.start.lon, agent.start.lat)
    return closest_approach([(end.lon, end.lat), home], crs, zones) < leaf.params.keep_out_m


@pytest.fixture(scope="module")
def zone_on_the_way_home():
    """The Motala example with a 50 m square no-fly zone on each agent's straight way home.

    Each zone sits a fraction of the way from the agent's start to where its leaf ends; a zone moves the
    parts, and so the ends, so the first fraction after which both straight lines home still cut the margin
    is the scenario.
    """
    goal, fleet = read_tst(EXAMPLE / "goal.json"), read_model(EXAMPLE / "fleet.yaml", Fleet)
    first = plan_mission(goal, fleet)
    assert first.ok, first.reason
    crs = first.crs
    for fraction in (0.6, 0.5, 0.7, 0.4, 0.8):
        with_zones = goal
        for agent_id, leaf in leaves(first.plan).items():
            start, end = fleet.get(agent_id).start, leaf.params.path[-1]
            home = utm_xy(start.lon, start.lat, crs)
            centre = home + fraction * (utm_xy(end.lon, end.lat, crs) - home)
            with_zones = with_zone(with_zones, shapely.box(*(centre - 25.0), *(centre + 25.0)), crs)
        result = plan_mission(with_zones, fleet)
        zones = zones_of(with_zones, crs)
        if result.ok and all(
            straight_home_cuts_the_margin(leaf, fleet.get(a), crs, zones) for a, leaf in leaves(result.plan).items()
        ):
            return with_zones, fleet, result
    pytest.fail("no zone placement left both straight lines home across the margin")


def test_every_leaf_carries_its_way_home_round_a_zone_and_its_mission_keeps_the_margin_to_home(zone_on_the_way_home):
    goal, fleet, result = zone_on_the_way_home
    crs, zones = result.crs, zones_of(goal, result.crs)
    planned = leaves(result.plan)
    assert sorted(planned) == ["fw0", "rmax0"]
    for agent_id, leaf in planned.items():
        agent, p = fleet.get(agent_id), leaf.params
        home = (agent.start.lon, agent.start.lat)
        straight = closest_approach([(p.path[-1].lon, p.path[-1].lat), home], crs, zones)
        assert straight < p.keep_out_m, (agent_id, straight)  # RTL from the path's end would cut the margin
        assert p.homing and {w.alt for w in p.homing} == {p.altitude_m}
        # the mission as the bridge plans it for the leaf, and RTL's leg home from its last item
        items = survey_mission(
            list(p.path),
            homing=list(p.homing),
            home=LonLatAlt(lon=home[0], lat=home[1], alt_m=0.0),
            speed_mps=p.speed_mps,
            fixed_wing=agent.platform == "fixed-wing",
        ).items
        assert [i.kind for i in items][-len(p.homing) :] == ["homing"] * len(p.homing)
        assert closest_approach(flown_with_rtl(items, home), crs, zones) >= p.keep_out_m - TOL, agent_id
        # the bends are the planner's way home, and a fixed-wing's turns on it keep the margin on their true arcs
        again = can_do(agent, leaf, DelegationContext(mission_start=result.mission_start), exact=True).estimate.path
        bends = np.array([utm_xy(w.lon, w.lat, crs) for w in p.homing])
        assert np.allclose(bends, again.homing[1:-1], atol=1e-3)
        assert bool(again.homing_legs) == (agent.platform == "fixed-wing")
        for word in again.homing_legs:
            assert shapely.distance(shapely.points(word.sample(DENSE_DEG)), zones).min() >= p.keep_out_m - 1e-6


def test_skyfuse_plan_writes_the_way_home_into_plan_json_and_plan_geojson(zone_on_the_way_home, tmp_path):
    goal, fleet, result = zone_on_the_way_home
    (tmp_path / "goal.json").write_text(dumps(goal, "json"))
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "services.cli",
            "plan",
            str(tmp_path / "goal.json"),
            "--fleet",
            str(EXAMPLE / "fleet.yaml"),
            "--out",
            str(tmp_path / "plan"),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    written = leaves(read_tst(tmp_path / "plan" / "plan.json"))
    assert {a: leaf.params.homing for a, leaf in written.items()} == {
        a: leaf.params.homing for a, leaf in leaves(result.plan).items()
    }
    features = json.loads((tmp_path / "plan" / "plan.geojson").read_text())["features"]
    ways = {f["properties"]["agent"]: f for f in features if f["properties"]["role"] == "homing"}
    zones = zones_of(goal, result.crs)
    assert sorted(ways) == ["fw0", "rmax0"]
    for agent_id, way in ways.items():
        p, start = written[agent_id].params, fleet.get(agent_id).start
        line = way["geometry"]["coordinates"]
        assert way["geometry"]["type"] == "LineString" and {len(c) for c in line} == {2}  # RFC 7946: 2-D positions
        assert line == [[w.lon, w.lat] for w in [p.path[-1], *p.homing]] + [[start.lon, start.lat]]
        assert way["properties"]["bends"] == len(p.homing) and way["properties"]["keep_out_m"] == p.keep_out_m
        assert closest_approach(line, result.crs, zones) >= p.keep_out_m - TOL
        again = can_do(
            fleet.get(agent_id), written[agent_id], DelegationContext(mission_start=result.mission_start), exact=True
        ).estimate.path
        assert way["properties"]["length_m"] == pytest.approx(again.homing_m, abs=0.1)


def test_a_plan_written_before_the_way_home_was_kept_still_loads_and_flies_straight_home():
    goal, fleet = read_tst(EXAMPLE / "goal.json"), read_model(EXAMPLE / "fleet.yaml", Fleet)
    plan = plan_mission(goal, fleet).plan
    data = json.loads(dumps(plan, "json"))

    def forget_homing(node):
        if node["kind"] == "scan-map-single":
            assert "homing" in node["params"]
            del node["params"]["homing"]
        for child in node["children"]:
            forget_homing(child)

    forget_homing(data)
    old = loads(json.dumps(data), "json")
    assert {a: leaf.params.homing for a, leaf in leaves(old).items()} == {"fw0": [], "rmax0": []}
    assert loads(dumps(plan, "json"), "json") == plan  # the field round-trips
    leaf_params = json_schema()["$defs"]["ScanMapSingleParams"]["properties"]
    assert leaf_params["homing"]["items"] == {"$ref": "#/$defs/Waypoint"}
    rmax = leaves(old)["rmax0"]
    items = survey_mission(list(rmax.params.path), homing=list(rmax.params.homing)).items
    assert [i.kind for i in items] == ["takeoff"] + ["waypoint"] * len(rmax.params.path)


# --- against `skyfuse sitl` -----------------------------------------------------------------------------------


def read_back_mission(port: int, attempts: int = 3) -> list:
    """The vehicle's mission, with pymavlink: MISSION_REQUEST_LIST → MISSION_COUNT → one MISSION_ITEM_INT per seq."""
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=245)
    try:
        assert conn.wait_heartbeat(timeout=10) is not None, "no HEARTBEAT from the vehicle"
        target = (conn.target_system, conn.target_component)
        count = None
        for _ in range(attempts):
            conn.mav.mission_request_list_send(*target, mavlink.MAV_MISSION_TYPE_MISSION)
            if (count := conn.recv_match(type="MISSION_COUNT", blocking=True, timeout=2)) is not None:
                break
        assert count is not None, "no MISSION_COUNT"
        items = []
        for seq in range(count.count):
            for _ in range(attempts):
                conn.mav.mission_request_int_send(*target, seq, mavlink.MAV_MISSION_TYPE_MISSION)
                item = conn.recv_match(type="MISSION_ITEM_INT", blocking=True, timeout=2)
                if item is not None and item.seq == seq:
                    break
            else:
                raise AssertionError(f"no MISSION_ITEM_INT {seq}")
            items.append(item)
        conn.mav.mission_ack_send(*target, mavlink.MAV_MISSION_ACCEPTED, mavlink.MAV_MISSION_TYPE_MISSION)
        return items
    finally:
        conn.close()


def test_the_example_leafs_mission_read_back_from_the_vehicle_keeps_the_margin_on_every_leg_home(
    zone_on_the_way_home, tmp_path
):
    goal, fleet, result = zone_on_the_way_home
    leaf, start = leaves(result.plan)["rmax0"], fleet.get("rmax0").start
    port = free_udp_port()
    sitl = sitl_command(port, f"{start.lat},{start.lon},100", "--no-raw-sensors")
    log = tmp_path / "sitl.log"
    with peer_process(sitl, log):
        with MavlinkBridge(f"udpin:127.0.0.1:{port}") as bridge:
            bridge.wait_heartbeat(10.0)
            cancelled = threading.Event()
            cancelled.set()  # upload the leaf's mission, then stop before arming
            report = bridge.fly_leaf(leaf, cancel=cancelled)
        items = read_back_mission(port)
    assert report.aborted and report.abort_reason == "cancelled" and report.arm is None, log_tail(log)
    assert len(items) == len(report.mission) == 2 + len(leaf.params.path) + len(leaf.params.homing)
    assert [i.command for i in items][-len(leaf.params.homing) :] == [mavlink.MAV_CMD_NAV_WAYPOINT] * len(
        leaf.params.homing
    )
    zones = zones_of(goal, result.crs)
    home = (start.lon, start.lat)
    assert closest_approach(flown_with_rtl(items, home), result.crs, zones) >= leaf.params.keep_out_m - TOL
    # the same mission without its last items, the way home: RTL's straight leg would cut the margin
    survey = items[: len(items) - len(leaf.params.homing)]
    assert closest_approach(flown_with_rtl(survey, home), result.crs, zones) < leaf.params.keep_out_m


# A small site beside the SITL's default home, in metres east and north of it: one lane at 30 m, and a zone
# on the straight line from the lane's far end back home (but 44 m and more from the lane and the transit, so
# only the way home bends). Small so the flight is short: the way round the zone still takes about 40 s.
HOME = (58.5, 15.0)  # lat, lon
CRS = utm_crs_for_bounds(HOME[1], HOME[0], HOME[1], HOME[0])


def small_site():
    x0, y0 = utm_xy(HOME[1], HOME[0], CRS)
    region = shapely.box(x0 + 120, y0 + 222, x0 + 240, y0 + 270)
    zone = shapely.box(x0 + 82, y0 + 72, x0 + 112, y0 + 102)
    goal = node_from_dict(
        {
            "kind": "goal",
            "name": "homeward",
            "params": {
                "goal": "map-region",
                "region": shapely.geometry.mapping(geometry_utm2lonlat(region, CRS)),
                "no_fly": [shapely.geometry.mapping(geometry_utm2lonlat(zone, CRS))],
            },
        }
    )
    rmax = read_model(EXAMPLE / "fleet.yaml", Fleet).get("rmax0")
    rmax = rmax.model_copy(update={"start": LonLat(lon=HOME[1], lat=HOME[0]), "survey_altitude_m": 30.0})
    return goal, Fleet(agents=[rmax])


def sitl_time(log: str, event: str) -> float:
    """The SITL's simulated time of its first `event` line ("[t=   12.34 s] mission item 3 reached")."""
    match = re.search(r"\[t=\s*([0-9.]+) s\] " + re.escape(event) + "\n", log)
    assert match is not None, f"the SITL never logged {event!r}"
    return float(match.group(1))


def test_skyfuse_fly_flies_the_way_home_under_the_mission_captures_only_the_survey_then_rtl_lands(tmp_path):
    goal, fleet = small_site()
    result = plan_mission(goal, fleet)
    assert result.ok, result.reason
    leaf = leaves(result.plan)["rmax0"]
    p, zones = leaf.params, zones_of(goal, result.crs)
    home = (HOME[1], HOME[0])
    assert p.homing and closest_approach([(p.path[-1].lon, p.path[-1].lat), home], result.crs, zones) == 0.0
    (tmp_path / "leaf.json").write_text(dumps(leaf, "json"))
    port, out, log = free_udp_port(), tmp_path / "out", tmp_path / "sitl.log"
    # no IMU/GNSS streams: fewer datagrams for a busy reader to lose
    sitl = sitl_command(port, f"{HOME[0]},{HOME[1]},100", "--no-raw-sensors")
    with peer_process(sitl, log):
        done = subprocess.run(
            [
                skyfuse(),
                "fly",
                str(tmp_path / "leaf.json"),
                "--mavlink",
                f"udpin:127.0.0.1:{port}",
                "--sensor",
                "lidar",
                "--out",
                str(out),
                "--timeout",
                "120",
            ],
            capture_output=True,
            text=True,
            timeout=180,
            check=False,
        )
        landed = wait_until(lambda: "landed" in log.read_text().split("mode RTL")[-1], 60.0, 0.2)
        items = read_back_mission(port)
    assert done.returncode == 0, done.stderr + log_tail(log)
    assert landed, log_tail(log)
    # the mission: take-off, speed, the path, then the way home's bends; every leg and RTL's keep the margin
    assert len(items) == 2 + len(p.path) + len(p.homing)
    assert closest_approach(flown_with_rtl(items, home), result.crs, zones) >= p.keep_out_m - TOL
    summary = json.loads((out / "flight.json").read_text())
    assert summary["items_reached"] == summary["items_total"] == len(items)
    assert summary["homing_items"] == len(p.homing)
    assert summary["on_complete"] == {"action": "rtl", "result": "accepted"}
    events = log.read_text()
    last = len(items) - 1
    assert events.index("mode RTL") > events.index(f"mission item {last} reached"), events  # home after the bends
    # the sensor captured the survey only: up to the path's last waypoint, not on the way home
    survey_end = sitl_time(events, f"mission item {last - len(p.homing)} reached")
    homed = sitl_time(events, f"mission item {last} reached")
    captured = np.array(summary["chunk_times_s"])
    assert homed - survey_end > 20.0  # the way home takes a while
    # (a lost MISSION_ITEM_REACHED is concluded from the next MISSION_CURRENT: within its 1 s period)
    assert captured.max() <= survey_end + 1.5, (captured.max(), survey_end)
