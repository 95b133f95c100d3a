"""Help as users write it: a flag shows no `<bool>`, and defaults come from the config models, read at help time.

A command's flags default to None so that its pydantic config supplies the
value; their help says `{default FIELD}` or `{default Model.FIELD}` (or
`{value ...}` for the bare value), and only when help is shown is the model
imported and the placeholder replaced by `default VALUE`, so that importing
the command line stays instant.
"""

from __future__ import annotations

import importlib
import re
from collections.abc import Mapping

import typer.core

_PLACEHOLDER = re.compile(r"\{(default|value) (?:(\w+)\.)?(\w+)\}")


def default_of(model: type, field: str) -> str:
    """`default VALUE` of a pydantic model's field, as a user writes it on the command line."""
    return f"default {value_of(model, field)}"


def value_of(model: type, field: str) -> str:
    """The default of a pydantic model's field as a user writes it: on/off, a,b,c, the enum's value."""
    value = model.model_fields[field].get_default(call_default_factory=True)
    if isinstance(value, bool):
        return "on" if value else "off"
    if isinstance(value, tuple | list):
        return ",".join(str(v) for v in value)
    return str(getattr(value, "value", value))


def _plain_flags(params) -> None:
    for param in params:
        if getattr(param, "is_flag", False) and param.metavar is None:
            param.metavar = ""  # `--merge`, `--plot/--no-plot`: nothing to write after them


class Group(typer.core.TyperGroup):
    """A command group whose help shows `--help` as a flag."""

    def get_params(self, ctx):
        params = super().get_params(ctx)
        _plain_flags(params)
        return params


def command_for(*models: str) -> type[typer.core.TyperCommand]:
    """A command class whose help fills `{default [Model.]field}` from `models`, each "module:Class"."""

    class Command(typer.core.TyperCommand):
        def get_params(self, ctx):
            params = super().get_params(ctx)
            _plain_flags(params)
            return params

        def format_help(self, ctx, formatter) -> None:
            loaded = {path.rsplit(":", 1)[1]: _load(path) for path in models}
            for param in self.params:
                if param.help and _PLACEHOLDER.search(param.help):
                    param.help = _PLACEHOLDER.sub(lambda m: _fill(loaded, m), param.help)
            super().format_help(ctx, formatter)

    return Command


def _load(path: str) -> type:
    module, _, name = path.partition(":")
    return getattr(importlib.import_module(module), name)


def _fill(models: Mapping[str, type], match: re.Match) -> str:
    kind, name, field = match.groups()
    model = models[name] if name else next(iter(models.values()))
    return default_of(model, field) if kind == "default" else value_of(model, field)


def config_option(what: str, overridden_by: str = "the flags"):
    """The `-c/--config FILE` option every command takes: `what` names the model the file holds."""
    import typer

    return typer.Option(
        None, "--config", "-c", metavar="FILE", help=f"{what} (.yaml/.json); {overridden_by} override it."
    )


def choice_value(choice) -> str | None:
    """A typer Enum choice as the plain value its model takes; None (not given) stays None."""
    return None if choice is None else choice.value
