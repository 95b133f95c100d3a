"""`skyfuse serve ROLE…`: the services of one process on one session, until Ctrl-C or SIGTERM (issue 12).

Heavy modules are imported inside the command so that `--help` is instant.
"""

from __future__ import annotations

import enum
import logging
import signal
import threading
from contextlib import ExitStack
from pathlib import Path

import typer

from services.bus.flags import ConnectFlag, ListenFlag, ModeFlag, ZenohConfigFlag
from services.common import fail

SERVE_EXIT_CODES = (
    "Exit codes: 0 stopped by Ctrl-C or SIGTERM, 1 bad input (a store or a session that cannot open), 2 bad usage."
)


class Role(str, enum.Enum):
    """What a `serve` process runs."""

    router = "router"
    operator = "operator"
    delegation = "delegation"
    registration = "registration"
    all = "all"


def serve_command(
    roles: list[Role] = typer.Argument(
        ...,
        metavar="ROLE…",
        help="router, operator, delegation, registration or all. Delegation runs inside the operator for now: "
        "delegation alone is the operator.",
    ),
    store: Path | None = typer.Option(
        None,
        "--store",
        metavar="FILE",
        help="The mission store (SQLite) of the operator (default skyfuse-missions.db); registration stores its "
        "corrections there when given one or beside an operator.",
    ),
    registration_config: Path | None = typer.Option(
        None,
        "--registration-config",
        metavar="FILE",
        help="The registration's RegistrationServiceConfig (.yaml/.json): method, thresholds, reference cloud.",
    ),
    mode: ModeFlag = None,
    connect: ConnectFlag = None,
    listen: ListenFlag = None,
    zenoh_config: ZenohConfigFlag = None,
) -> None:
    """Run services on the bus until Ctrl-C or SIGTERM; `all` is every role around an embedded router.

    Example: skyfuse serve all --store missions.db -l tcp/0.0.0.0:7447

    Example: skyfuse serve registration -e tcp/10.0.0.1:7447 --registration-config registration.yaml
    """
    from services.bus.flags import bus_config
    from services.bus.session import BusError, Mode, open_session
    from services.common import ConfigError, console, load_config
    from services.operator import OperatorService
    from services.store import MissionStore, StoreError

    wanted = set(roles)
    if Role.all in wanted:
        wanted = {Role.router, Role.operator, Role.delegation, Role.registration}
    if Role.router in wanted and mode not in (None, Mode.router):
        fail(f"the router role runs a Zenoh router; --mode {mode.value} contradicts it", code=2)
    if Role.router in wanted:
        mode = Mode.router
    try:
        bus = bus_config(mode, connect, listen, zenoh_config)
        if Role.registration in wanted:
            from services.registration_service import RegistrationServiceConfig

            registering = load_config(RegistrationServiceConfig, registration_config)
    except ConfigError as exc:
        fail(str(exc), code=2)

    # The services say what they refuse and why (a bad payload, a failed mission) in log lines, on stderr.
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    stop = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stop.set())
    names = ", ".join(r.value for r in Role if r in wanted)
    try:
        with ExitStack() as running:
            session = running.enter_context(open_session(bus))
            missions = None
            if wanted & {Role.operator, Role.delegation}:
                missions = running.enter_context(MissionStore(store or Path("skyfuse-missions.db")))
                running.enter_context(OperatorService(session, missions))
            if Role.registration in wanted:
                from services.registration_service import RegistrationService

                if missions is None and store is not None:
                    missions = running.enter_context(MissionStore(store))
                running.enter_context(RegistrationService(session, registering, missions))
            where = ", ".join(bus.listen) or ", ".join(bus.connect) or "scouting"
            console().print(f"serving {names} on {where}", markup=False)
            while not stop.wait(0.5):  # a timed wait, so the signal handler runs promptly
                pass
    except (BusError, StoreError, ConfigError) as exc:
        fail(str(exc))
    console(stderr=True).print(f"stopped {names}", markup=False)
