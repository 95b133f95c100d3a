"""Validation of TST documents: every error names the node's path and the field.

Two layers: pydantic checks each node's shape and typed parameters; then the
tree rules here check what no single node can (children per kind, unique
ids, references between nodes, constraint bounds against parameters).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from pydantic import ValidationError

from tst.constraints import AltitudeConstraint, TemporalConstraint
from tst.model import CONTROL_KINDS, ELEMENTARY_KINDS, NODE_CLASSES, Node, find, node_from_dict


@dataclass(frozen=True)
class TSTError:
    path: str  # JSON-pointer-like path of the node, e.g. /children/1 (scan-map)
    field: str  # dotted field inside that node, e.g. params.region.coordinates
    message: str

    def __str__(self) -> str:
        where = f"{self.path}: {self.field}" if self.field else self.path
        return f"{where}: {self.message}"


class TSTValidationError(ValueError):
    """A TST document that breaks one or more rules; `errors` lists each one."""

    def __init__(self, errors: list[TSTError]):
        self.errors = errors
        lines = "\n".join(f"  - {e}" for e in errors)
        super().__init__(f"invalid TST ({len(errors)} error{'s' * (len(errors) != 1)}):\n{lines}")


def parse_tst(data: Any) -> Node:
    """Parse and check a TST from plain data (as loaded from JSON or YAML)."""
    if not isinstance(data, dict):
        raise TSTValidationError(
            [TSTError("/", "", f"a TST is an object with a 'kind' field, not {type(data).__name__}")]
        )
    try:
        root = node_from_dict(data)
    except ValidationError as exc:
        raise TSTValidationError(_from_pydantic(exc)) from None
    except RecursionError:
        raise TSTValidationError([TSTError("/", "children", "the tree is nested too deeply")]) from None
    errors = tree_errors(root)
    if errors:
        raise TSTValidationError(errors)
    return root


def tree_errors(root: Node) -> list[TSTError]:
    """The rules that span nodes. Empty when the tree is well formed."""
    errors: list[TSTError] = []
    seen: dict[str, str] = {}
    for path, node in root.walk():
        where = f"{path} ({node.kind})"
        n = len(node.children)
        if node.kind in ELEMENTARY_KINDS or node.kind == "goal":
            if n:
                errors.append(TSTError(where, "children", f"a {node.kind} node takes no children, found {n}"))
        elif node.kind in ("seq", "conc") and n == 0:
            errors.append(TSTError(where, "children", f"a {node.kind} node needs at least one child"))
        elif node.kind == "test" and n not in (1, 2):
            errors.append(
                TSTError(where, "children", f"a test node takes 1 (then) or 2 (then, else) children, found {n}")
            )
        elif node.kind == "loop" and n != 1:
            errors.append(TSTError(where, "children", f"a loop node takes exactly 1 child, found {n}"))

        key = str(node.id)
        if key in seen:
            errors.append(TSTError(where, "id", f"id {key} is already used by {seen[key]}"))
        seen.setdefault(key, where)

        for k, constraint in enumerate(node.constraints):
            field = f"constraints.{k}"
            if isinstance(constraint, TemporalConstraint):
                for end, ref in (("from", constraint.from_), ("to", constraint.to)):
                    if find(root, ref.node) is None:
                        errors.append(TSTError(where, f"{field}.{end}.node", f"no node has id or name '{ref.node}'"))
            if isinstance(constraint, AltitudeConstraint):
                errors.extend(_altitude_params_inside(where, field, node, constraint))
    return errors


def _altitude_params_inside(where, field, node, c: AltitudeConstraint) -> list[TSTError]:
    """Altitudes fixed in a node's own parameters must respect its altitude constraint."""
    altitudes: list[tuple[str, float]] = []
    p = node.params
    if getattr(p, "altitude_m", None) is not None:
        altitudes.append(("params.altitude_m", p.altitude_m))
    for name in ("position",):
        wp = getattr(p, name, None)
        if wp is not None:
            altitudes.append((f"params.{name}.alt", wp.alt))
    for i, wp in enumerate(getattr(p, "waypoints", []) or []):
        altitudes.append((f"params.waypoints.{i}.alt", wp.alt))
    out = []
    for fname, alt in altitudes:
        if (c.min_m is not None and alt < c.min_m) or (c.max_m is not None and alt > c.max_m):
            out.append(TSTError(where, fname, f"{alt:g} m breaks {field} ({c.describe()})"))
    return out


def _from_pydantic(exc: ValidationError) -> list[TSTError]:
    """Turn pydantic's error locations into (node path, field) pairs.

    pydantic reports e.g. ('root', 'children', 0, 'scan-map', 'params', 'region');
    the tag after each node position names the kind that was tried.
    """
    errors = []
    for err in exc.errors(include_url=False):
        loc = list(err["loc"])[1:]  # drop the wrapper's "root"
        path, kind = "", None
        if loc and loc[0] in NODE_CLASSES:
            kind = loc.pop(0)
        while len(loc) >= 2 and loc[0] == "children" and isinstance(loc[1], int):
            path += f"/children/{loc[1]}"
            loc = loc[2:]
            kind = loc.pop(0) if loc and loc[0] in NODE_CLASSES else None
        node_path = (path or "/") + (f" ({kind})" if kind else "")
        field = ".".join(str(part) for i, part in enumerate(loc) if not _is_tag(loc, i))
        errors.append(TSTError(node_path, field, _message(err)))
    return errors


_TAGS = frozenset({"altitude", "time-window", "duration", "sensor", "temporal", "Polygon", "MultiPolygon"})


def _is_tag(loc: list, i: int) -> bool:
    """A discriminated union's tag that pydantic puts after a list index: the field is the item."""
    return i > 0 and isinstance(loc[i - 1], int) and loc[i] in _TAGS


def _message(err: dict) -> str:
    msg = err["msg"]
    if err["type"] == "union_tag_invalid":
        tag = err.get("ctx", {}).get("tag", "?")
        return f"unknown kind {tag!r}; expected one of {', '.join(sorted(NODE_CLASSES))}"
    if err["type"] == "union_tag_not_found":
        return f"missing 'kind'; expected one of {', '.join(sorted(NODE_CLASSES))}"
    if msg.startswith("Value error, "):
        msg = msg[len("Value error, ") :]
    if err["type"] == "extra_forbidden":
        return "unknown field"
    if err["type"] == "timezone_aware":
        return "time must include a timezone, e.g. 2026-12-12T14:00:00Z"
    return msg


__all__ = ["TSTError", "TSTValidationError", "parse_tst", "tree_errors", "CONTROL_KINDS"]
