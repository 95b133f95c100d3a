"""Keep-out margins: no path, turn or covered part comes within the margin of a no-fly zone.

Checked in metres (the mission's UTM zone) with shapely distances: every waypoint and
every chord between them, and each fixed-wing Dubins turn sampled every half degree
(its true arc, not the 10° waypoints the plan keeps).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import shapely

from delegation.cando import can_do
from delegation.context import DelegationContext
from delegation.coverage import plan_coverage
from delegation.keep_out import effective_keep_out, margin_shares, platform_keep_out
from delegation.plan import plan_mission
from delegation.profiles import AgentProfile, Fleet, LonLat
from mapping.geo import LonLatAlt, geometry_lonlat2utm, geometry_utm2lonlat, utm_crs_for_bounds
from services.inputs import read_model, read_tst
from tst.model import node_from_dict

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "motala"
DENSE_DEG = 0.5  # arc samples for the check
TOL = 1e-6  # m

# A held-out-style site east of the example, drawn in metres in UTM 33N: a slanted
# quadrilateral with a notch, one zone just inside its east end where the lanes turn,
# and one just outside its north-west corner, 10 m beyond the edge.
CRS = utm_crs_for_bounds(15.05, 58.53, 15.05, 58.53)
X0, Y0 = 503_000.0, 6_487_300.0
SITE = shapely.Polygon([(X0, Y0), (X0 + 900, Y0 + 60), (X0 + 860, Y0 + 640), (X0 + 40, Y0 + 560)]).difference(
    shapely.box(X0 + 380, Y0 + 480, X0 + 520, Y0 + 700)
)
ZONES = [
    shapely.Polygon([(X0 + 800, Y0 + 250), (X0 + 860, Y0 + 300), (X0 + 790, Y0 + 360)]),  # east end, inside
    shapely.box(X0 - 60, Y0 + 570, X0 + 20, Y0 + 640),  # beyond the north-west corner
]


def lonlat(geom):
    return shapely.geometry.mapping(geometry_utm2lonlat(geom, CRS))


def site_goal(keep_out_m=None):
    params = {"goal": "map-region", "region": lonlat(SITE), "no_fly": [lonlat(z) for z in ZONES]}
    if keep_out_m is not None:
        params["keep_out_m"] = keep_out_m
    return node_from_dict(
        {
            "kind": "goal",
            "name": "held-out",
            "params": params,
            "constraints": [
                {"type": "time-window", "not_before": "2026-06-12T11:00:00Z", "not_after": "2026-06-12T14:00:00Z"}
            ],
        }
    )


def wide_turning_fleet() -> Fleet:
    """The example pair, the fixed-wing with a 45 m turn radius: its margin is 45 m, the RMAX's 30 m."""
    fleet = read_model(EXAMPLE / "fleet.yaml", Fleet)
    return Fleet(
        agents=[a.model_copy(update={"min_turn_radius_m": 45.0}) if a.id == "fw0" else a for a in fleet.agents]
    )


def leaves(plan):
    return [n for _, n in plan.walk() if n.kind == "scan-map-single" and n.agent]


def nearest_approach(result, goal, fleet):
    """Per leaf: (agent, margin kept, closest waypoint chord, closest dense arc sample, closest part edge), m."""
    crs = result.crs
    zones = shapely.union_all([geometry_lonlat2utm(a.to_shapely(), crs) for a in goal.params.no_fly])
    rows = []
    for leaf in leaves(result.plan):
        path = np.column_stack(
            geometry_lonlat2utm(shapely.LineString([(w.lon, w.lat) for w in leaf.params.path]), crs).xy
        )
        part = geometry_lonlat2utm(leaf.params.region.to_shapely(), crs)
        chords = shapely.distance(shapely.LineString(path), zones)
        assert shapely.distance(shapely.points(path), zones).min() >= chords - TOL
        # The same leaf planned again from the agent's start gives the same path, with its Dubins words.
        agent = fleet.get(leaf.agent)
        again = can_do(agent, leaf, DelegationContext(mission_start=result.mission_start), exact=True)
        assert again.ok, again.reason
        legs = again.estimate.path.dubins_legs + again.estimate.path.transit_legs
        assert np.allclose(again.estimate.path.flown, path, atol=1e-3)
        assert bool(legs) == (agent.platform == "fixed-wing")
        arcs = min((shapely.distance(shapely.points(w.sample(DENSE_DEG)), zones).min() for w in legs), default=np.inf)
        rows.append((leaf.agent, leaf.params.keep_out_m, chords, arcs, part.distance(zones)))
    return rows


def test_the_margin_rule_default_turn_radius_and_goal():
    assert platform_keep_out(None, 0.0) == 30.0
    assert platform_keep_out(None, 45.0) == 45.0  # a fixed-wing's turn radius, when larger
    assert platform_keep_out(10.0, 45.0) == 10.0  # the profile's own setting
    assert effective_keep_out(30.0, None) == 30.0
    assert effective_keep_out(30.0, 50.0) == 50.0  # a goal raises it
    assert effective_keep_out(45.0, 20.0) == 45.0  # and never lowers it
    fw = read_model(EXAMPLE / "fleet.yaml", Fleet).get("fw0")
    assert fw.keep_out == 30.0
    assert AgentProfile.model_validate({**fw.model_dump(), "min_turn_radius_m": 80}).keep_out == 80.0
    assert AgentProfile.model_validate({**fw.model_dump(), "keep_out_m": 50}).keep_out == 50.0
    with pytest.raises(ValueError):
        AgentProfile.model_validate({**fw.model_dump(), "keep_out_m": -1})


def test_the_example_plan_keeps_30_m_from_the_farm():
    goal = read_tst(EXAMPLE / "goal.json")
    fleet = read_model(EXAMPLE / "fleet.yaml", Fleet)
    result = plan_mission(goal, fleet)
    assert result.ok, result.reason
    rows = nearest_approach(result, goal, fleet)
    assert sorted(r[0] for r in rows) == ["fw0", "rmax0"]
    for agent, margin, chords, arcs, part in rows:
        assert margin == 30.0
        assert chords >= 30.0 and arcs >= 30.0 and part >= 30.0, (agent, chords, arcs, part)
    assert result.kept_out_m2 > 0.0


def test_a_held_out_site_keeps_each_agents_margin_and_its_parts_the_teams():
    goal, fleet = site_goal(), wide_turning_fleet()
    result = plan_mission(goal, fleet)
    assert result.ok, result.reason
    crs = result.crs
    zones = shapely.union_all([geometry_lonlat2utm(a.to_shapely(), crs) for a in goal.params.no_fly])
    rows = {r[0]: r for r in nearest_approach(result, goal, fleet)}
    assert rows["fw0"][1] == 45.0 and rows["rmax0"][1] == 30.0
    for agent, margin, chords, arcs, part in rows.values():
        assert chords >= margin and arcs >= margin, (agent, margin, chords, arcs)
        assert part >= 45.0 - TOL, (agent, part)  # cut with the team's widest margin
    # the parts do not overlap the zones grown by that margin, and tile what is left
    parts = [geometry_lonlat2utm(leaf.params.region.to_shapely(), crs) for leaf in leaves(result.plan)]
    grown = zones.buffer(45.0, quad_segs=64)
    region = geometry_lonlat2utm(goal.params.region.to_shapely(), crs)
    assert all(p.intersection(grown).area < 1e-6 for p in parts)
    assert shapely.union_all(parts).symmetric_difference(region.difference(grown)).area < 1e-3 * region.area
    lost = region.difference(zones).area - shapely.union_all(parts).area
    assert result.kept_out_m2 == pytest.approx(lost, rel=1e-6)
    assert sum(r.kept_out_m2 for r in result.agents) == pytest.approx(lost, rel=1e-6)


def test_a_goal_margin_raises_every_agents():
    goal, fleet = site_goal(keep_out_m=60.0), wide_turning_fleet()
    result = plan_mission(goal, fleet)
    assert result.ok, result.reason
    for agent, margin, chords, arcs, part in nearest_approach(result, goal, fleet):
        assert margin == 60.0 and min(chords, arcs, part) >= 60.0 - TOL, (agent, chords, arcs, part)


def test_a_hand_written_leaf_is_cut_clear_of_the_margin_and_says_so():
    fleet = read_model(EXAMPLE / "fleet.yaml", Fleet)
    leaf = node_from_dict(
        {
            "kind": "scan-map-single",
            "name": "by-hand",
            "params": {"region": lonlat(SITE), "no_fly": [lonlat(z) for z in ZONES]},
        }
    )
    result = plan_mission(leaf, fleet)
    assert result.ok, result.reason
    (planned,) = leaves(result.plan)
    part = geometry_lonlat2utm(planned.params.region.to_shapely(), result.crs)
    region = geometry_lonlat2utm(leaf.params.region.to_shapely(), result.crs)
    zones = shapely.union_all([geometry_lonlat2utm(z.to_shapely(), result.crs) for z in leaf.params.no_fly])
    assert planned.params.keep_out_m == 30.0 and part.distance(zones) >= 30.0 - TOL
    assert planned.params.kept_out_m2 == pytest.approx(region.difference(zones).area - part.area, rel=1e-6)
    assert result.kept_out_m2 == planned.params.kept_out_m2


@pytest.mark.parametrize("radius", [0.0, 30.0])
def test_the_coverage_planner_keeps_the_margin_round_a_zone_inside_a_part(radius):
    part = shapely.box(0, 0, 600, 400)
    zone = shapely.box(420, 150, 470, 210)
    margin = max(30.0, radius)
    path = plan_coverage(
        part.difference(zone.buffer(margin, quad_segs=64)), 60.0, min_turn_radius=radius, no_fly=zone, keep_out_m=margin
    )
    assert path.keep_out_m == margin
    assert shapely.LineString(path.waypoints).distance(zone) >= margin
    for word in path.dubins_legs:
        assert shapely.distance(shapely.points(word.sample(DENSE_DEG)), zone).min() >= margin
    assert path.coverage_fraction > 0.99


def test_the_lost_area_is_shared_by_nearness_and_sums_to_the_whole():
    zone = shapely.box(400, 250, 550, 400)
    lost = zone.buffer(30.0).difference(zone)
    left, right = (
        shapely.box(0, 0, 475, 600).difference(zone.buffer(30.0)),
        shapely.box(475, 0, 1000, 600).difference(zone.buffer(30.0)),
    )
    shares = margin_shares([left, right], lost, 30.0)
    assert shares.sum() == pytest.approx(lost.area)
    assert shares[0] == pytest.approx(shares[1], rel=0.02)  # the zone sits astride the cut


def test_skyfuse_plan_reports_the_margin_and_the_ground_lost_in_its_table_and_files(tmp_path):
    import json
    import subprocess
    import sys

    root = EXAMPLE.parent.parent
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "services.cli",
            "plan",
            str(EXAMPLE / "goal.json"),
            "--fleet",
            str(EXAMPLE / "fleet.yaml"),
            "--out",
            str(tmp_path),
        ],
        cwd=root,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    header = next(line for line in proc.stdout.splitlines() if line.strip().startswith("agent"))
    assert header.split()[-4:] == ["margin", "m", "lost", "ha"]
    fw0 = next(line for line in proc.stdout.splitlines() if line.strip().startswith("fw0")).split()
    plan = read_tst(tmp_path / "plan.json")
    lost = {leaf.agent: leaf.params.kept_out_m2 for leaf in leaves(plan)}
    assert {leaf.params.keep_out_m for leaf in leaves(plan)} == {30.0}
    assert fw0[-2:] == ["30", f"{lost['fw0'] / 1e4:.2f}"]
    total = sum(lost.values())
    assert total > 1e4  # the farm's 30 m ring: over a hectare
    assert f"keep-out: {total / 1e4:.2f} ha beside the no-fly zones lost to the margin" in proc.stdout
    features = json.loads((tmp_path / "plan.geojson").read_text())["features"]
    region = next(f["properties"] for f in features if f["properties"]["role"] == "region")
    assert region["kept_out_m2"] == pytest.approx(total, abs=0.1)
    for f in features:
        if f["properties"]["role"] in ("part", "path"):
            assert f["properties"]["keep_out_m"] == 30.0
        if f["properties"]["role"] == "part":
            assert f["properties"]["kept_out_m2"] == pytest.approx(lost[f["properties"]["agent"]], abs=0.1)


def test_a_margin_that_cuts_the_region_apart_is_refused_naming_the_pieces():
    # A wall across the site that leaves 20 m at either end: the region stays in one piece,
    # its 30 m margin does not.
    wall = shapely.box(X0 + 200, Y0 + 34, X0 + 220, Y0 + 555)
    assert SITE.difference(wall).geom_type == "Polygon"
    goal = node_from_dict(
        {
            "kind": "goal",
            "name": "walled",
            "params": {"goal": "map-region", "region": lonlat(SITE), "no_fly": [lonlat(wall)]},
        }
    )
    result = plan_mission(goal, read_model(EXAMPLE / "fleet.yaml", Fleet))
    assert not result.ok
    assert "cannot partition walled: the no-fly zones and their 30 m keep-out margin cut walled into 2" in result.reason
    assert " ha, " in result.reason and "lower keep_out_m" in result.reason


# A wall of a no-fly zone 600 m west of the held-out site, and both agents starting beyond it:
# the straight line from either start to its first coverage waypoint crosses the wall.
WALL = shapely.box(X0 - 700, Y0 - 200, X0 - 640, Y0 + 800)
STARTS = {"rmax0": (X0 - 1000, Y0 + 150), "fw0": (X0 - 1000, Y0 + 450)}


def test_the_transit_from_a_start_beyond_a_zone_is_routed_round_it_and_keeps_the_margin():
    from agents.mavlink.mission import survey_mission

    goal = node_from_dict(
        {
            "kind": "goal",
            "name": "beyond-the-wall",
            "params": {"goal": "map-region", "region": lonlat(SITE), "no_fly": [lonlat(z) for z in ZONES + [WALL]]},
            "constraints": [
                {"type": "time-window", "not_before": "2026-06-12T11:00:00Z", "not_after": "2026-06-12T14:00:00Z"}
            ],
        }
    )
    fleet = wide_turning_fleet()
    starts = {}
    for agent in fleet.agents:
        lon, lat = geometry_utm2lonlat(shapely.Point(STARTS[agent.id]), CRS).coords[0]
        starts[agent.id] = agent.model_copy(update={"start": LonLat(lon=lon, lat=lat)})
    fleet = Fleet(agents=list(starts.values()))
    result = plan_mission(goal, fleet)
    assert result.ok, result.reason
    crs = result.crs
    zones = shapely.union_all([geometry_lonlat2utm(a.to_shapely(), crs) for a in goal.params.no_fly])
    wall = geometry_lonlat2utm(geometry_utm2lonlat(WALL, CRS), crs)
    for agent, margin, chords, arcs, _ in nearest_approach(result, goal, fleet):
        assert chords >= margin and arcs >= margin, (agent, margin, chords, arcs)
    for leaf in leaves(result.plan):
        agent, margin = fleet.get(leaf.agent), leaf.params.keep_out_m
        home = np.array(geometry_lonlat2utm(shapely.Point(agent.start.lon, agent.start.lat), crs).coords[0])
        again = can_do(agent, leaf, DelegationContext(mission_start=result.mission_start), exact=True).estimate
        path = again.path
        # the straight line the vehicle flew before, from take-off to the entry, crosses the wall
        assert shapely.LineString([home, path.waypoints[0]]).intersects(wall)
        # the mission as uploaded: take-off at home, then the leaf's waypoints
        items = survey_mission(
            list(leaf.params.path),
            home=LonLatAlt(lon=agent.start.lon, lat=agent.start.lat, alt_m=0.0),
            fixed_wing=agent.platform == "fixed-wing",
        ).items
        lonlat_flown = [(i.y / 1e7, i.x / 1e7) for i in items if i.kind in ("takeoff", "waypoint")]
        flown = shapely.LineString(lonlat_flown)
        xy = np.column_stack(geometry_lonlat2utm(flown, crs).xy)
        assert np.allclose(xy[0], home, atol=0.01)
        dense = shapely.segmentize(shapely.LineString(xy), 1.0)
        assert shapely.distance(shapely.points(shapely.get_coordinates(dense)), zones).min() >= margin - TOL
        assert shapely.LineString(xy).distance(zones) >= margin - TOL, leaf.agent
        for word in path.transit_legs:  # a fixed-wing's transit turns, on their true arcs
            assert shapely.distance(shapely.points(word.sample(DENSE_DEG)), zones).min() >= margin
        assert bool(path.transit_legs) == (agent.platform == "fixed-wing")
        if path.transit_legs:  # it joins the first lane along it: no kink at the entry
            end = path.transit_legs[-1].end()
            lane = path.waypoints[1] - path.waypoints[0]
            assert abs(np.angle(np.exp(1j * (end[2] - np.arctan2(lane[1], lane[0]))))) < 1e-6
            assert path.min_turn_radius_m >= agent.min_turn_radius_m * (1 - 1e-3)
        # the routed leg is longer than the straight line, and the flight time includes it
        straight = np.linalg.norm(path.waypoints[0] - home)
        assert path.transit_m > straight + 50.0
        assert path.transit_m == pytest.approx(shapely.LineString(path.transit).length)
        climb = leaf.params.altitude_m / agent.climb_rate_mps
        turns = path.turns * agent.turn_time_s if agent.can_hover else 0.0
        assert leaf.params.duration_s == pytest.approx(
            climb + (path.transit_m + path.length_m) / agent.cruise_speed_mps + turns, rel=1e-6
        )
        # and so does the way home, for the endurance check
        assert path.homing_m >= np.linalg.norm(path.waypoints[-1] - home) - 1e-6
        assert again.return_s == pytest.approx(path.homing_m / agent.cruise_speed_mps + climb, rel=1e-6)
        assert shapely.LineString(path.homing).distance(zones) >= margin - TOL


@pytest.mark.parametrize("radius", [0.0, 30.0])
def test_a_start_and_home_within_the_margin_leave_it_straight_and_then_keep_it(radius):
    part, zone, margin = shapely.box(0, 0, 600, 400), shapely.box(-300, 150, -250, 250), 40.0
    start, home = (-240.0, 200.0), (-310.0, 160.0)  # 10 m east of the zone; 10 m west of it, and south
    path = plan_coverage(
        part, 60.0, start_xy=start, home_xy=home, min_turn_radius=radius, no_fly=zone, keep_out_m=margin
    )
    assert np.allclose(path.transit[0], start) and np.allclose(path.transit[-1], path.waypoints[0])
    assert np.allclose(path.homing[0], path.waypoints[-1]) and np.allclose(path.homing[-1], home)
    for leg, inside in ((path.transit, path.transit[:2]), (path.homing[::-1], path.homing[::-1][:2])):
        # one straight hop to just outside the margin (grown a little so its chords keep it), the rest keeps it
        assert margin - 10.0 <= shapely.LineString(inside).length <= margin - 10.0 + 1.0
        assert shapely.LineString(leg[1:]).distance(zone) >= margin - TOL
    for word in path.transit_legs + path.homing_legs:
        assert shapely.distance(shapely.points(word.sample(DENSE_DEG)), zone).min() >= margin - TOL
    assert np.array_equal(path.flown, np.vstack([path.transit[1:-1], path.waypoints]))


def test_a_bids_transit_goes_round_the_zone_corners():
    from delegation.visibility import way_round_length

    zone = shapely.box(-10, -10, 10, 10)
    round_corners = 20 + 2 * np.hypot(10, 10)
    assert way_round_length((-20, 0), (20, 0), zone) == pytest.approx(round_corners, abs=0.01)  # a mm off each corner
    assert way_round_length((-20, 20), (20, 20), zone) == pytest.approx(40)  # in sight: straight
    assert way_round_length((-20, 10), (20, 10), zone) == pytest.approx(40)  # along its edge
    assert way_round_length((0, 0), (20, 0), zone) == pytest.approx(20)  # from inside: no way round, straight
    assert way_round_length((-20, 0), (20, 0), None) == pytest.approx(40)
