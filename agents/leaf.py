"""The `scan-map-single` leaf an agent flies, loaded from a file, its text, a dict or a parsed node (tst serialisation)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pydantic

from agents.errors import LeafError
from services.common import describe
from tst.model import ScanMapSingleNode, node_from_dict
from tst.serialization import decode
from tst.validate import TSTValidationError


def load_leaf(source: str | Path | dict | Any, *, ref: str | None = None) -> ScanMapSingleNode:
    """The `scan-map-single` leaf in `source`: a JSON or YAML file, JSON text, a dict, or a parsed node.

    `source` may be the leaf itself or a plan tree holding leaves (what
    `skyfuse plan` writes as plan.json); in a tree, `ref` (the leaf's id, the
    first 8 hex of it, its name, or the agent it is allocated to) picks one, and
    without it the tree must hold exactly one leaf. A malformed leaf raises
    `LeafError` naming the problem.
    """
    node = _node(source)
    leaves = [n for _, n in node.walk() if n.kind == "scan-map-single"]
    if ref is not None:
        chosen = [n for n in leaves if ref in (str(n.id), n.id.hex[:8], n.name, n.agent)]
        if not chosen:
            raise LeafError(f"no scan-map-single leaf matches {ref!r}; the tree holds: {_listing(leaves) or 'none'}")
        leaves = chosen[:1]
    if not leaves:
        raise LeafError(f"the node is a {node.kind!r}, not a scan-map-single leaf, and holds none")
    if len(leaves) > 1:
        raise LeafError(
            f"the tree holds {len(leaves)} scan-map-single leaves ({_listing(leaves)}); pick one by id or agent"
        )
    leaf = leaves[0]
    if len(leaf.params.path) < 1:
        raise LeafError(f"leaf {leaf.label} has an empty path: plan it (delegation accept) before flying it")
    return leaf


def _node(source):
    """The TST node in `source`: text decoded by `tst.serialization`, then the node's own rules (`node_from_dict`)."""
    if hasattr(source, "kind") and hasattr(source, "walk"):
        return source  # parsed already
    if isinstance(source, Path) or (isinstance(source, str) and not source.lstrip().startswith("{")):
        path = Path(source)
        try:
            text = path.read_text()
        except OSError as exc:
            raise LeafError(f"cannot read leaf file {path}: {exc.strerror or exc}") from None
        source = _decoded(text, _format(path), f"leaf file {path}")
    elif isinstance(source, str):
        source = _decoded(source, "json", "leaf text")
    try:
        return node_from_dict(source)
    except pydantic.ValidationError as exc:
        raise LeafError(f"not a valid TST node: {describe(exc, first_only=True)}") from None


def _decoded(text: str, fmt: str, where: str):
    try:
        return decode(text, fmt)
    except TSTValidationError as exc:
        raise LeafError(f"{where}: {exc.errors[0].message}") from None


def _format(path: Path) -> str:
    """YAML for .yaml/.yml, else JSON (plan.json, or a leaf saved under any other name)."""
    return "yaml" if path.suffix.lower() in (".yaml", ".yml") else "json"


def _listing(leaves) -> str:
    return ", ".join(f"{n.id.hex[:8]} ({n.agent or 'unallocated'})" for n in leaves)
