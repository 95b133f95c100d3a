"""`skyfuse submit GOAL [--wait]`: the operator's client; a goal out, the mission id back, and with --wait the
mission followed to its end (issue 12).

With --wait it subscribes (latest) to the mission's status and plan, and to
every agent's state: each status goes to stderr as it changes, the plan tree
to stdout once planned, then one progress bar per leaf agent (its
leaf_progress for this mission, and the chunks and points it has published)
until the mission is done, fails or is aborted. Heavy modules are imported
inside the command so that `--help` is instant.
"""

from __future__ import annotations

import enum
from pathlib import Path

import typer

from services.bus.flags import ConnectFlag, ListenFlag, ModeFlag, ZenohConfigFlag
from services.common import fail

SUBMIT_EXIT_CODES = (
    "Exit codes: 0 submitted (with --wait: the mission done, or planned with --until planned), 1 bad input, a "
    "rejected goal, a failed or aborted mission, or no answer or end within --timeout, 2 bad usage, 130 Ctrl-C "
    "while waiting (the mission goes on)."
)


class Until(str, enum.Enum):
    """How far --wait follows the mission."""

    planned = "planned"
    done = "done"


def submit_command(
    goal: Path = typer.Argument(..., metavar="GOAL", help="Goal TST (.json or .yaml)."),
    wait: bool = typer.Option(
        False, "--wait", help="Follow the mission: print its plan tree, then a progress bar per agent, to its end."
    ),
    until: Until = typer.Option(
        Until.done, "--until", help="With --wait: follow until the mission is done, or only until it is planned."
    ),
    timeout: float = typer.Option(
        120.0,
        "--timeout",
        metavar="S",
        min=0.1,
        help="Seconds to wait for the operator's answer, and with --wait for the mission's end (or plan).",
    ),
    mode: ModeFlag = None,
    connect: ConnectFlag = None,
    listen: ListenFlag = None,
    zenoh_config: ZenohConfigFlag = None,
) -> None:
    """Submit a goal TST to the operator service; print the mission id and, with --wait, follow it to its end.

    Example: skyfuse submit examples/motala/goal.json --wait --timeout 3600 -e tcp/127.0.0.1:7447
    """
    import time

    from services.bus.codec import encode_message
    from services.bus.flags import bus_config
    from services.bus.session import BusError, open_session
    from services.common import ConfigError, console
    from services.inputs import InputError, read_tst
    from services.operator import SUBMITTED, Submit
    from tst.serialization import to_data
    from tst.validate import TSTValidationError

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
            if wait:
                try:
                    _follow(session, mission, until, deadline, timeout)
                except KeyboardInterrupt:
                    fail(f"stopped waiting for mission {mission}; it goes on (skyfuse status shows it)", code=130)
    except (BusError, ConfigError) as exc:
        fail(str(exc))


def _follow(session, mission: str, until: Until, deadline: float, timeout: float) -> None:
    """Print the statuses, the plan tree, and the agents' progress until the mission ends; fail unless done."""
    import threading
    import time

    from rich.progress import BarColumn, Progress, TaskProgressColumn, TextColumn, TimeElapsedColumn

    from services.agent_state import STATES
    from services.common import console
    from services.operator import STATUSES, leaf_agents, plans_only
    from services.store import MissionState
    from tst.render import render_tree
    from tst.validate import parse_tst

    changed = threading.Condition()
    seen: dict[str, object] = {}
    states: dict[str, object] = {}

    statuses: list = []  # every one heard, in order: the loop may wake after several came

    def keep(name: str):
        def handler(key: str, message) -> None:
            if message is None:
                return  # a delegation failure on the plan key: the status says it
            with changed:
                seen[name] = message
                if name == "status" and (not statuses or statuses[-1] != message):
                    statuses.append(message)
                changed.notify_all()

        return handler

    def keep_state(key: str, state) -> None:
        if state.mission == mission:
            with changed:
                states[state.agent] = state
                changed.notify_all()

    session.subscribe(session.keys.every_agent("state"), STATES.decode, keep_state)
    session.subscribe_latest(session.keys.plan(mission), plans_only, keep("plan"))
    session.subscribe_latest(session.keys.status(mission), STATUSES.decode, keep("status"))
    out, err = console(), console(stderr=True)
    ends = {MissionState.DONE, MissionState.FAILED, MissionState.ABORTED}
    if until == Until.planned:
        ends.add(MissionState.PLANNED)
    printed = 0
    tree_shown = False
    progress: Progress | None = None
    bars: dict[str, int] = {}
    try:
        with changed:
            while True:
                status = seen.get("status")
                for heard in statuses[printed:]:
                    (progress.console if progress is not None else err).print(
                        f"{heard.state.value}: {heard.message}", markup=False
                    )
                printed = len(statuses)
                plan = seen.get("plan")
                if not tree_shown and plan is not None:
                    tree, tree_shown = parse_tst(plan.tst), True
                    out.print(render_tree(tree), markup=False)
                    if until == Until.done:
                        progress = Progress(
                            TextColumn("[bold]{task.fields[agent]}[/] {task.description}"),
                            BarColumn(),
                            TaskProgressColumn(),
                            TextColumn("{task.fields[chunks]} chunks · {task.fields[points]} points"),
                            TimeElapsedColumn(),
                            console=err,
                        )
                        progress.start()
                        for agent in leaf_agents(tree):
                            bars[agent] = progress.add_task("waiting", total=1.0, agent=agent, chunks=0, points=0)
                if progress is not None:
                    for agent, state in states.items():
                        if agent in bars:
                            progress.update(
                                bars[agent],
                                completed=state.leaf_progress or 0.0,
                                description=state.leaf_state,
                                chunks=state.chunks,
                                points=state.points,
                            )
                if status is not None and status.state in ends and (status.state != MissionState.PLANNED or plan):
                    break
                left = deadline - time.monotonic()
                if left <= 0:
                    what = "plan" if until == Until.planned else "end"
                    state = f" (it is {status.state.value})" if status is not None else ""
                    fail(f"mission {mission}: no {what} within {timeout:g} s{state}")
                changed.wait(min(left, 0.5))
    finally:
        if progress is not None:
            progress.stop()
    if status.state not in (MissionState.PLANNED, MissionState.DONE):
        fail(f"mission {mission} {status.state.value}: {status.message}")
    out.print(f"mission {mission} {status.state.value}: {status.message}", markup=False)
