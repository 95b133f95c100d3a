"""The non-temporal part of the constraint network: altitude intervals and sensor-type sets.

Constraints hold for a node's whole subtree, so along every root-to-node path
the altitude intervals must intersect and the allowed sensor sets must share a
type. Each conflict is reported in words, naming the nodes whose constraints
clash, before any agent is asked.
"""

from __future__ import annotations

import math

from tst.constraints import AltitudeConstraint, SensorConstraint
from tst.model import Node


def interval_conflicts(root: Node) -> list[str]:
    """Every altitude or sensor conflict in the tree, once per conflicting pair."""
    conflicts: list[str] = []

    def visit(node: Node, lows, highs, sensors) -> None:
        lows, highs, sensors = list(lows), list(highs), list(sensors)
        for c in node.constraints:
            if isinstance(c, AltitudeConstraint):
                if c.min_m is not None:
                    lows.append((c.min_m, node.label))
                if c.max_m is not None:
                    highs.append((c.max_m, node.label))
            elif isinstance(c, SensorConstraint):
                sensors.append((set(c.any_of), node.label))
        lo = max(lows, default=(0.0, ""))
        hi = min(highs, default=(math.inf, ""))
        if lo[0] > hi[0] and (lo[1] == node.label or hi[1] == node.label):
            conflicts.append(
                f"altitude constraints cannot both hold: {lo[1]} requires at least {lo[0]:g} m "
                f"and {hi[1]} at most {hi[0]:g} m"
            )
        for i, (a, a_label) in enumerate(sensors):
            for b, b_label in sensors[i + 1 :]:
                if not a & b and node.label in (a_label, b_label):
                    conflicts.append(
                        f"sensor constraints cannot both hold: {a_label} requires {' or '.join(sorted(a))} "
                        f"and {b_label} {' or '.join(sorted(b))}"
                    )
        for child in node.children:
            visit(child, lows, highs, sensors)

    visit(root, [], [], [])
    return list(dict.fromkeys(conflicts))
