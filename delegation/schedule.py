"""The temporal network of a plan TST, and the time windows it gives each node.

The tree's implicit orderings come from `tst.temporal` (TS <= TE, sequence
order, parents containing children). Delegation adds what it learned: each
allocated leaf lasts at least its estimated duration, and an agent's leaves
follow one another in the order it accepted them. The nodes' own temporal
constraints (windows, durations, explicit edges) are added last.
"""

from __future__ import annotations

from collections.abc import Iterable
from datetime import datetime, timedelta
from uuid import UUID

from delegation.stn import SimpleTemporalNetwork, STNResult
from tst.constraints import DurationConstraint, TemporalConstraint, TimeWindowConstraint
from tst.model import Node, TimePoint, find
from tst.temporal import implicit_precedences, te, ts


def plan_network(
    root: Node,
    mission_start: datetime,
    durations: dict[UUID, float] | None = None,
    agent_sequences: Iterable[tuple[str, list[Node]]] = (),
) -> SimpleTemporalNetwork:
    """The STN of a (possibly partly) delegated tree. Times are seconds after mission_start."""
    stn = SimpleTemporalNetwork()
    stn.before(stn.ORIGIN, ts(root), f"{root.label} cannot start before the mission starts")
    for p in implicit_precedences(root):
        stn.before(p.earlier, p.later, p.reason)
    for _, node in root.walk():
        if d := (durations or {}).get(node.id):
            who = f" for {node.agent}" if node.agent else ""
            stn.add(
                ts(node), te(node), lo=d, reason=f"{node.label}{who} needs at least {d:.0f} s (estimated flight time)"
            )
        for c in node.constraints:
            _add_constraint(stn, root, node, c, mission_start)
    for agent, leaves in agent_sequences:
        for a, b in zip(leaves, leaves[1:]):
            stn.before(te(a), ts(b), f"{agent} flies {a.label} before {b.label}")
    return stn


def _add_constraint(stn, root, node, c, mission_start) -> None:
    if isinstance(c, TimeWindowConstraint):
        if c.not_before is not None:
            s = (c.not_before - mission_start).total_seconds()
            stn.add(
                stn.ORIGIN,
                ts(node),
                lo=s,
                reason=f"{node.label} must not start before {c.not_before:%H:%M:%S} ({s:.0f} s after mission start)",
            )
        if c.not_after is not None:
            s = (c.not_after - mission_start).total_seconds()
            stn.add(
                stn.ORIGIN,
                te(node),
                hi=s,
                reason=f"{node.label} must end by {c.not_after:%H:%M:%S} ({s:.0f} s after mission start)",
            )
    elif isinstance(c, DurationConstraint):
        lo = c.min_s if c.min_s is not None else float("-inf")
        hi = c.max_s if c.max_s is not None else float("inf")
        stn.add(
            ts(node), te(node), lo=lo, hi=hi, reason=f"{node.label} must last {c.describe().removeprefix('lasting ')}"
        )
    elif isinstance(c, TemporalConstraint):
        a, b = find(root, c.from_.node), find(root, c.to.node)
        if a is None or b is None:  # refers outside this subtree: checked with the whole plan
            return
        pa = ts(a) if c.from_.point == "start" else te(a)
        pb = ts(b) if c.to.point == "start" else te(b)
        lo = c.min_s if c.min_s is not None else float("-inf")
        hi = c.max_s if c.max_s is not None else float("inf")
        stn.add(pa, pb, lo=lo, hi=hi, reason=f"constraint on {node.label}: {c.describe()}")


def with_windows(root: Node, result: STNResult, mission_start: datetime) -> Node:
    """A copy of the tree whose TS/TE carry the feasible windows of a consistent network."""

    def at(seconds: float) -> datetime | None:
        if seconds in (float("inf"), float("-inf")):
            return None
        return mission_start + timedelta(seconds=seconds)

    def visit(node: Node) -> Node:
        windows = {
            "ts": TimePoint(earliest=at(result.earliest[ts(node)]), latest=at(result.latest[ts(node)])),
            "te": TimePoint(earliest=at(result.earliest[te(node)]), latest=at(result.latest[te(node)])),
            "children": [visit(c) for c in node.children],
        }
        return node.model_copy(update=windows)

    return visit(root)
