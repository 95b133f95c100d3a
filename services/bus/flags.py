"""The Zenoh flags every bus-facing command takes, spelt as zenoh-python's examples spell them.

`-m/--mode`, `-e/--connect` and `-l/--listen` are the examples' own;
`--zenoh-config FILE` stands for their `-c/--config`, which skyfuse's
commands keep for their own settings. Declared once here so `serve`,
`agent`, `submit` and `map` cannot drift apart:

    def serve(mode: ModeFlag = None, connect: ConnectFlag = None, listen: ListenFlag = None,
              zenoh_config: ZenohConfigFlag = None) -> None:
        bus = bus_config(mode, connect, listen, zenoh_config)
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from services.bus.mode import Mode

if TYPE_CHECKING:
    from services.bus.session import BusConfig

ModeFlag = Annotated[
    Mode | None,
    typer.Option(
        "--mode", "-m", help="Zenoh mode: peer, client or router. Default: the --zenoh-config file's, else peer."
    ),
]
ConnectFlag = Annotated[
    list[str] | None,
    typer.Option(
        "--connect", "-e", metavar="ENDPOINT", help="An endpoint to connect to, e.g. tcp/10.0.0.1:7447; repeatable."
    ),
]
ListenFlag = Annotated[
    list[str] | None,
    typer.Option(
        "--listen", "-l", metavar="ENDPOINT", help="An endpoint to listen on, e.g. tcp/0.0.0.0:7447; repeatable."
    ),
]
ZenohConfigFlag = Annotated[
    Path | None,
    typer.Option(
        "--zenoh-config", metavar="FILE", help="A Zenoh JSON5 config file (user/password, TLS); the flags override it."
    ),
]

_FLAG_NAMES = {"mode": "--mode", "connect": "--connect", "listen": "--listen", "zenoh_config": "--zenoh-config"}


def bus_config(
    mode: Mode | None = None,
    connect: list[str] | None = None,
    listen: list[str] | None = None,
    zenoh_config: Path | None = None,
    prefix: str | None = None,
) -> BusConfig:
    """The BusConfig the flags give; ConfigError naming the flag and the reason otherwise."""
    from pydantic import ValidationError

    from services.bus.session import BusConfig
    from services.common import ConfigError, describe

    given = {"mode": mode, "connect": connect, "listen": listen, "zenoh_config": zenoh_config, "prefix": prefix}
    try:
        return BusConfig.model_validate({k: v for k, v in given.items() if v is not None})
    except ValidationError as exc:
        raise ConfigError(describe(exc, names=_FLAG_NAMES)) from None
