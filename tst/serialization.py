"""TST text formats: JSON and YAML in, JSON and YAML out. No file I/O here."""

from __future__ import annotations

import json
from typing import Any, Literal

import yaml
from pydantic import TypeAdapter

from tst.model import Node
from tst.validate import TSTError, TSTValidationError, parse_tst

Format = Literal["json", "yaml"]


def format_for(filename: str) -> Format:
    """The format a file name implies: .json, or .yaml/.yml."""
    lower = filename.lower()
    if lower.endswith(".json"):
        return "json"
    if lower.endswith((".yaml", ".yml")):
        return "yaml"
    raise TSTValidationError([TSTError("/", "", f"cannot tell the format of {filename!r}: use .json, .yaml or .yml")])


def loads(text: str, fmt: Format) -> Node:
    """Parse a TST document from text; every problem is a TSTValidationError."""
    return parse_tst(decode(text, fmt))


def dumps(node: Node, fmt: Format = "json") -> str:
    data = to_data(node)
    if fmt == "json":
        return json.dumps(data, indent=2) + "\n"
    return yaml.safe_dump(data, sort_keys=False, allow_unicode=True)


def to_data(node: Node) -> dict[str, Any]:
    """Plain JSON-compatible data, kind first; unset optional fields are left out."""
    return _kind_first(node.model_dump(mode="json", by_alias=True, exclude_none=True))


_LEADING = ("kind", "name", "id", "agent", "params")


def _kind_first(data: dict[str, Any]) -> dict[str, Any]:
    ordered = {k: data[k] for k in _LEADING if k in data}
    ordered.update((k, v) for k, v in data.items() if k not in ordered)
    ordered["children"] = [_kind_first(c) for c in ordered.get("children", [])]
    return ordered


def json_schema() -> dict[str, Any]:
    """The JSON Schema (Draft 2020-12) of a TST document: one node of any kind, its children recursively.

    Built from the node union itself, not from a wrapper model, whose closed
    object (`additionalProperties: false` beside the union) would refuse every node.
    """
    schema = TypeAdapter(Node).json_schema(by_alias=True)
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "skyfuse Task Specification Tree",
        "description": "A TST file is one root node; `kind` selects its params.",
        **schema,
    }


def decode(text: str, fmt: Format) -> Any:
    """The plain data of a JSON or YAML text, not yet checked as a TST; a syntax error is a TSTValidationError."""
    try:
        if fmt == "json":
            return json.loads(text)
        return _yaml_plain(yaml.safe_load(text))
    except json.JSONDecodeError as exc:
        raise TSTValidationError(
            [TSTError("/", "", f"not valid JSON: {exc.msg} at line {exc.lineno} column {exc.colno}")]
        ) from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1} column {mark.column + 1}" if mark else ""
        raise TSTValidationError(
            [TSTError("/", "", f"not valid YAML: {getattr(exc, 'problem', exc)}{where}")]
        ) from None
    except RecursionError:
        raise TSTValidationError([TSTError("/", "", "the document is nested too deeply")]) from None


def _yaml_plain(data: Any) -> Any:
    """YAML turns ISO timestamps into datetime objects; hand them to pydantic as text."""
    from datetime import date, datetime

    if isinstance(data, dict):
        return {str(k): _yaml_plain(v) for k, v in data.items()}
    if isinstance(data, list):
        return [_yaml_plain(v) for v in data]
    if isinstance(data, (datetime, date)):
        return data.isoformat()
    return data
