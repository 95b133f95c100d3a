"""Can-do(agent, node, context): may this agent take on this node, here and now?

Four checks, in the order the delegation framework makes them:

1. capabilities: the agent executes this kind, and carries a fitting sensor;
2. constraints: the inherited altitude and sensor constraints can be met;
3. window: its estimated duration fits the node's time window, after what
   the agent has already committed to;
4. endurance: the flight, with the way home and the reserve, fits the battery.

The answer carries the estimate, so a bid and an acceptance are the same
computation: quick for bids, with the real coverage path for acceptance.
A scan keeps the agent's keep-out margin from the no-fly zones (its own, or
the goal's if wider: `delegation.keep_out`), and a part that reaches into
that margin is cut clear of it first. So do the transit from where the agent
is and the way home: their times are those of the legs routed round the
zones and their margin (`delegation.coverage`; a quick bid routes them
straight round the corners, `delegation.visibility.way_round_length`).
The agent measures in its own planning frame, made from the lon/lat node it
is sent: its part's UTM zone, or its start's for point tasks.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pyproj
import shapely
import shapely.ops

from delegation.context import DelegationContext
from delegation.coverage import CoverageConfig, CoverageError, CoveragePath, plan_coverage
from delegation.estimate import SurveyChoice, choose_survey, quick_sweep_length
from delegation.keep_out import KeepOutError, clear_of_keep_out, effective_keep_out, keep_out_zone
from delegation.messages import Check
from delegation.planning_frame import PlanningFrame
from delegation.profiles import AgentProfile, LonLat
from delegation.visibility import way_round_length
from mapping.geo import utm2lonlat
from tst.model import Node


@dataclass(frozen=True)
class LeafEstimate:
    """One leaf as this agent would fly it. Times in seconds, positions in the mission's UTM zone."""

    duration_s: float  # TE − TS
    return_s: float  # home from where it ends, and down
    end_xy: tuple[float, float]
    survey: SurveyChoice | None = None
    path: CoveragePath | None = None
    sweep_rate_m2ps: float | None = None
    keep_out_m: float = 0.0  # the margin from no-fly zones this scan keeps
    region: shapely.Geometry | None = None  # the part less the margin, when the agent had to cut it
    kept_out_m2: float = 0.0  # what that cut took


@dataclass(frozen=True)
class CanDo:
    ok: bool
    failed_check: Check | None = None
    reasons: tuple[str, ...] = ()
    estimate: LeafEstimate | None = None
    start_s: float = 0.0
    end_s: float = 0.0
    airborne_s: float = 0.0  # flight time used by the end of this node, against endurance
    crs: pyproj.CRS | None = field(default=None, compare=False)

    @property
    def reason(self) -> str:
        return "; ".join(self.reasons)


def can_do(
    agent: AgentProfile,
    node: Node,
    context: DelegationContext,
    *,
    exact: bool = False,
    coverage: CoverageConfig | None = None,
) -> CanDo:
    """Can-do for an elementary node. `exact` plans the real coverage path instead of estimating it."""
    ctx = context.below(node)
    if node.kind not in agent.kinds:
        how = "it must be expanded by delegation first" if node.is_expandable else "not in its capabilities"
        return CanDo(False, "capability", (f"{agent.id} cannot execute {node.kind}: {how}",))
    if node.kind == "hover" and not agent.can_hover:
        return CanDo(False, "capability", (f"{agent.id} is a {agent.platform} and cannot hover",))

    frame = _frame(agent, node)
    committed = ctx.committed(agent.id)
    here = frame.xy(committed.position or agent.start)
    first_leaf = committed.leaves == 0

    estimate = _estimate(agent, node, ctx, frame, here, first_leaf, exact, coverage or CoverageConfig())
    if isinstance(estimate, tuple):  # (check, reason)
        return CanDo(False, estimate[0], (estimate[1],), crs=frame.crs)

    lo, hi = ctx.window_s()
    start = max(lo, committed.busy_s)
    end = start + estimate.duration_s
    base = dict(estimate=estimate, start_s=start, end_s=end, crs=frame.crs)
    if end > hi:
        return CanDo(
            False,
            "window",
            (
                f"{agent.id} would end {node.kind} at {end:.0f} s, after the window closes at {hi:.0f} s "
                f"(start {start:.0f} s + {estimate.duration_s:.0f} s)",
            ),
            **base,
        )
    if estimate.duration_s > ctx.max_duration_s():
        return CanDo(
            False,
            "window",
            (
                f"{agent.id} needs {estimate.duration_s:.0f} s for {node.kind}, over the {ctx.max_duration_s():.0f} s allowed",
            ),
            **base,
        )

    airborne = committed.airborne_s + estimate.duration_s
    usable = agent.endurance_s * (1.0 - agent.reserve_fraction)
    if airborne + estimate.return_s > usable:
        return CanDo(
            False,
            "endurance",
            (
                f"{agent.id} would need {airborne + estimate.return_s:.0f} s of flight with the way home, "
                f"more than its {usable:.0f} s ({agent.endurance_s:.0f} s less {agent.reserve_fraction:.0%} reserve)",
            ),
            **base,
        )
    return CanDo(True, airborne_s=airborne, **base)


def _estimate(agent, node, ctx, frame, here, first_leaf, exact, coverage) -> LeafEstimate | tuple[Check, str]:
    """The leaf's duration as this agent would fly it, or the failed check and why."""
    alt_lo, alt_hi = ctx.altitude_interval()
    alt_lo, alt_hi = max(alt_lo, agent.min_altitude_m), min(alt_hi, agent.max_altitude_m)
    climb = agent.climb_rate_mps
    cruise_alt = agent.survey_altitude_m or min(max(30.0, alt_lo), alt_hi)
    home = frame.xy(agent.start)
    p = node.params

    def altitude_ok(alt: float, what: str) -> tuple[Check, str] | None:
        if not alt_lo <= alt <= alt_hi:
            return "constraints", f"{what} {alt:g} m is outside {agent.id}'s allowed altitude {alt_lo:g}–{alt_hi:g} m"
        return None

    def flight(to_xy, speed=None) -> float:
        return float(np.hypot(to_xy[0] - here[0], to_xy[1] - here[1])) / (speed or agent.cruise_speed_mps)

    def homing(from_xy, alt) -> float:
        return float(np.hypot(from_xy[0] - home[0], from_xy[1] - home[1])) / agent.cruise_speed_mps + alt / climb

    kind = node.kind
    if kind == "take-off":
        if bad := altitude_ok(p.altitude_m, "take-off altitude"):
            return bad
        return LeafEstimate(p.altitude_m / climb, p.altitude_m / climb, here)
    if kind == "land":
        target = frame.xy(p.position) if p.position else here
        return LeafEstimate(flight(target) + cruise_alt / climb, 0.0, target)
    if kind == "hover":
        return LeafEstimate(p.duration_s, homing(here, cruise_alt), here)
    if kind in ("fly-to", "fly-waypoints"):
        points = [p.position] if kind == "fly-to" else p.waypoints
        for i, wp in enumerate(points):
            if bad := altitude_ok(wp.alt, f"waypoint {i} altitude"):
                return bad
        xy = np.array([frame.xy(wp) for wp in points])
        legs = np.linalg.norm(np.diff(np.vstack([here, xy]), axis=0), axis=1).sum()
        return LeafEstimate(
            float(legs) / (p.speed_mps or agent.cruise_speed_mps), homing(xy[-1], points[-1].alt), tuple(xy[-1])
        )
    if kind == "scan-map-single":
        return _estimate_scan(agent, node, ctx, frame, here, home, first_leaf, exact, coverage, (alt_lo, alt_hi))
    return "capability", f"{agent.id} has no estimate for {kind}"


def _estimate_scan(agent, node, ctx, frame, here, home, first_leaf, exact, coverage, altitude):
    p = node.params
    allowed = ctx.allowed_sensors()
    if p.sensor is not None:
        allowed = {p.sensor} if allowed is None else allowed & {p.sensor}
    survey = choose_survey(agent, allowed, altitude, p.overlap)
    if isinstance(survey, tuple):
        return survey
    part, no_fly = frame.region, frame.no_fly
    margin = effective_keep_out(agent.keep_out, p.keep_out_m)
    zone = keep_out_zone(no_fly, margin)
    try:
        cut, kept_out = _clear_part(part, no_fly, zone, margin, node.label)
    except KeepOutError as exc:
        return "capability", f"{agent.id} cannot keep clear of the no-fly zones: {exc}"
    part = cut if cut is not None else part
    turn_radius = agent.min_turn_radius_m if not agent.can_hover else 0.0
    speed = agent.cruise_speed_mps
    path: CoveragePath | None = None
    if exact:
        try:
            path = plan_coverage(
                part,
                survey.swath_m,
                start_xy=here,
                home_xy=home,
                min_turn_radius=turn_radius,
                no_fly=no_fly,
                keep_out_m=margin,
                config=coverage.model_copy(update={"overlap": p.overlap}),
            )
        except CoverageError as exc:
            return "capability", f"{agent.id} cannot plan a coverage path: {exc}"
        length, turns = path.length_m, path.turns
        end = tuple(path.waypoints[-1])
        transit_m, homing_m = path.transit_m, path.homing_m  # routed round the zones and their margin
    else:
        length, lanes = quick_sweep_length(part, survey.spacing_m, turn_radius)
        turns = lanes - 1
        nearest = shapely.ops.nearest_points(part, shapely.Point(here))[0]
        end = (nearest.x, nearest.y)
        transit_m, homing_m = way_round_length(here, end, zone), way_round_length(end, home, zone)
    climb = survey.altitude_m / agent.climb_rate_mps if first_leaf else 0.0
    hover_turns = turns * agent.turn_time_s if agent.can_hover else 0.0
    duration = climb + transit_m / speed + length / speed + hover_turns
    back = homing_m / speed + survey.altitude_m / agent.climb_rate_mps
    return LeafEstimate(duration, back, end, survey, path, survey.spacing_m * speed, margin, cut, kept_out)


_CLEAR_TOL = 1e-6  # overlap with the margin, relative to the part, below which a part counts as clear


def _clear_part(part, no_fly, zone, margin: float, label: str):
    """The part cut clear of the keep-out margin and the area cut, or (None, 0) when it is clear already.

    Parts the delegator made are clear (it cut the region with the team's widest margin);
    a leaf written by hand may not be. Cut in pieces, the agent flies the largest: a leaf
    is one polygon, and the ground left out is counted with the margin's.
    """
    if no_fly is None or part.intersection(zone).area <= _CLEAR_TOL * part.area:
        return None, 0.0
    clear, lost = clear_of_keep_out(part, no_fly, margin, label, largest=True)
    return clear, lost.area


def _frame(agent: AgentProfile, node: Node) -> PlanningFrame:
    """The agent's own frame for the node: its area's (a scan's part, as sent), or its start's for point tasks."""
    region = getattr(node.params, "region", None)
    if region is not None:
        return PlanningFrame.for_scan(region, getattr(node.params, "no_fly", ()))
    return PlanningFrame.around(shapely.Point(agent.start.lon, agent.start.lat))


def lonlat_of(xy, crs) -> LonLat:
    lon, lat = utm2lonlat(xy[0], xy[1], crs)
    return LonLat(lon=float(lon), lat=float(lat))
