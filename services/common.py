"""What every command shares: failing with one line, the console, naming pydantic's errors, loading a config.

Import-light on purpose: libraries import `describe` from here, so rich and
typer are imported only inside the functions that print or exit.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn, TypeVar

from pydantic import BaseModel, ValidationError

if TYPE_CHECKING:
    from rich.console import Console

M = TypeVar("M", bound=BaseModel)

EXIT_CODES_HELP = "Exit codes: 0 done, 1 bad input or failed work, 2 bad usage."


class ConfigError(ValueError):
    """A config that cannot be used; the message names the file, the key and why."""


def fail(message: str, code: int = 1) -> NoReturn:
    """Print `error: message` on stderr and exit with `code`: the one way a command gives up."""
    import typer
    from rich.markup import escape

    console(stderr=True).print(f"[bold red]error:[/] {escape(message)}", soft_wrap=True)
    raise typer.Exit(code)


def console(stderr: bool = False) -> Console:
    """A rich console; pipes and logs get whole lines 120 wide instead of the terminal's width."""
    from rich.console import Console

    stream = sys.stderr if stderr else sys.stdout
    width = None if stream.isatty() else 120
    return Console(stderr=stderr, width=width, highlight=False)


def problems(
    exc: ValidationError, *, skip: Iterable[str] = ("root",), names: Mapping[str, str] | None = None
) -> list[str]:
    """Each of pydantic's errors as `field.path: reason`; `skip` drops wrapper names from the path.

    `names` maps a top-level field to the flag it came from, so the error says `--flag (field): reason`.
    """
    skipped = set(skip)
    lines = []
    for error in exc.errors(include_url=False):
        loc = [str(p) for p in error["loc"] if p not in skipped]
        where = ".".join(loc) or "(top level)"
        if loc and names and loc[0] in names:
            where = f"{names[loc[0]]} ({where})"
        lines.append(f"{where}: {_reason(error['msg'])}")
    return lines


def describe(
    exc: ValidationError, *, first_only: bool = False, sep: str = "; ", names: Mapping[str, str] | None = None
) -> str:
    """pydantic's errors on one line: the field path and the reason of each, or of the first."""
    found = problems(exc, names=names)
    return found[0] if first_only else sep.join(found)


def parse_overrides(pairs: Iterable[str], flag: str = "-p") -> dict[str, Any]:
    """`KEY=VALUE` pairs as nested data: `a.b=3` sets key b of a; pydantic converts the strings."""
    data: dict[str, Any] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        key = key.strip()
        if not sep or not key or any(not part for part in key.split(".")):
            raise ConfigError(f"{flag} {pair!r}: expected KEY=VALUE, e.g. {flag} r_kd=5")
        *parents, leaf = key.split(".")
        node = data
        for part in parents:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise ConfigError(f"{flag} {pair!r}: {part} is set to a value and also has keys")
            node = child
        node[leaf] = value.strip()
    return data


def load_config(
    model: type[M],
    path: Path | None = None,
    overrides: Iterable[str] = (),
    flags: Mapping[str, Any] | None = None,
    *,
    flag_names: Mapping[str, str] | None = None,
) -> M:
    """A `model` from, in rising precedence: its defaults, a YAML/JSON file, `-p KEY=VALUE` pairs, then flags.

    Flags whose value is None were not given and do not override. Raises
    ConfigError naming the file (or `-p`, or the flag, by `flag_names`: field
    to flag) and the field.
    """
    data, source = load_settings(path, overrides, flags)
    given = {k: v for k, v in (flag_names or {}).items() if (flags or {}).get(k) is not None}
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        where = f"{source}: " if source else ""  # flags alone: each problem names its flag
        raise ConfigError(f"{where}{describe(exc, names=given)}") from None


def load_settings(
    path: Path | None = None, overrides: Iterable[str] = (), flags: Mapping[str, Any] | None = None
) -> tuple[dict[str, Any], str]:
    """The settings `load_config` validates, unvalidated, and where they came from ("" for flags alone).

    For configs built on something else than their defaults (the radar chain
    on its .cfg): a file, then `-p`, then the flags that are not None.
    """
    data: dict[str, Any] = {}
    source = ""
    if path is not None:
        from services.inputs import InputError, read_text

        path = Path(path)
        source = str(path)
        try:
            loaded = _decode(path, read_text(path))
        except InputError as exc:
            raise ConfigError(str(exc)) from None
        if loaded is None:
            loaded = {}
        if not isinstance(loaded, dict):
            raise ConfigError(f"{path}: expected a mapping of settings, got {type(loaded).__name__}")
        data = loaded
    pairs = list(overrides)
    if pairs:
        _merge(data, parse_overrides(pairs))
        source = f"{source} with -p" if path is not None else "-p"
    for key, value in (flags or {}).items():
        if value is not None:
            data[key] = value
    return data, source


def _decode(path: Path, text: str) -> Any:
    return parse_document(path, text)


def parse_document(path: Path, text: str) -> Any:
    """The plain data of a .json/.yaml/.yml file's text; a syntax error is one ConfigError line with its place."""
    import yaml

    suffix = Path(path).suffix.lower()
    try:
        if suffix == ".json":
            return json.loads(text)
        if suffix in (".yaml", ".yml"):
            return yaml.safe_load(text)
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{path}: not valid JSON: {exc.msg} at line {exc.lineno} column {exc.colno}") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1} column {mark.column + 1}" if mark else ""
        raise ConfigError(f"{path}: not valid YAML: {getattr(exc, 'problem', None) or exc}{where}") from None
    except RecursionError:
        raise ConfigError(f"{path}: the document is nested too deeply") from None
    raise ConfigError(f"{path}: expected a .json, .yaml or .yml file")


def _merge(into: dict[str, Any], update: Mapping[str, Any]) -> None:
    for key, value in update.items():
        if isinstance(value, Mapping) and isinstance(into.get(key), dict):
            _merge(into[key], value)
        else:
            into[key] = value


def _reason(message: str) -> str:
    return message.removeprefix("Value error, ")
