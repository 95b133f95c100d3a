"""Every command's help as a user reads it: the model's defaults filled in, no `<bool>`, the exit codes listed."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from services.cli import app

runner = CliRunner()

COMMANDS = [
    ["plan"], ["terrain"], ["register"], ["fly"], ["sitl"],
    ["radar", "uart"], ["radar", "raw"], ["radar", "simulate"],
    ["tst", "schema"], ["tst", "validate"], ["tst", "show"],
]  # fmt: skip


def help_of(*command: str) -> str:
    result = runner.invoke(app, [*command, "--help"], env={"COLUMNS": "200"}, terminal_width=200)
    assert result.exit_code == 0, result.output
    return result.stdout


@pytest.mark.parametrize("command", COMMANDS, ids=" ".join)
def test_help_lists_exit_codes_and_shows_no_bool_and_no_unfilled_default(command):
    shown = help_of(*command)
    assert "Exit codes: 0 " in shown
    assert "<bool>" not in shown and "{default" not in shown and "{value" not in shown


def test_the_defaults_in_help_are_the_models():
    from agents.agent import AgentConfig
    from agents.sitl import SitlConfig
    from mapping.terrain.pipeline import TerrainConfig

    sitl = help_of("sitl")
    defaults = SitlConfig()
    assert f"default {defaults.connect}" in sitl and f"default {defaults.home_lat},{defaults.home_lon}," in sitl
    assert f"default {TerrainConfig().resolution_m}" in help_of("terrain")
    assert f"default {AgentConfig().chunk_s}" in help_of("fly")


def test_no_short_flag_means_two_things_and_the_zenoh_ones_are_free():
    """-m/--mode, -e/--connect and -l/--listen are Zenoh's; -c is always --config."""
    from typer.main import get_command

    longs: dict[str, set[str]] = {}

    def walk(command) -> None:
        for sub in getattr(command, "commands", {}).values():
            walk(sub)
        for param in command.params:
            shorts = [o for o in param.opts if not o.startswith("--")]
            for short in shorts:
                longs.setdefault(short, set()).update(o for o in param.opts if o.startswith("--"))

    walk(get_command(app))
    assert {s: sorted(names) for s, names in longs.items() if len(names) > 1} == {}
    zenoh = {"-m": {"--mode"}, "-e": {"--connect"}, "-l": {"--listen"}}  # serve and submit take them
    assert {s: longs.get(s) for s in zenoh} == zenoh
    assert longs["-c"] == {"--config"}


def test_every_choice_a_flag_offers_is_what_its_model_or_function_takes():
    """The Enums are spelled out so that --help stays instant; they must not drift from the domain's choices."""
    from typing import get_args

    from agents.agent import AgentConfig
    from agents.mavlink.bridge import BridgeConfig
    from agents.radar.chain import RawChainConfig
    from agents.radar.dca1000 import IQOrder, Layout
    from agents.sitl import SitlConfig
    from mapping.terrain.pipeline import TerrainConfig
    from registration.api import METHODS
    from services import cli, fly_cli, radar_cli, sitl_cli

    def values(choice) -> set[str]:
        return {member.value for member in choice}

    def literal(model, field) -> set[str]:
        return set(get_args(model.model_fields[field].annotation))

    assert values(cli.Method) == set(METHODS)
    assert values(cli.Ground) == literal(TerrainConfig, "ground")
    assert values(fly_cli.Sensor) == literal(AgentConfig, "sensor")
    assert values(fly_cli.PoseSource) == literal(AgentConfig, "pose_source")
    assert values(fly_cli.OnComplete) == literal(BridgeConfig, "after_mission")
    assert values(sitl_cli.Platform) == literal(SitlConfig, "platform")
    assert values(sitl_cli.Autopilot) == literal(SitlConfig, "autopilot")
    assert values(radar_cli.Cfar) == literal(RawChainConfig, "cfar_kind")
    assert values(radar_cli.Layout) == set(get_args(Layout))
    assert values(radar_cli.IQOrder) == set(get_args(IQOrder))
