"""`skyfuse abort MISSION [--reason TEXT]`: the operator's abort, a query on `missions/<mid>/abort` (issue 12).

The operator marks the mission aborted and answers with its status; agents
flying it see the status and return to launch.
"""

from __future__ import annotations

import typer

from services.bus.flags import ConnectFlag, ListenFlag, ModeFlag, ZenohConfigFlag
from services.common import fail

ABORT_EXIT_CODES = (
    "Exit codes: 0 aborted, 1 refused (an unknown mission, one already ended) or no operator answered within "
    "--timeout, 2 bad usage."
)


def abort_command(
    mission: str = typer.Argument(..., metavar="MISSION", help="The mission id, as submit printed it."),
    reason: str = typer.Option("aborted by the operator", "--reason", metavar="TEXT", help="Why, for the record."),
    timeout: float = typer.Option(10.0, "--timeout", metavar="S", min=0.1, help="Seconds to wait for the operator."),
    mode: ModeFlag = None,
    connect: ConnectFlag = None,
    listen: ListenFlag = None,
    zenoh_config: ZenohConfigFlag = None,
) -> None:
    """Abort a mission: the operator marks it aborted and the agents flying it return to launch.

    Example: skyfuse abort 5aa372fba56b --reason "weather" -e tcp/127.0.0.1:7447
    """
    from services.bus.codec import encode_message
    from services.bus.flags import bus_config
    from services.bus.keys import KeyNameError
    from services.bus.session import BusError, open_session
    from services.common import ConfigError, console
    from services.operator import STATUSES, Abort

    try:
        bus = bus_config(mode, connect, listen, zenoh_config)
        request = encode_message(Abort(reason=reason))
    except (ConfigError, ValueError) as exc:
        fail(str(exc), code=2)
    try:
        with open_session(bus) as session:
            answers = session.ask(session.keys.abort(mission), request, STATUSES.decode, timeout)
    except KeyNameError as exc:
        fail(str(exc), code=2)
    except (BusError, ConfigError) as exc:
        fail(str(exc))
    done = [a.value for a in answers if a.value is not None]
    if not done:
        errors = "; ".join(a.error for a in answers if a.error)
        fail(f"the operator refused: {errors}" if errors else f"no operator answered within {timeout:g} s")
    console().print(f"mission {done[0].mission} {done[0].state.value}: {done[0].message}", markup=False)
