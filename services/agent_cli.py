"""`skyfuse agent`: one agent of a fleet on the bus until Ctrl-C or SIGTERM (issue 12).

Thin: it reads the fleet file, builds the agent's DelegationModule as
`skyfuse plan` does (PlanConfig's coverage settings), and runs an AgentHost
(token, profile, bids, delegations) and a StatePublisher on one session,
closing them all on the way out so the process never hangs at exit.
Flying accepted leaves through a MAVLink bridge and publishing their clouds
is a later part of issue 12; until then the agent's state is its fleet start.
"""

from __future__ import annotations

from pathlib import Path

import typer

from services.bus.flags import ConnectFlag, ListenFlag, ModeFlag, ZenohConfigFlag
from services.cli_help import config_option
from services.common import fail


def agent_command(
    fleet: Path = typer.Option(
        ..., "--fleet", "-f", metavar="FILE", help="Fleet file listing agent profiles (.yaml or .json)."
    ),
    agent_id: str = typer.Option(..., "--id", metavar="ID", help="Which of the fleet's agents this process is."),
    config: Path | None = config_option("PlanConfig"),
    mode: ModeFlag = None,
    connect: ConnectFlag = None,
    listen: ListenFlag = None,
    zenoh_config: ZenohConfigFlag = None,
) -> None:
    """Put one fleet agent on the bus: profile, bids, delegations and its state at 2 Hz, until Ctrl-C or SIGTERM.

    Flying the leaves it accepts through a MAVLink bridge comes in a later step; its state is its fleet start.

    Example: skyfuse agent --fleet examples/motala/fleet.yaml --id rmax0 -m client -e tcp/127.0.0.1:7447
    """
    import signal
    import threading

    from delegation.module import DelegationModule
    from delegation.plan import PlanConfig
    from delegation.profiles import Fleet
    from services.agent_host import AgentHost
    from services.agent_state import STATE_RATE_HZ, StatePublisher, resting_state
    from services.bus.flags import bus_config
    from services.bus.session import BusError, open_session
    from services.common import ConfigError, load_config
    from services.inputs import InputError, read_model

    try:
        fleet_model = read_model(fleet, Fleet)
        plan_config = load_config(PlanConfig, config)
        bus = bus_config(mode, connect, listen, zenoh_config)
    except (InputError, ConfigError) as exc:
        fail(str(exc))
    try:
        profile = fleet_model.get(agent_id)
    except KeyError:
        fail(f"--id {agent_id!r} is not in {fleet}; its agents: {', '.join(a.id for a in fleet_model.agents)}")
    module = DelegationModule(profile, plan_config.coverage)

    stop = threading.Event()
    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, lambda *_: stop.set())  # leave through the `with` blocks, which take it off the bus
    try:
        with (
            open_session(bus) as session,
            AgentHost(session, None, module),
            StatePublisher(session, profile.id, lambda: resting_state(profile)),
        ):
            print(f"agent {profile.id} ready: profile, bids, delegations, state at {STATE_RATE_HZ:g} Hz", flush=True)
            while not stop.wait(0.5):  # a timed wait: the signal handler runs between waits
                pass
    except (BusError, ConfigError) as exc:
        fail(str(exc))
    print(f"agent {profile.id} left the bus", flush=True)
