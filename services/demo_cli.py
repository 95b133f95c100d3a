"""`skyfuse demo`: the whole mission of the design card in one command (issue 13); thin, the work is services.demo."""

from __future__ import annotations

from pathlib import Path

import typer

from services.cli_help import config_option
from services.common import fail

DEMO_EXIT_CODES = (
    "Exit codes: 0 the mission succeeded and every product is there (the goals, registration residuals, coverage "
    "and time, are reported met or not), 1 a check failed (each one named) or bad input, 2 bad usage, 130 Ctrl-C."
)


def demo_command(
    out: Path = typer.Option(Path("out/demo"), "--out", "-o", metavar="DIR", help="Folder for every product."),
    speedup: float | None = typer.Option(
        None, "--speedup", metavar="K", min=0.1, max=100, help="Vehicle seconds per wall second; {default speedup}."
    ),
    keep_running: bool = typer.Option(
        False, "--keep-running", help="Leave the system up after the mission, until Ctrl-C (to try status, map get)."
    ),
    config: Path | None = config_option("DemoConfig (goal, fleet, settings folder, speedup, goals)"),
) -> None:
    """Fly the Motala mission end to end on this machine: services, three vehicles, agents and a robot.

    Everything runs as separate processes over real Zenoh and MAVLink on
    loopback: `skyfuse serve all` (router, operator, delegation, registration,
    maps), three `skyfuse sitl` vehicles (a LiDAR rotary-wing with RTK, a
    camera fixed-wing and a radar multicopter, each of the last two with its own
    GNSS bias), their `skyfuse agent`s, and a robot's `skyfuse map follow`. It
    submits examples/motala/goal.json, shows each agent's progress and the map
    versions, then writes into --out the plan, each agent's track and clouds
    before and after registration, the fused map, DEM and mesh, the robot's
    versions, summary.json (registration residuals and map accuracy against
    the simulation's truth) and report.html. Run it from the repository root.

    Example: skyfuse demo --out out/demo --speedup 25
    """
    import signal

    from services.common import ConfigError, load_config
    from services.demo.config import DemoConfig
    from services.demo.processes import ProcessError
    from services.demo.run import DemoError, run_demo
    from services.inputs import InputError
    from tst.validate import TSTValidationError

    def interrupted(*_):  # SIGTERM leaves through the `with` blocks as Ctrl-C does, stopping every child
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, interrupted)
    try:
        settings = load_config(DemoConfig, config, flags={"speedup": speedup}, flag_names={"speedup": "--speedup"})
        code = run_demo(settings, out, keep_running=keep_running)
    except (ConfigError, InputError, TSTValidationError, ProcessError, DemoError) as exc:
        fail(str(exc))
    except OSError as exc:
        fail(f"{out}: {exc.strerror or exc}")
    except KeyboardInterrupt:
        fail("interrupted; every process was stopped", code=130)
    raise typer.Exit(code)
