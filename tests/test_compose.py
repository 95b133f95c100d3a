"""docker-compose.yml: every skyfuse command in it parses against the real CLI, and every file it names exists.

Docker is not on the test machines, so the containers are not run here; the
deployment itself is `tests/test_deployment.py`, the same processes on loopback.
"""

from __future__ import annotations

import shlex
from pathlib import Path

import pytest
import typer
import yaml

from services.cli import app

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = yaml.safe_load((ROOT / "docker-compose.yml").read_text())


def _skyfuse_args(service: dict) -> list[str]:
    command = service["command"]
    if command[:2] == ["sh", "-c"]:  # a shell line around one skyfuse command, for an environment variable
        command = shlex.split(command[2].replace('"$$MISSION"', "m1").removeprefix("exec "))
    assert command[0] == "skyfuse", command
    return command[1:]


SKYFUSE = {name: _skyfuse_args(s) for name, s in COMPOSE["services"].items() if name != "zenohd"}


@pytest.mark.parametrize("name", sorted(SKYFUSE))
def test_each_service_command_parses_with_the_cli(name):
    args = SKYFUSE[name]
    group = typer.main.get_command(app)
    context = group.make_context("skyfuse", list(args))
    path = []
    while hasattr(context.command, "resolve_command"):  # a group: down to the leaf command, which checks options
        # (typer's vendored click keeps the subcommand words in _protected_args)
        sub_name, sub, rest = context.command.resolve_command(context, [*context._protected_args, *context.args])
        path.append(sub_name)
        context = sub.make_context(sub_name, rest, parent=context)
    assert path == args[: len(path)] and not context.args, (path, context.args)


@pytest.mark.parametrize("name", sorted(SKYFUSE))
def test_files_a_service_reads_exist_in_the_image(name):
    for arg in SKYFUSE[name]:
        if arg.startswith("examples/"):
            assert (ROOT / arg).is_file(), (name, arg)


def test_every_bus_process_connects_to_the_router_and_each_vehicle_to_its_agent():
    for name, args in SKYFUSE.items():
        if args[0] in ("serve", "agent", "submit", "map"):
            assert args[args.index("-e") + 1] == "tcp/zenohd:7447", name
    for name, args in SKYFUSE.items():
        if args[0] == "sitl":
            agent = args[args.index("--mavlink") + 1].split(":")[1]
            assert agent in COMPOSE["services"], (name, agent)
            assert "udpin:0.0.0.0:14550" in SKYFUSE[agent], agent
