"""Delegation: profiles, Can-do's four checks, auctions, and Delegate on the Motala example."""

from __future__ import annotations

from datetime import UTC, datetime
from pathlib import Path

import pytest
import yaml

from delegation.broker import LocalBroker
from delegation.cando import can_do
from delegation.context import DelegationContext
from delegation.delegate import Delegator, rank
from delegation.messages import Bid, DelegateReply
from delegation.module import DelegationModule
from delegation.partition import PART_OVERLAP_M
from delegation.plan import plan_mission
from delegation.profiles import AgentProfile, Fleet
from services.inputs import read_model, read_tst
from tst.model import HoverNode, ScanMapSingleNode, node_from_dict

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "motala"
START = datetime(2026, 6, 12, 11, 0, tzinfo=UTC)  # 13:00 in Motala (CEST)
SMALL = {
    "type": "Polygon",
    "coordinates": [[[15.0, 58.53], [15.004, 58.53], [15.004, 58.532], [15.0, 58.532], [15.0, 58.53]]],
}


@pytest.fixture(scope="module")
def fleet() -> Fleet:
    return read_model(EXAMPLE / "fleet.yaml", Fleet)


@pytest.fixture(scope="module")
def radar_fleet() -> Fleet:
    return read_model(EXAMPLE / "fleet-radar.yaml", Fleet)


@pytest.fixture(scope="module")
def example_plan(fleet):
    return plan_mission(read_tst(EXAMPLE / "goal.json"), fleet)


def scan_leaf(**constraints) -> ScanMapSingleNode:
    return node_from_dict(
        {"kind": "scan-map-single", "params": {"region": SMALL}, "constraints": list(constraints.values())}
    )


# --- profiles ---


def test_a_fixed_wing_needs_a_turn_radius_and_cannot_hover(fleet):
    fw = fleet.get("fw0").model_dump()
    with pytest.raises(ValueError, match="min_turn_radius_m > 0"):
        AgentProfile.model_validate({**fw, "min_turn_radius_m": 0})
    with pytest.raises(ValueError, match="cannot hover"):
        AgentProfile.model_validate({**fw, "capabilities": ["hover"]})


def test_fleet_ids_are_unique(fleet):
    with pytest.raises(ValueError, match="repeated: rmax0"):
        Fleet.model_validate({"agents": [fleet.get("rmax0").model_dump()] * 2})


def test_bad_fleet_file_names_the_field(tmp_path):
    data = yaml.safe_load((EXAMPLE / "fleet.yaml").read_text())
    data["agents"][1]["cruise_speed_mps"] = -3
    path = tmp_path / "fleet.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ValueError, match=r"agents\.1\.cruise_speed_mps: Input should be greater than 0"):
        read_model(path, Fleet)


# --- Can-do: capabilities, constraints, window, endurance ---


def test_can_do_accepts_a_leaf_that_fits(fleet):
    result = can_do(fleet.get("rmax0"), scan_leaf(), DelegationContext(mission_start=START))
    assert result.ok and result.estimate.survey.sensor.type == "lidar"
    assert result.start_s == 0.0 and result.end_s == pytest.approx(result.estimate.duration_s)


def test_can_do_refuses_what_the_platform_cannot_execute(fleet):
    hover = HoverNode(params={"duration_s": 60})
    result = can_do(fleet.get("fw0"), hover, DelegationContext(mission_start=START))
    assert result.failed_check == "capability" and "cannot execute hover" in result.reason


def test_can_do_refuses_a_missing_sensor(fleet):
    leaf = scan_leaf(s={"type": "sensor", "any_of": ["radar"]})
    result = can_do(fleet.get("rmax0"), leaf, DelegationContext(mission_start=START))
    assert result.failed_check == "capability" and "carries no radar sensor" in result.reason


def test_can_do_refuses_an_altitude_outside_the_agent_limits(fleet):
    leaf = scan_leaf(a={"type": "altitude", "min_m": 200})
    result = can_do(fleet.get("rmax0"), leaf, DelegationContext(mission_start=START))
    assert result.failed_check == "constraints" and "outside the required altitude 200" in result.reason


def test_can_do_refuses_a_duration_beyond_the_window(fleet):
    leaf = scan_leaf(t={"type": "time-window", "not_after": "2026-06-12T11:00:30Z"})
    result = can_do(fleet.get("rmax0"), leaf, DelegationContext(mission_start=START))
    assert result.failed_check == "window" and "after the window closes at 30 s" in result.reason


def test_can_do_refuses_a_flight_beyond_endurance(fleet):
    short = fleet.get("rmax0").model_copy(update={"endurance_s": 120.0})
    result = can_do(short, scan_leaf(), DelegationContext(mission_start=START))
    assert result.failed_check == "endurance" and "less 20% reserve" in result.reason


def test_exact_can_do_plans_a_path_that_covers_the_leaf(fleet):
    result = can_do(fleet.get("fw0"), scan_leaf(), DelegationContext(mission_start=START), exact=True)
    assert result.ok
    assert result.estimate.path.coverage_fraction > 0.999
    assert result.estimate.path.min_turn_radius_m >= 30 * (1 - 1e-3)


# --- auctions ---


def bid(agent, cost, ok=True):
    from uuid import uuid4

    return Bid(auction_id=uuid4(), agent=agent, ok=ok, cost_s=cost if ok else None)


def test_lowest_cost_wins_and_ties_go_to_the_lower_id():
    ranked = rank([bid("b", 10.0), bid("a", 10.0), bid("c", 5.0), bid("d", None, ok=False)])
    assert [b.agent for b in ranked] == ["c", "a", "b"]


class RefusingModule(DelegationModule):
    """A real agent module that bids normally but declines every delegation (say, it just lost its link)."""

    def accept(self, request):
        return DelegateReply(agent=self.id, accepted=False, reasons=[f"{self.id} is busy"])


def test_a_refused_award_goes_to_the_next_bidder(fleet):
    cheap = RefusingModule(fleet.get("fw0"))  # its 140 m camera swath sweeps the small leaf fastest: it bids lowest
    broker = LocalBroker([cheap, DelegationModule(fleet.get("rmax0"))])
    delegator = Delegator(broker)
    out = delegator.delegate("operator", "gs", scan_leaf(), DelegationContext(mission_start=START))
    assert out.ok and out.node.agent == "rmax0"
    outcomes = [(e.delegatee, e.outcome) for e in delegator.events]
    assert outcomes == [("fw0", "awarded"), ("fw0", "refused"), ("rmax0", "awarded"), ("rmax0", "accepted")]


def test_with_no_agent_to_bid_for_a_region_the_reason_says_none_answered():
    goal = read_tst(EXAMPLE / "goal.json")
    out = Delegator(LocalBroker([])).delegate("operator", "gs", goal, DelegationContext(mission_start=START))
    assert not out.ok and out.reason.endswith(": no agent answered the call for proposals"), out.reason


def test_a_sequence_of_leaves_goes_to_one_agent(fleet):
    tree = node_from_dict(
        {
            "kind": "seq",
            "children": [
                {"kind": "take-off", "params": {"altitude_m": 30}},
                {"kind": "hover", "params": {"duration_s": 20}},
                {"kind": "land"},
            ],
        }
    )
    out = plan_mission(tree, fleet, START)
    assert out.ok
    assert {n.agent for _, n in out.plan.walk()} == {"rmax0"}  # the fixed-wing cannot hover


# --- Delegate on the example ---


def leaves(plan):
    return [n for _, n in plan.walk() if n.kind == "scan-map-single"]


def test_the_example_becomes_a_concurrent_scan_by_the_lidar_rotary_wing_and_camera_fixed_wing(example_plan):
    assert example_plan.ok, example_plan.reason
    root = example_plan.plan
    assert root.kind == "conc" and root.expanded_from == "goal → scan-map"
    assert [c.kind for c in root.children] == ["scan-map-single"] * 2
    by_agent = {leaf.agent: leaf.params for leaf in root.children}
    assert by_agent["rmax0"].sensor == "lidar" and by_agent["rmax0"].altitude_m == 48
    assert by_agent["fw0"].sensor == "camera" and by_agent["fw0"].altitude_m == 100


def test_the_example_plan_is_scheduled_within_the_deadline(example_plan):
    deadline = datetime(2026, 6, 12, 12, 0, tzinfo=UTC)
    assert example_plan.schedule.consistent
    for leaf in leaves(example_plan.plan):
        assert leaf.ts.earliest is not None and leaf.te.earliest <= deadline
        assert leaf.te.latest == deadline


def test_the_example_shares_follow_sweep_rates_and_cover_the_region(example_plan):
    rows = {row.agent: row for row in example_plan.agents}
    assert rows["fw0"].area_m2 > rows["rmax0"].area_m2  # the fixed-wing sweeps faster
    assert all(row.coverage_fraction > 0.999 for row in rows.values())
    assert example_plan.partitions[0].max_area_error < 0.01


def test_a_radar_multicopter_makes_it_a_three_way_split(radar_fleet):
    result = plan_mission(read_tst(EXAMPLE / "goal.json"), radar_fleet)
    assert result.ok, result.reason
    assert sorted(leaf.agent for leaf in leaves(result.plan)) == ["fw0", "radar0", "rmax0"]
    radar = next(leaf for leaf in leaves(result.plan) if leaf.agent == "radar0")
    assert radar.params.sensor == "radar" and radar.params.altitude_m == 10


def test_an_altitude_floor_keeps_the_low_flying_radar_out(radar_fleet):
    result = plan_mission(read_tst(EXAMPLE / "goal-above-40m.json"), radar_fleet)
    assert result.ok, result.reason
    assert sorted(leaf.agent for leaf in leaves(result.plan)) == ["fw0", "rmax0"]


def test_an_impossible_deadline_fails_with_the_reason(fleet):
    result = plan_mission(read_tst(EXAMPLE / "goal-impossible.json"), fleet)
    assert not result.ok
    assert "map-motala-in-5-minutes" in result.reason
    assert "after the window closes at 300 s" in result.reason


def test_an_impossible_altitude_fails_naming_the_constraint(fleet):
    goal = read_tst(EXAMPLE / "goal.json")
    goal = goal.model_copy(
        update={
            "constraints": [
                node_from_dict(
                    {"kind": "seq", "children": [{"kind": "land"}], "constraints": [{"type": "altitude", "min_m": 500}]}
                ).constraints[0]
            ]
        }
    )
    result = plan_mission(goal, fleet, START)
    assert not result.ok
    assert "no agent can scan map-motala" in result.reason
    assert "outside the required altitude 500" in result.reason


def test_a_sequence_that_cannot_fit_its_duration_fails_with_the_conflicting_constraints(fleet):
    # Each scan fits the 5-minute bound on its own (Can-do passes); both in sequence cannot.
    leaf = {"kind": "scan-map-single", "params": {"region": SMALL, "sensor": "lidar"}}
    tree = node_from_dict(
        {
            "kind": "seq",
            "name": "two-scans",
            "children": [leaf, leaf],
            "constraints": [{"type": "duration", "max_s": 300}],
        }
    )
    result = plan_mission(tree, fleet, START)
    assert not result.ok
    assert result.schedule is not None and not result.schedule.consistent
    reason = result.reason
    assert "two-scans must last at most 300 s" in reason
    assert reason.count("needs at least") == 2
    assert "ends before" in reason or "rmax0 flies" in reason  # the sequence, or the agent's own order
    assert "short by" in reason


def utm(geom, crs):
    from mapping.geo import geometry_lonlat2utm

    return geometry_lonlat2utm(geom, crs)


def clear_region(crs, margin=30.0):
    """The example region less the no-fly zone grown by the margin, as the test computes it."""
    goal = read_tst(EXAMPLE / "goal.json")
    zone = utm(goal.params.no_fly[0].to_shapely(), crs)
    return utm(goal.params.region.to_shapely(), crs).difference(zone.buffer(margin, quad_segs=64)), zone


def test_the_example_parts_tile_the_region_minus_the_no_fly_zone_and_its_margin(example_plan):
    import shapely

    crs = example_plan.crs
    clear, zone = clear_region(crs)
    free = utm(read_tst(EXAMPLE / "goal.json").params.region.to_shapely(), crs).difference(zone)
    parts = [utm(leaf.params.region.to_shapely(), crs) for leaf in leaves(example_plan.plan)]
    union = shapely.union_all(parts)
    assert union.symmetric_difference(clear).area < 1e-3 * clear.area
    assert example_plan.kept_out_m2 == pytest.approx(free.area - union.area, rel=1e-6)
    # The partition's tiles do not overlap; the leaves' parts are the tiles grown by part_overlap_m into each
    # other (issue 12), so they share a band about twice that wide along the tiles' common boundary.
    tiles = example_plan.partitions[0].parts
    assert tiles[0].intersection(tiles[1]).area < 1e-6 * free.area
    boundary = tiles[0].intersection(tiles[1]).length
    band = parts[0].intersection(parts[1]).area
    assert 1.5 * PART_OVERLAP_M * boundary < band < 2.5 * PART_OVERLAP_M * boundary


def test_every_point_of_the_example_region_is_within_half_a_swath_of_a_path(example_plan):
    import numpy as np
    import shapely

    from delegation.coverage import tightest_turn_radius

    crs = example_plan.crs
    free, _ = clear_region(crs)  # what the plan says it covers
    x0, y0, x1, y1 = free.bounds
    gx, gy = np.meshgrid(np.arange(x0, x1, 5.0), np.arange(y0, y1, 5.0))
    samples = shapely.points(gx.ravel(), gy.ravel())
    samples = samples[shapely.contains(free, samples)]
    slack = np.full(len(samples), np.inf)
    for leaf in leaves(example_plan.plan):
        path = utm(shapely.LineString([(w.lon, w.lat) for w in leaf.params.path]), crs)
        slack = np.minimum(slack, shapely.distance(samples, path) - leaf.params.swath_m / 2)
        if leaf.agent == "fw0":
            assert tightest_turn_radius(np.asarray(path.coords)) >= 30 * (1 - 1e-3)
    assert len(samples) > 40_000 and slack.max() <= 1e-6


def test_a_concurrency_of_leaves_is_auctioned_leaf_by_leaf_and_a_preset_agent_is_asked_directly(fleet):
    leaf = {"kind": "scan-map-single", "params": {"region": SMALL}}
    tree = node_from_dict({"kind": "conc", "children": [leaf, {**leaf, "agent": "fw0"}, leaf]})
    result = plan_mission(tree, fleet, START)
    assert result.ok, result.reason
    agents = [c.agent for c in result.plan.children]
    assert agents[1] == "fw0"
    outcomes = [e.outcome for e in result.events]
    assert outcomes.count("awarded") == 2  # one auction per free leaf, none for the preset one
    assert outcomes.count("accepted") == 3


def test_when_a_part_cannot_be_placed_delegation_expands_again_with_one_agent_fewer(fleet, radar_fleet, example_plan):
    from datetime import timedelta

    from tst.constraints import TimeWindowConstraint

    # A radar multicopter with a nearly flat battery, a helicopter whose battery holds its two-way share
    # but not that and the radar's share after it, and a deadline 5 s past the two-agent plan: nobody
    # can fly the radar's share in time, so the three-way expansion fails.
    endurance = {"radar0": 60.0, "rmax0": 1700.0}
    weak = Fleet(
        agents=[a.model_copy(update={"endurance_s": endurance.get(a.id, a.endurance_s)}) for a in radar_fleet.agents]
    )
    goal = read_tst(EXAMPLE / "goal.json")
    deadline = example_plan.mission_start + timedelta(seconds=example_plan.makespan_s + 5)
    window = TimeWindowConstraint(not_before=example_plan.mission_start, not_after=deadline)
    result = plan_mission(goal.model_copy(update={"constraints": [goal.constraints[0], window]}), weak)
    assert result.ok, result.reason
    expansions = [e.detail for e in result.events if e.outcome == "expanded"]
    assert expansions == [
        "into scan-map",
        "into C(scan-map-single × 3) for fw0, rmax0, radar0",
        "into C(scan-map-single × 2) for fw0, rmax0",
    ]
    assert sorted(leaf.agent for leaf in leaves(result.plan)) == ["fw0", "rmax0"]


def test_a_no_fly_zone_that_cuts_the_region_in_two_is_reported(fleet):
    goal = read_tst(EXAMPLE / "goal.json")
    wall = {
        "type": "Polygon",
        "coordinates": [[[15.010, 58.529], [15.011, 58.529], [15.011, 58.540], [15.010, 58.540], [15.010, 58.529]]],
    }
    params = goal.params.model_copy(
        update={"no_fly": [node_from_dict({"kind": "scan-map", "params": {"region": wall}}).params.region]}
    )
    result = plan_mission(goal.model_copy(update={"params": params}), fleet)
    assert not result.ok
    assert "cannot partition map-motala" in result.reason and "into 2 disconnected pieces" in result.reason


def test_clashing_altitude_and_sensor_constraints_are_named_before_any_agent_is_asked(fleet):
    tree = node_from_dict(
        {
            "kind": "seq",
            "name": "mission",
            "constraints": [{"type": "altitude", "min_m": 40}, {"type": "sensor", "any_of": ["lidar"]}],
            "children": [
                {
                    "kind": "scan-map-single",
                    "name": "low-scan",
                    "params": {"region": SMALL},
                    "constraints": [
                        {"type": "altitude", "max_m": 30},
                        {"type": "sensor", "any_of": ["camera", "radar"]},
                    ],
                }
            ],
        }
    )
    result = plan_mission(tree, fleet, START)
    assert not result.ok and result.events == []
    assert "mission requires at least 40 m and low-scan at most 30 m" in result.reason
    assert "mission requires lidar and low-scan camera or radar" in result.reason
