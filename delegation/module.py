"""An agent's delegation module: it bids on calls for proposals and accepts or refuses delegations.

Each agent answers from its own profile, as in the delegation framework where
every platform runs its own module (the collaborative reconstruction paper,
Fig. 3). A bid is a quick Can-do with an estimated completion time; an
acceptance plans the real coverage path and checks Can-do again on it.
"""

from __future__ import annotations

from uuid import UUID

from delegation.cando import CanDo, can_do, lonlat_of
from delegation.context import Commitment, DelegationContext
from delegation.coverage import CoverageConfig
from delegation.messages import Bid, CallForProposals, DelegateReply, DelegateRequest
from delegation.profiles import AgentProfile
from mapping.geo import geometry_utm2lonlat, utm2lonlat
from mapping.timing import Stopwatch
from tst.geojson import GeoPolygon
from tst.model import Node, Waypoint


class DelegationModule:
    def __init__(
        self, profile: AgentProfile, coverage: CoverageConfig | None = None, stopwatch: Stopwatch | None = None
    ):
        self.profile = profile
        self.coverage = coverage or CoverageConfig()
        self.stopwatch = stopwatch or Stopwatch()

    @property
    def id(self) -> str:
        return self.profile.id

    def bid(self, cfp: CallForProposals) -> Bid:
        """Answer a call for proposals with this agent's estimated completion time, or why it can't."""
        with self.stopwatch.stage("coverage"):
            result, _, _ = self._check_subtree(cfp.node, cfp.context, exact=False)
        estimate = result.estimate
        position = cfp.context.committed(self.id).position or self.profile.start
        return Bid(
            auction_id=cfp.auction_id,
            agent=self.id,
            ok=result.ok,
            cost_s=result.end_s if result.ok else None,
            duration_s=(result.end_s - result.start_s) if estimate else None,
            failed_check=result.failed_check,
            reasons=list(result.reasons),
            sweep_rate_m2ps=estimate.sweep_rate_m2ps if estimate else None,
            position=position,
            keep_out_m=estimate.keep_out_m if estimate and estimate.survey else None,
        )

    def accept(self, request: DelegateRequest) -> DelegateReply:
        """Delegate(A1, self, Task, Context): plan the task for real and take it if Can-do still holds."""
        with self.stopwatch.stage("coverage"):
            result, node, durations = self._check_subtree(request.node, request.context, exact=True)
        if not result.ok:
            return DelegateReply(
                agent=self.id, accepted=False, failed_check=result.failed_check, reasons=list(result.reasons)
            )
        end_position = lonlat_of(result.estimate.end_xy, result.crs) if result.estimate else None
        return DelegateReply(
            agent=self.id,
            accepted=True,
            node=node,
            duration_s=result.end_s - result.start_s,
            leaf_durations=durations,
            end_s=result.end_s,
            end_position=end_position,
            airborne_s=result.airborne_s,
        )

    # --- one leaf, or a subtree of leaves flown one after the other ---

    def _check_subtree(
        self, node: Node, context: DelegationContext, exact: bool
    ) -> tuple[CanDo, Node, dict[UUID, float]]:
        """Can-do over a leaf, or over a subtree's leaves flown in order; with each leaf's duration."""
        if node.is_elementary:
            result = can_do(self.profile, node, context, exact=exact, coverage=self.coverage)
            if not result.ok:
                return result, node, {}
            return result, self._fill(node, result), {node.id: result.end_s - result.start_s}
        if node.is_expandable:
            reason = f"{self.id} does not expand {node.kind} nodes; the delegator does"
            return CanDo(False, "capability", (reason,)), node, {}
        ctx = context.below(node)
        first: CanDo | None = None
        last: CanDo | None = None
        children, durations = [], {}
        for child in node.children:
            result, filled, child_durations = self._check_subtree(child, ctx, exact)
            if not result.ok:
                return result, node, {}
            first = first or result
            last = result
            children.append(filled)
            durations.update(child_durations)
            ctx = ctx.with_commitment(self.id, self._commitment_after(ctx, result))
        span = CanDo(
            True,
            start_s=first.start_s,
            end_s=last.end_s,
            airborne_s=last.airborne_s,
            estimate=last.estimate,
            crs=last.crs,
        )
        return span, node.model_copy(update={"agent": self.id, "children": children}), durations

    def _commitment_after(self, ctx: DelegationContext, result: CanDo) -> Commitment:
        before = ctx.committed(self.id)
        position = lonlat_of(result.estimate.end_xy, result.crs) if result.estimate else before.position
        return Commitment(
            busy_s=result.end_s, position=position, airborne_s=result.airborne_s, leaves=before.leaves + 1
        )

    def _fill(self, node: Node, result: CanDo) -> Node:
        """The node as this agent will fly it: its id, and for scans the sensor, altitude, path and way home."""
        update: dict = {"agent": self.id}
        est = result.estimate
        if node.kind == "scan-map-single" and est is not None and est.survey is not None:
            params = {
                "sensor": est.survey.sensor.type,
                "altitude_m": est.survey.altitude_m,
                "speed_mps": self.profile.cruise_speed_mps,
                "swath_m": est.survey.swath_m,
                "duration_s": est.duration_s,
                "keep_out_m": est.keep_out_m,
            }
            if est.region is not None:  # cut clear of the margin: the leaf says what it covers
                params["region"] = GeoPolygon.from_shapely(geometry_utm2lonlat(est.region, result.crs))
                params["kept_out_m2"] = (node.params.kept_out_m2 or 0.0) + est.kept_out_m2
            if est.path is not None:
                flown = est.path.flown  # the transit's bends round the zones, then the coverage path
                lon, lat = utm2lonlat(flown[:, 0], flown[:, 1], result.crs)
                alt = est.survey.altitude_m
                params["path"] = [Waypoint(lon=float(a), lat=float(b), alt=alt) for a, b in zip(lon, lat)]
                params["path_length_m"] = est.path.length_m
                # the way home's bends (not its ends: the path's last waypoint, and home, where RTL lands)
                bends = est.path.homing[1:-1]
                lon, lat = utm2lonlat(bends[:, 0], bends[:, 1], result.crs)
                params["homing"] = [Waypoint(lon=float(a), lat=float(b), alt=alt) for a, b in zip(lon, lat)]
            update["params"] = node.params.model_copy(update=params)
        return node.model_copy(update=update)
