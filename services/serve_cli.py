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

DEFAULT_STORE = Path("skyfuse-missions.db")
SERVE_EXIT_CODES = (
    "Exit codes: 0 stopped by Ctrl-C or SIGTERM, 1 bad input (a store or a session that cannot open), 2 bad usage."
)


class Role(str, enum.Enum):
    """What a `serve` process runs."""

    router = "router"
    operator = "operator"
    delegation = "delegation"
    registration = "registration"
    maps = "maps"
    all = "all"


def serve_command(
    roles: list[Role] = typer.Argument(
        ...,
        metavar="ROLE…",
        help="router, operator, delegation, registration, maps or all. Each may run in its own process, on its own "
        "machine; the roles of one process share its session.",
    ),
    store: Path | None = typer.Option(
        None,
        "--store",
        metavar="FILE",
        help=f"The mission store (SQLite) of the operator, default {DEFAULT_STORE}; registration keeps its "
        "corrections and maps its versions in the operator's store, or alone in this one when it is given.",
    ),
    registration_config: Path | None = typer.Option(
        None,
        "--registration-config",
        metavar="FILE",
        help="The registration's RegistrationServiceConfig (.yaml/.json): method, thresholds, reference cloud.",
    ),
    maps_config: Path | None = typer.Option(
        None,
        "--maps-config",
        metavar="FILE",
        help="The maps role's MapsServiceConfig (.yaml/.json): publish interval, final grace, fusion, terrain.",
    ),
    ros2: bool = typer.Option(
        False,
        "--ros2",
        help="The maps role also publishes each version for ROS 2 robots on rmw_zenoh, no bridge: /skyfuse/map "
        "(nav_msgs/OccupancyGrid) and /skyfuse/cloud (sensor_msgs/PointCloud2) in frame map.",
    ),
    ros2_domain: int = typer.Option(0, "--ros2-domain", min=0, max=232, metavar="N", help="The ROS_DOMAIN_ID."),
    mode: ModeFlag = None,
    connect: ConnectFlag = None,
    listen: ListenFlag = None,
    zenoh_config: ZenohConfigFlag = None,
) -> None:
    """Run services on the bus until Ctrl-C or SIGTERM; `all` is every role around an embedded router.

    Example: skyfuse serve all --store missions.db -l tcp/0.0.0.0:7447

    Example: skyfuse serve registration -e tcp/10.0.0.1:7447 --registration-config registration.yaml
    """
    if ros2 and not {Role.maps, Role.all} & set(roles):
        fail("--ros2 publishes the maps role's versions; serve maps (or all) with it", code=2)
    from services.bus.flags import bus_config
    from services.bus.session import BusError, Mode, open_session
    from services.common import ConfigError, console, load_config
    from services.delegation_service import DelegationService
    from services.operator import OperatorService
    from services.store import MissionStore, StoreError

    wanted = set(roles)
    if Role.all in wanted:
        wanted = {Role.router, Role.operator, Role.delegation, Role.registration, Role.maps}
    if Role.router in wanted and mode not in (None, Mode.router):
        fail(f"the router role runs a Zenoh router; --mode {mode.value} contradicts it", code=2)
    if Role.router in wanted:
        mode = Mode.router
    try:
        bus = bus_config(mode, connect, listen, zenoh_config)
        if Role.registration in wanted:
            from services.registration_service import RegistrationServiceConfig

            registering = load_config(RegistrationServiceConfig, registration_config)
        if Role.maps in wanted:
            from services.maps_service import MapsServiceConfig

            mapping = load_config(MapsServiceConfig, maps_config)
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
            if Role.delegation in wanted:
                running.enter_context(DelegationService(session))
            if Role.operator in wanted:
                missions = running.enter_context(MissionStore(store or DEFAULT_STORE))
                running.enter_context(OperatorService(session, missions))
            if missions is None and store is not None and wanted & {Role.registration, Role.maps}:
                missions = running.enter_context(MissionStore(store))  # alone, they keep records only when asked
            if Role.registration in wanted:
                from services.registration_service import RegistrationService

                running.enter_context(RegistrationService(session, registering, missions))
            if Role.maps in wanted:
                from services.maps_service import MapsService

                listeners = []
                if ros2:
                    from services.ros2.publisher import Ros2MapPublisher

                    listeners.append(running.enter_context(Ros2MapPublisher(session, ros2_domain)).publish)
                running.enter_context(MapsService(session, mapping, store=missions, listeners=listeners))
            where = ", ".join(bus.listen) or ", ".join(bus.connect) or "scouting"
            console().print(f"serving {names} on {where}", markup=False)
            while not stop.wait(0.5):  # a timed wait, so the signal handler runs promptly
                pass
    except (BusError, StoreError, ConfigError) as exc:
        fail(str(exc))
    console(stderr=True).print(f"stopped {names}", markup=False)
