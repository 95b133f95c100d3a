"""Expansion templates: how a declarative node becomes a tree of nodes agents can take.

The expansion keeps the original node's id and name, so that constraints
elsewhere in the tree that refer to it still resolve, and records the kind it
was expanded from in `expanded_from`.
"""

from __future__ import annotations

from tst.geojson import GeoPolygon
from tst.model import ConcNode, GoalNode, ScanMapNode, ScanMapParams, ScanMapSingleNode, ScanMapSingleParams


def _trail(node) -> str:
    return f"{node.expanded_from} → {node.kind}" if node.expanded_from else node.kind


def goal_expansions(goal: GoalNode) -> list[ScanMapNode]:
    """The alternative expansions of a goal, best first. map-region: scan the region for a map."""
    p = goal.params
    if p.goal == "map-region":
        return [
            ScanMapNode(
                id=goal.id,
                name=goal.name,
                constraints=goal.constraints,
                expanded_from=_trail(goal),
                params=ScanMapParams(region=p.region, no_fly=p.no_fly, overlap=p.overlap, keep_out_m=p.keep_out_m),
            )
        ]
    raise ValueError(f"no template expands goal {p.goal!r}")


def concurrent_scan(scan: ScanMapNode, parts: list[GeoPolygon], kept_out_m2: list[float] | None = None) -> ConcNode:
    """scan-map → C(scan-map-single × n): one leaf per part, to be auctioned in the given order.

    ``kept_out_m2``: per part, the ground beside it lost to the keep-out margin.
    """
    base = scan.name or "scan-map"
    p = scan.params
    lost = kept_out_m2 or [None] * len(parts)
    leaves = [
        ScanMapSingleNode(
            name=f"{base} part {i + 1}",
            params=ScanMapSingleParams(
                region=part, no_fly=p.no_fly, overlap=p.overlap, keep_out_m=p.keep_out_m, kept_out_m2=lost[i]
            ),
        )
        for i, part in enumerate(parts)
    ]
    return ConcNode(
        id=scan.id, name=scan.name, constraints=scan.constraints, expanded_from=_trail(scan), children=leaves
    )
