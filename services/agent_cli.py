"""`skyfuse agent`: one agent of a fleet on the bus until Ctrl-C or SIGTERM (issue 12).

Thin: it reads the fleet file, builds the agent's DelegationModule as
`skyfuse plan` does (PlanConfig's coverage settings, `--plan-config`), and
runs an AgentHost (token, profile, bids, delegations) and a StatePublisher on
one session, closing them all on the way out so the process never hangs at
exit. With `--mavlink URL` an AgentFlight flies the agent's leaves of every
mission's plan through the vehicle there and publishes their clouds, and the
state comes from the flight; without it the agent only bids, and its state is
its fleet start.
"""

from __future__ import annotations

from contextlib import ExitStack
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
    mavlink: str | None = typer.Option(
        None,
        "--mavlink",
        metavar="URL",
        help="The vehicle's MAVLink connection (pymavlink syntax, e.g. udpin:127.0.0.1:14550): fly this agent's "
        "leaves of every mission's plan through it and publish their clouds. Without it the agent only bids.",
    ),
    config: Path | None = config_option("AgentConfig (sensor, chunk_s, seed, pose_source, …; with --mavlink)"),
    plan_config: Path | None = typer.Option(
        None, "--plan-config", metavar="FILE", help="PlanConfig (.yaml/.json): the coverage settings bids use."
    ),
    heartbeat_timeout: float = typer.Option(
        10.0, "--heartbeat-timeout", metavar="S", min=0.1, help="Wall seconds to wait for the vehicle's heartbeat."
    ),
    mode: ModeFlag = None,
    connect: ConnectFlag = None,
    listen: ListenFlag = None,
    zenoh_config: ZenohConfigFlag = None,
) -> None:
    """Put one fleet agent on the bus: profile, bids, delegations and its state at 2 Hz, until Ctrl-C or SIGTERM.

    With --mavlink it flies its leaves of each planned mission through the
    vehicle, one mission at a time, and publishes each cloud chunk on
    clouds/<mission>/<id>/<seq> as it is captured. The mission's status
    `aborted` sends the vehicle home (RTL), as Ctrl-C or SIGTERM do during a
    flight. The sensor is the -c file's `sensor`, else the profile's first.
    The simulated world covers the mission's whole region, its ground at the
    vehicle's home altitude: give a mission's vehicles one home altitude.
    Without --mavlink the agent only bids, and its state is its fleet start.

    Example: skyfuse sitl --mavlink udpout:127.0.0.1:14550 --speedup 10 --home 58.5295,14.9990,100 &
             skyfuse agent --fleet examples/motala/fleet.yaml --id rmax0 --mavlink udpin:127.0.0.1:14550
             -m client -e tcp/127.0.0.1:7447
    """
    import logging
    import os
    import signal
    import threading

    os.environ.setdefault("MAVLINK20", "1")
    from agents.agent import AgentConfig
    from agents.mavlink.bridge import BridgeError
    from agents.mavlink.link import LinkError, parse_connection
    from delegation.module import DelegationModule
    from delegation.plan import PlanConfig
    from delegation.profiles import Fleet
    from services.agent_flight import AgentFlight
    from services.agent_host import AgentHost
    from services.agent_state import STATE_RATE_HZ, StatePublisher, resting_state
    from services.bus.flags import bus_config
    from services.bus.session import BusError, open_session
    from services.common import ConfigError, load_config
    from services.inputs import InputError, read_model

    try:
        fleet_model = read_model(fleet, Fleet)
        plan_settings = load_config(PlanConfig, plan_config)
        agent_config = load_config(AgentConfig, config)
        bus = bus_config(mode, connect, listen, zenoh_config)
        if mavlink is not None:
            parse_connection(mavlink)
    except (InputError, ConfigError, LinkError) as exc:
        fail(str(exc))
    try:
        profile = fleet_model.get(agent_id)
    except KeyError:
        fail(f"--id {agent_id!r} is not in {fleet}; its agents: {', '.join(a.id for a in fleet_model.agents)}")
    module = DelegationModule(profile, plan_settings.coverage)

    # the flights' lines (a leaf queued, flown, failed; a payload refused) on stderr, as `skyfuse serve` logs
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    stop = threading.Event()
    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, lambda *_: stop.set())  # leave through the `with` blocks, which take it off the bus
    try:
        with open_session(bus) as session, ExitStack() as running:
            sample = lambda: resting_state(profile)  # noqa: E731
            flights = ""
            if mavlink is not None:
                flight = running.enter_context(
                    AgentFlight(session, profile, agent_config, mavlink, heartbeat_timeout_s=heartbeat_timeout)
                )
                sample, flights = flight.state, f"flights through {mavlink} ({flight.config.sensor}), "
            running.enter_context(AgentHost(session, None, module))
            running.enter_context(StatePublisher(session, profile.id, sample))
            print(
                f"agent {profile.id} ready: profile, bids, delegations, {flights}state at {STATE_RATE_HZ:g} Hz",
                flush=True,
            )
            while not stop.wait(0.5):  # a timed wait: the signal handler runs between waits
                pass
    except (BusError, ConfigError, BridgeError, LinkError) as exc:
        fail(str(exc))
    print(f"agent {profile.id} left the bus", flush=True)
