"""Reading user files: TSTs, fleets and configs, each failure a message that names the file and field."""

from __future__ import annotations

from pathlib import Path
from typing import Any, TypeVar

from pydantic import BaseModel, ValidationError

from services.common import ConfigError, parse_document, problems
from tst.model import Node
from tst.serialization import format_for, loads
from tst.validate import TSTValidationError

M = TypeVar("M", bound=BaseModel)


class InputError(ValueError):
    """A user file that cannot be used; the message says which file and why."""


def read_text(path: Path) -> str:
    try:
        return Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a directory, expected a file") from None
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    except OSError as exc:
        raise InputError(f"{path}: {exc.strerror}") from None


def read_tst(path: Path) -> Node:
    """A TST from a .json/.yaml file; TSTValidationError lists every problem with its node path."""
    path = Path(path)
    try:
        return loads(read_text(path), format_for(path.name))
    except TSTValidationError as exc:
        exc.args = (f"{path}: {exc.args[0]}",)
        raise


def read_model(path: Path, model: type[M]) -> M:
    """A pydantic model from a JSON or YAML file, errors as `file: field: reason` lines."""
    path = Path(path)
    data = _decode(path, read_text(path))
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        lines = [f"  - {problem}" for problem in problems(exc, skip=())]
        raise InputError(f"{path}: invalid {model.__name__.lower()}:\n" + "\n".join(lines)) from None


def _decode(path: Path, text: str) -> Any:
    try:
        return parse_document(path, text)
    except ConfigError as exc:
        raise InputError(str(exc)) from None
