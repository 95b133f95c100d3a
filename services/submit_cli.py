"""`skyfuse submit GOAL [--wait]`: the operator's client; a goal out, the mission id (and its plan) back (issue 12).

Heavy modules are imported inside the command so that `--help` is instant.
"""

from __future__ import annotations

from pathlib import Path

import typer

from services.bus.flags import ConnectFlag, ListenFlag, ModeFlag, ZenohConfigFlag
from services.common import fail

SUBMIT_EXIT_CODES = (
    "Exit codes: 0 submitted (with --wait: planned), 1 bad input, a rejected goal, a failed or aborted mission, "
    "or no answer in time, 2 bad usage."
)


def submit_command(
    goal: Path = typer.Argument(..., metavar="GOAL", help="Goal TST (.json or .yaml)."),
    wait: bool = typer.Option(False, "--wait", help="Wait for the plan; print its tree and the final state."),
    timeout: float = typer.Option(
        120.0, "--timeout", metavar="S", min=0.1, help="Seconds to wait for the operator, and with --wait the plan."
    ),
    mode: ModeFlag = None,
    connect: ConnectFlag = None,
    listen: ListenFlag = None,
    zenoh_config: ZenohConfigFlag = None,
) -> None:
    """Submit a goal TST to the operator service; print the mission id and, with --wait, the plan.

    Example: skyfuse submit examples/motala/goal.json --wait -e tcp/127.0.0.1:7447
    """
    import threading
    import time

    from services.bus.codec import encode_message
    from services.bus.flags import bus_config
    from services.bus.session import BusError, open_session
    from services.common import ConfigError, console
    from services.inputs import InputError, read_tst
    from services.operator import PLANS, STATUSES, SUBMITTED, Submit
    from services.store import MissionState
    from tst.render import render_tree
    from tst.serialization import to_data
    from tst.validate import TSTValidationError, parse_tst

    try:
        goal_tst = read_tst(goal)
    except (InputError, TSTValidationError) as exc:
        fail(str(exc))
    try:
        bus = bus_config(mode, connect, listen, zenoh_config)
    except ConfigError as exc:
        fail(str(exc), code=2)

    out = console()
    deadline = time.monotonic() + timeout
    try:
        with open_session(bus) as session:
            answers = session.ask(
                session.keys.submit(), encode_message(Submit(goal=to_data(goal_tst))), SUBMITTED.decode, timeout
            )
            accepted = [a.value for a in answers if a.value is not None]
            if not accepted:
                reasons = "; ".join(a.error for a in answers if a.error) or "no operator answered"
                fail(f"the operator refused the goal: {reasons}" if answers else f"{reasons} within {timeout:g} s")
            mission = accepted[0].mission
            out.print(f"mission {mission}", markup=False)
            if not wait:
                return

            changed = threading.Condition()
            seen: dict[str, object] = {}

            def keep(name: str):
                def handler(key: str, message) -> None:
                    with changed:
                        seen[name] = message
                        changed.notify_all()

                return handler

            session.subscribe_latest(session.keys.plan(mission), PLANS.decode, keep("plan"))
            session.subscribe_latest(session.keys.status(mission), STATUSES.decode, keep("status"))
            ends = {MissionState.PLANNED, MissionState.FAILED, MissionState.ABORTED, MissionState.DONE}
            printed = None
            with changed:
                while True:
                    status = seen.get("status")
                    if status is not None and status.state != printed:
                        console(stderr=True).print(f"{status.state.value}: {status.message}", markup=False)
                        printed = status.state
                    planned = status is not None and status.state == MissionState.PLANNED
                    if status is not None and status.state in ends and (not planned or "plan" in seen):
                        break
                    left = deadline - time.monotonic()
                    if left <= 0:
                        fail(f"mission {mission}: no plan within {timeout:g} s")
                    changed.wait(min(left, 0.5))
            if status.state not in (MissionState.PLANNED, MissionState.DONE):
                fail(f"mission {mission} {status.state.value}: {status.message}")
            if "plan" in seen:
                out.print(render_tree(parse_tst(seen["plan"].tst)), markup=False)
            out.print(f"mission {mission} {status.state.value}: {status.message}", markup=False)
    except (BusError, ConfigError) as exc:
        fail(str(exc))
