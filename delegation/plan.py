"""Offline planning: goal TST + fleet → the expanded, allocated and scheduled plan TST.

`plan_mission` stands the fleet's delegation modules up behind an in-process
broker, lets the operator delegate the goal to the delegator, checks the whole
plan's temporal network, and returns the plan with its quality figures:
areas, path lengths, durations, costs, coverage, partition balance, and the
keep-out margin each agent kept from the no-fly zones with the ground it took.
The figures are measured in the planning frame the delegator made when it
expanded the scan, and the result carries that frame and each part's metric
geometry for the plan's files.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import UTC, datetime
from uuid import UUID

import pyproj
import shapely
from pydantic import BaseModel, ConfigDict

from delegation.broker import LocalBroker
from delegation.context import DelegationContext
from delegation.coverage import CoverageConfig
from delegation.delegate import DelegationEvent, Delegator
from delegation.intervals import interval_conflicts
from delegation.module import DelegationModule
from delegation.partition import PartitionConfig, PartitionResult
from delegation.planning_frame import PlanningFrame
from delegation.profiles import Fleet
from delegation.schedule import plan_network, with_windows
from delegation.stn import STNResult
from mapping.geo import lonlat2utm
from mapping.timing import Stopwatch
from tst.constraints import TimeWindowConstraint
from tst.model import Node


class PlanConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    operator: str = "operator"
    delegator: str = "gs"
    partition: PartitionConfig = PartitionConfig()
    coverage: CoverageConfig = CoverageConfig()


@dataclass(frozen=True)
class AgentRow:
    """One agent's share of the plan."""

    agent: str
    platform: str
    leaves: int
    sensor: str
    altitude_m: float
    area_m2: float
    path_length_m: float
    duration_s: float  # flight time of its leaves
    cost_s: float  # completion time after mission start: what it bid
    coverage_fraction: float
    keep_out_m: float = 0.0  # the margin its paths keep from the no-fly zones
    kept_out_m2: float = 0.0  # ground beside its parts lost to the margin


@dataclass
class PlanResult:
    ok: bool
    plan: Node
    mission_start: datetime
    reason: str = ""
    frame: PlanningFrame | None = None  # what the figures below are measured in; set when the plan holds
    parts: dict[UUID, shapely.Geometry] = field(default_factory=dict)  # each scan leaf's part, in the frame
    agents: list[AgentRow] = field(default_factory=list)
    partitions: list[PartitionResult] = field(default_factory=list)
    schedule: STNResult | None = None
    events: list[DelegationEvent] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def crs(self) -> pyproj.CRS | None:
        """The planning frame's UTM CRS."""
        return self.frame.crs if self.frame else None

    @property
    def makespan_s(self) -> float:
        return max((a.cost_s for a in self.agents), default=0.0)

    @property
    def kept_out_m2(self) -> float:
        """Ground of the region (outside the no-fly zones) that the keep-out margins leave unplanned."""
        return sum(a.kept_out_m2 for a in self.agents)


def plan_mission(
    goal: Node, fleet: Fleet, mission_start: datetime | None = None, config: PlanConfig | None = None
) -> PlanResult:
    """Check the goal's altitude and sensor constraints, Delegate(operator, delegator, goal, context),
    then check the resulting plan's temporal network."""
    config = config or PlanConfig()
    start = mission_start or default_mission_start(goal)
    if conflicts := interval_conflicts(goal):
        return PlanResult(False, goal, start, "; ".join(conflicts))
    stopwatch = Stopwatch()
    modules = [DelegationModule(a, config.coverage, stopwatch) for a in fleet.agents]
    delegator = Delegator(LocalBroker(modules), config.delegator, config.partition, stopwatch)

    outcome = delegator.delegate(config.operator, config.delegator, goal, DelegationContext(mission_start=start))
    result = PlanResult(
        outcome.ok, outcome.node, start, outcome.reason, events=delegator.events, partitions=outcome.partitions
    )
    if outcome.ok:
        with stopwatch.stage("schedule"):
            stn = plan_network(outcome.node, start, outcome.durations, outcome.sequences.items()).check()
        result.schedule = stn
        if not stn.consistent:
            result.ok, result.reason = False, stn.conflict.explain()
        else:
            result.plan = with_windows(outcome.node, stn, start)
            leaves = [n for _, n in result.plan.walk() if n.kind == "scan-map-single" and n.agent]
            result.frame = outcome.frame or _frame_without_scan(leaves, fleet)
            result.parts = {leaf.id: result.frame.to_metric(leaf.params.region.to_shapely()) for leaf in leaves}
            result.agents = _agent_rows(leaves, result.parts, result.frame, fleet, outcome)
    result.timings = stopwatch.as_dict()
    return result


def default_mission_start(goal: Node) -> datetime:
    """The goal's earliest `not_before`, else now (UTC)."""
    starts = [c.not_before for c in goal.constraints if isinstance(c, TimeWindowConstraint) and c.not_before]
    return min(starts) if starts else datetime.now(UTC).replace(microsecond=0)


def _frame_without_scan(leaves: list[Node], fleet: Fleet) -> PlanningFrame:
    """The zone of the hand-written scan leaves, else of the agents' starts: a plan no scan-map was expanded in."""
    regions = [leaf.params.region.to_shapely() for leaf in leaves] or [
        shapely.Point(a.start.lon, a.start.lat) for a in fleet.agents
    ]
    return PlanningFrame.around(shapely.union_all(regions))


def _agent_rows(
    leaves: list[Node], parts: dict[UUID, shapely.Geometry], frame: PlanningFrame, fleet: Fleet, outcome
) -> list[AgentRow]:
    rows = []
    for agent in fleet.agents:
        mine = [leaf for leaf in leaves if leaf.agent == agent.id]
        if not mine:
            continue
        area = sum(parts[leaf.id].area for leaf in mine)
        covered = sum(_covered_area(leaf, parts[leaf.id], frame) for leaf in mine)
        committed = outcome.context.committed(agent.id)
        rows.append(
            AgentRow(
                agent=agent.id,
                platform=agent.platform,
                leaves=len(mine),
                sensor=mine[0].params.sensor or "",
                altitude_m=mine[0].params.altitude_m or 0.0,
                area_m2=area,
                path_length_m=sum(leaf.params.path_length_m or 0.0 for leaf in mine),
                duration_s=sum(outcome.durations.get(leaf.id, 0.0) for leaf in mine),
                cost_s=committed.busy_s,
                coverage_fraction=covered / area if area else 0.0,
                keep_out_m=max(leaf.params.keep_out_m or 0.0 for leaf in mine),
                kept_out_m2=sum(leaf.params.kept_out_m2 or 0.0 for leaf in mine),
            )
        )
    return rows


def _covered_area(leaf: Node, part: shapely.Geometry, frame: PlanningFrame) -> float:
    """Area of the part within half a swath of the planned path, measured independently of the planner."""
    path = leaf.params.path
    if len(path) < 2 or not leaf.params.swath_m:
        return 0.0
    x, y = lonlat2utm([w.lon for w in path], [w.lat for w in path], frame.crs)
    footprint = shapely.LineString(list(zip(x, y))).buffer(leaf.params.swath_m / 2.0)
    return part.intersection(footprint).area
