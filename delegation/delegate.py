"""Delegate(A1, A2, Task, Context), the recursive delegation of the collaborative reconstruction paper (§3.1).

A1 asks A2 to take on a task under a context of constraints:

- if A2 is a flying agent, it accepts an elementary task (or a subtree of
  them) when Can-do holds for it, and refuses it with the reason otherwise;
- if A2 is the delegator itself, it keeps the task and works it out:
  an expandable node (`goal`, `scan-map`) is expanded from templates and the
  expansion delegated in turn; a control node has its children delegated one
  after another; an elementary node goes to auction, and the winner is asked.

`scan-map` expands into C(scan-map-single × n): the capable agents are
found by a call for proposals, the free region (less the no-fly zones and the
team's widest keep-out margin, `delegation.keep_out`) is partitioned among them in
proportion to their sweep rates, and the parts are allocated by sequential
single-item auctions, each bid being the bidder's completion time after what
it already won. On failure delegation tries alternatives: the next bidder of
an auction, and for scan-map another expansion with one agent fewer.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from uuid import UUID

import numpy as np
import shapely

from delegation.broker import Broker
from delegation.context import Commitment, DelegationContext
from delegation.keep_out import DEFAULT_KEEP_OUT_M, KeepOutError, clear_of_keep_out, effective_keep_out, margin_shares
from delegation.messages import Bid, CallForProposals, DelegateRequest
from delegation.partition import (
    PartitionConfig,
    PartitionError,
    PartitionResult,
    overlapping_parts,
    partition_region,
)
from delegation.planning_frame import PlanningFrame
from delegation.schedule import plan_network
from mapping.timing import Stopwatch
from tst.constraints import TemporalConstraint
from tst.geojson import GeoPolygon
from tst.model import Node, ScanMapNode, ScanMapSingleNode, ScanMapSingleParams
from tst.templates import concurrent_scan, goal_expansions


@dataclass(frozen=True)
class DelegationEvent:
    """One step of the delegation, for the log a plan carries."""

    delegator: str
    delegatee: str
    node: str
    outcome: str  # expanded | awarded | accepted | refused | failed
    detail: str = ""


@dataclass
class Outcome:
    """The result of delegating one node: the (expanded, allocated) subtree, or why it failed."""

    ok: bool
    node: Node
    context: DelegationContext
    reason: str = ""
    durations: dict[UUID, float] = field(default_factory=dict)
    sequences: dict[str, list[Node]] = field(default_factory=dict)  # agent -> leaves in accepted order
    partitions: list[PartitionResult] = field(default_factory=list)
    frame: PlanningFrame | None = None  # the first scan-map's, made when it was expanded


class Delegator:
    """The delegation module that expands tasks and runs auctions (the ground station's, typically)."""

    def __init__(
        self,
        broker: Broker,
        me: str = "gs",
        partition: PartitionConfig | None = None,
        stopwatch: Stopwatch | None = None,
    ):
        self.broker = broker
        self.me = me
        self.partition_config = partition or PartitionConfig()
        self.stopwatch = stopwatch or Stopwatch()
        self.events: list[DelegationEvent] = []

    def delegate(
        self, a1: str, a2: str, node: Node, context: DelegationContext, invited: list[str] | None = None
    ) -> Outcome:
        """Delegate(A1, A2, node, context)."""
        if a2 != self.me:
            return self._ask(a1, a2, node, context)
        if node.is_expandable:
            return self._expand(a1, node, context, invited)
        if node.agent is not None and (node.is_elementary or _one_agents_job(node)):
            return self._ask(self.me, node.agent, node, context)  # the operator already chose
        if node.is_elementary or _one_agents_job(node):
            return self._auction(node, context, invited)
        return self._delegate_children(node, context, invited)

    # --- A2 is an agent: it accepts or refuses ---

    def _ask(self, a1: str, a2: str, node: Node, context: DelegationContext) -> Outcome:
        reply = self.broker.delegate(DelegateRequest(delegator=a1, delegatee=a2, node=node, context=context))
        if not reply.accepted:
            reason = "; ".join(reply.reasons) or "refused"
            self._log(a1, a2, node, "refused", reason)
            return Outcome(False, node, context, reason)
        self._log(a1, a2, node, "accepted", f"{reply.duration_s:.0f} s, done at {reply.end_s:.0f} s")
        before = context.committed(a2)
        after = Commitment(
            busy_s=reply.end_s, position=reply.end_position, airborne_s=reply.airborne_s, leaves=before.leaves + 1
        )
        taken = reply.node
        order = list(reply.leaf_durations)  # the agent flies its leaves one after another, in this order
        flown = sorted((n for _, n in taken.walk() if n.id in reply.leaf_durations), key=lambda n: order.index(n.id))
        return Outcome(
            True, taken, context.with_commitment(a2, after), durations=dict(reply.leaf_durations), sequences={a2: flown}
        )

    # --- A2 is the delegator: expand, auction, or recurse ---

    def _auction(self, node: Node, context: DelegationContext, invited: list[str] | None) -> Outcome:
        with self.stopwatch.stage("auction"):
            bids = self.broker.call_for_proposals(CallForProposals(node=node, context=context, invited=invited))
        ranked = rank(bids)
        if not ranked:
            reason = _no_bidder(node, bids)
            self._log(self.me, "*", node, "failed", reason)
            return Outcome(False, node, context, reason)
        refusals = []
        for bid in ranked:
            self._log(self.me, bid.agent, node, "awarded", f"bid {bid.cost_s:.0f} s")
            outcome = self.delegate(self.me, bid.agent, node, context)
            if outcome.ok:
                return outcome
            refusals.append(f"{bid.agent}: {outcome.reason}")
        return Outcome(False, node, context, f"every bidder for {node.label} refused it: " + "; ".join(refusals))

    def _delegate_children(self, node: Node, context: DelegationContext, invited: list[str] | None) -> Outcome:
        ctx = context.below(node)
        merged = Outcome(True, node, context)
        children = []
        for child in node.children:
            out = self.delegate(self.me, self.me, child, ctx, invited)
            if not out.ok:
                return Outcome(False, node, context, out.reason)
            children.append(out.node)
            ctx = out.context
            _merge(merged, out)
        merged.node = node.model_copy(update={"children": children})
        merged.context = _strip(ctx, context)
        return merged

    def _expand(self, a1: str, node: Node, context: DelegationContext, invited: list[str] | None) -> Outcome:
        if node.kind == "goal":
            reasons = []
            for expansion in goal_expansions(node):
                self._log(a1, self.me, node, "expanded", f"into {expansion.kind}")
                out = self.delegate(self.me, self.me, expansion, context, invited)
                if out.ok:
                    return out
                reasons.append(out.reason)
            return Outcome(False, node, context, " / ".join(reasons))
        return self._expand_scan_map(node, context, invited)

    def _expand_scan_map(self, node: ScanMapNode, context: DelegationContext, invited: list[str] | None) -> Outcome:
        """scan-map → C(scan-map-single × n), trying fewer agents when n cannot make it."""
        with self.stopwatch.stage("expansion"):
            frame = PlanningFrame.for_scan(node.params.region, node.params.no_fly)
            prototype = ScanMapSingleNode(
                params=ScanMapSingleParams(
                    region=node.params.region,
                    no_fly=node.params.no_fly,
                    overlap=node.params.overlap,
                    keep_out_m=node.params.keep_out_m,
                )
            )
        with self.stopwatch.stage("auction"):
            bids = self.broker.call_for_proposals(
                CallForProposals(node=prototype, context=context.below(node), invited=invited)
            )
        capable = sorted(
            (b for b in bids if b.ok or b.failed_check in ("window", "endurance")),
            key=lambda b: (-(b.sweep_rate_m2ps or 0.0), b.agent),
        )
        if not capable:
            why = (
                "; ".join(f"{b.agent}: {'; '.join(b.reasons)}" for b in bids)
                or "no agent answered the call for proposals"
            )
            reason = f"no agent can scan {node.label}: {why}"
            self._log(self.me, "*", node, "failed", reason)
            return Outcome(False, node, context, reason)

        reasons = []
        for n in range(len(capable), 0, -1):
            team = capable[:n]  # drop the slowest sweeper first
            margin = _team_keep_out(team, node)
            try:
                with self.stopwatch.stage("partitioning"):
                    free, lost = clear_of_keep_out(frame.region, frame.no_fly, margin, node.label)
                    partition = self._partition(free, team, frame)
            except (KeepOutError, PartitionError) as exc:
                return Outcome(False, node, context, f"cannot partition {node.label}: {exc}")
            with self.stopwatch.stage("expansion"):
                # The agents scan the parts grown into their neighbours, for registration's overlap band.
                # (a partitioner of its own, as benchmarks/plan_scale.py's strips, may leave them to us)
                overlap_m = self.partition_config.part_overlap_m
                scan_parts = partition.scan_parts or overlapping_parts(partition.parts, free, overlap_m)
                parts = [GeoPolygon.from_shapely(frame.to_lonlat(p)) for p in scan_parts]
                kept_out = margin_shares(partition.parts, lost, margin)
                order = np.argsort(-partition.areas, kind="stable")  # auction the big parts first
                expansion = concurrent_scan(node, [parts[i] for i in order], [float(kept_out[i]) for i in order])
            self._log(
                self.me,
                self.me,
                node,
                "expanded",
                f"into C(scan-map-single × {n}) for {', '.join(b.agent for b in team)}",
            )
            out = self._delegate_children(expansion, context, [b.agent for b in team])
            if out.ok:
                conflict = self._temporal_conflict(out, context)
                if conflict is None:
                    out.partitions.append(partition)
                    out.frame = frame
                    return out
                out = Outcome(False, expansion, context, conflict)
            reasons.append(f"with {n} agent{'s' * (n > 1)} ({', '.join(b.agent for b in team)}): {out.reason}")
        return Outcome(False, node, context, f"{node.label} cannot be done: " + " | ".join(reasons))

    def _partition(self, free: shapely.Geometry, team: list[Bid], frame: PlanningFrame) -> PartitionResult:
        starts = np.array([frame.xy(b.position) for b in team], dtype=float)
        weights = [b.sweep_rate_m2ps for b in team]
        return partition_region(free, weights, starts, self.partition_config)

    def _temporal_conflict(self, out: Outcome, context: DelegationContext) -> str | None:
        """The expansion's own STN, under the windows it inherits: None when consistent."""
        # Explicit edges to nodes outside the subtree are checked with the whole plan.
        inherited = [c for c in context.constraints if not isinstance(c, TemporalConstraint)]
        probe = out.node.model_copy(update={"constraints": inherited + list(out.node.constraints)})
        result = plan_network(probe, context.mission_start, out.durations, out.sequences.items()).check()
        return None if result.consistent else result.conflict.explain()

    def _log(self, a1: str, a2: str, node: Node, outcome: str, detail: str = "") -> None:
        self.events.append(DelegationEvent(a1, a2, node.label, outcome, detail))


def rank(bids: list[Bid]) -> list[Bid]:
    """The winners' order: lowest cost first, ties broken by agent id."""
    return sorted((b for b in bids if b.ok), key=lambda b: (b.cost_s, b.agent))


def _one_agents_job(node: Node) -> bool:
    """A seq, test or loop over elementary nodes only is flown by one agent; a concurrency is not."""
    if node.kind not in ("seq", "test", "loop") or not node.children:
        return False
    return not any(n.is_expandable or n.kind == "conc" for _, n in list(node.walk())[1:])


def _no_bidder(node: Node, bids: list[Bid]) -> str:
    if not bids:
        return f"no agent answered the call for proposals for {node.label}"
    return f"no agent can do {node.label}: " + "; ".join(f"{b.agent}: {'; '.join(b.reasons)}" for b in bids)


def _team_keep_out(team: list[Bid], node: ScanMapNode) -> float:
    """The widest margin any of the team keeps, so that each part is clear for whoever wins it.

    A bid without a margin (an agent that does not say) counts as the default platform's.
    """
    goal = node.params.keep_out_m
    return max(effective_keep_out(DEFAULT_KEEP_OUT_M if b.keep_out_m is None else b.keep_out_m, goal) for b in team)


def _merge(into: Outcome, out: Outcome) -> None:
    into.durations.update(out.durations)
    into.partitions.extend(out.partitions)
    into.frame = into.frame or out.frame
    for agent, leaves in out.sequences.items():
        into.sequences.setdefault(agent, []).extend(leaves)


def _strip(ctx: DelegationContext, parent: DelegationContext) -> DelegationContext:
    """Commitments flow back up; constraints stay with the subtree they belong to."""
    return parent.model_copy(update={"commitments": ctx.commitments})
