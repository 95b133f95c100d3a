"""`skyfuse status`: who is on the bus (issue 12): agents with their profile and latest state, services, missions.

One look, not a watch: it joins the bus, waits until it reaches a router
or a peer, then asks. Agents are the liveliness tokens on `agents/*/alive`,
their profiles one query on `agents/*/profile`, their states what
`agents/*/state` brings within one state period or two: position and
battery in the table, then a line per agent for its leaf (leaf state,
mission, leaf, progress, chunks, points, message). Services are the
tokens on `services/*/alive`. Missions are the latest `missions/*/status`
each operator keeps (a latest publisher's cache), shown only when an
operator's token is up; any control message there is shown by its `state`
and `message` fields, so this command need not import the operator. With a
maps service up (`services/maps/alive`), each mission's latest map version
is one query on `maps/<mid>/version`.
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import TYPE_CHECKING, Any

import typer

from services.bus.flags import ConnectFlag, ListenFlag, ModeFlag, ZenohConfigFlag

if TYPE_CHECKING:
    from rich.console import Console

    from delegation.profiles import AgentProfile
    from services.agent_state import AgentState
    from services.bus.codec import Payload
    from services.bus.keys import Keys, ParsedKey
    from services.bus.session import Bus

OPERATOR = "operator"  # the service name the operator's token is under: services/operator/alive


@dataclass
class AgentRow:
    id: str
    profile: AgentProfile | None = None  # None when its profile did not come
    state: AgentState | None = None  # None when none came in time


@dataclass
class Snapshot:
    """What the bus showed: missions None when no operator is up to ask."""

    agents: list[AgentRow] = field(default_factory=list)
    services: list[str] = field(default_factory=list)
    missions: dict[str, dict] | None = None
    taken: datetime = field(default_factory=lambda: datetime.now(UTC))
    maps: dict[str, dict] = field(default_factory=dict)  # mission → its latest map version's meta, when one is up


def reachable(bus: Bus, timeout_s: float) -> bool:
    """Whether the session reaches a router or a peer within `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while not (bus.session.info.routers_zid() or bus.session.info.peers_zid()):
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.05)
    return True


def take_snapshot(bus: Bus, timeout_s: float, state_wait_s: float) -> Snapshot:
    """Agents with profiles and states, services and (with an operator) missions, each query within `timeout_s`."""
    from services.agent_host import ProfileMessage
    from services.agent_state import STATES
    from services.bus.codec import Messages
    from services.bus.keys import AgentKey, MissionKey, ServiceKey
    from services.delegation_host import ZenohBroker

    keys = bus.keys
    states: dict[str, AgentState] = {}
    lock = threading.Lock()

    def on_state(key: str, state: AgentState) -> None:
        with lock:
            states[state.agent] = state

    missions: dict[str, dict] = {}

    def on_mission(key: str, status: dict) -> None:
        parsed = _parse(keys, key)
        if isinstance(parsed, MissionKey):
            with lock:
                missions[parsed.mission] = status

    # First, so that states and the operators' cached statuses come while we ask.
    bus.subscribe(keys.every_agent("state"), STATES.decode, on_state)
    bus.subscribe_latest(keys.every_mission("status"), _any_message, on_mission)
    started = time.monotonic()
    agents = [AgentRow(agent) for agent in ZenohBroker(bus, timeout_s=timeout_s).agent_ids()]
    profiles = {}
    for answer in bus.ask(keys.every_agent("profile"), None, Messages(ProfileMessage).decode, timeout_s):
        parsed = _parse(keys, answer.key)
        if answer.value is not None and isinstance(parsed, AgentKey):
            profiles[parsed.agent] = answer.value.profile
    services = sorted(
        parsed.service
        for key in _alive(bus, keys.every_service_alive(), timeout_s)
        if isinstance(parsed := _parse(keys, key), ServiceKey)
    )
    operator = OPERATOR in services
    deadline = started + state_wait_s
    while time.monotonic() < deadline:
        with lock:
            if not operator and all(row.id in states for row in agents):
                break  # with an operator, wait it out: nothing says how many missions it keeps
        time.sleep(0.05)
    with lock:
        for row in agents:
            row.profile, row.state = profiles.get(row.id), states.get(row.id)
        known = dict(missions) if operator else None
    maps = _map_versions(bus, sorted(known or ()), timeout_s) if "maps" in services else {}
    return Snapshot(agents, services, known, maps=maps)


def print_snapshot(snapshot: Snapshot, out: Console) -> None:
    """The agents as a table, then the services and missions."""
    from rich import box
    from rich.table import Table

    table = Table(title=f"agents alive: {len(snapshot.agents)}", box=box.SIMPLE_HEAD)
    columns = ("agent", "platform", "sensors", "lon", "lat", "alt m", "position from", "state age s", "leaf", "battery")
    for column in columns:
        table.add_column(
            column, justify="left" if column in ("agent", "platform", "sensors", "position from") else "right"
        )
    for row in snapshot.agents:
        profile, state = row.profile, row.state
        platform = profile.platform if profile else "?"
        sensors = ", ".join(s.type for s in profile.sensors) if profile else "?"
        if state is None:
            table.add_row(row.id, platform, sensors, "", "", "", "no state yet", "", "", "")
            continue
        position = state.position
        table.add_row(
            row.id,
            platform,
            sensors,
            f"{position.lon:.5f}",
            f"{position.lat:.5f}",
            "unknown" if position.alt_m is None else f"{position.alt_m:.1f}",
            state.source,
            f"{(snapshot.taken - state.time).total_seconds():.1f}",
            "none" if state.leaf_progress is None else f"{state.leaf_progress:.0%}",
            "unknown" if state.battery_fraction is None else f"{state.battery_fraction:.0%}",
        )
    out.print(table)
    for row in snapshot.agents:
        if row.state is not None:
            out.print(f"agent {row.id}: {leaf_line(row.state)}", markup=False)  # an agent's message may hold [brackets]
    out.print("services alive: " + (", ".join(snapshot.services) if snapshot.services else "none"), markup=False)
    if snapshot.missions is None:
        out.print("missions: not shown, no operator on the bus (services/operator/alive)")
    elif not snapshot.missions:
        out.print("missions: none")
    else:
        for mission, status in sorted(snapshot.missions.items()):
            message = status.get("message")
            line = f"mission {mission}: {status.get('state', status['kind'])}" + (f", {message}" if message else "")
            out.print(line, markup=False)  # an operator's reason may hold [brackets]
            if (version := snapshot.maps.get(mission)) is not None:
                final = ", final" if version.get("final") else ""
                out.print(f"  map version {version.get('map_version')}{final}, {version.get('points', 0):,} points")


def leaf_line(state: AgentState) -> str:
    """Where the agent's leaf stands: its state, the mission and leaf, how far along, what it published, why."""
    if state.mission is None and state.leaf is None and state.leaf_state == "idle":
        line = "idle, no leaf yet"
    else:
        line = f"{state.leaf_state}, mission {state.mission or '?'}, leaf {state.leaf or '?'}"
        if state.leaf_progress is not None:
            line += f", {state.leaf_progress:.0%}"
        line += f", {state.chunks} chunks, {state.points} points"
    return line + (f": {state.message}" if state.message else "")


def status_command(
    timeout: float = typer.Option(
        3.0, "--timeout", metavar="S", min=0.1, help="Seconds to reach the bus, and for each query."
    ),
    mode: ModeFlag = None,
    connect: ConnectFlag = None,
    listen: ListenFlag = None,
    zenoh_config: ZenohConfigFlag = None,
) -> None:
    """Show who is on the bus: agents alive with their profile and latest state, services, missions, map versions.

    Each agent's leaf: flying, done or failed, for which mission, how far, its chunks and points.
    Services are their tokens (services/operator/alive, services/delegation/alive, ...). Missions are shown when an operator is up to ask (services/operator/alive), each with its latest map version when a maps service has one (maps/<mid>/version).

    Example: skyfuse status -m client -e tcp/127.0.0.1:7447
    """
    from services.agent_state import STATE_RATE_HZ
    from services.bus.flags import bus_config
    from services.bus.session import BusError, open_session
    from services.common import ConfigError, console, fail

    try:
        bus = bus_config(mode, connect, listen, zenoh_config)
    except ConfigError as exc:
        fail(str(exc))
    where = ", ".join(bus.connect) if bus.connect else "none given, scouting"
    try:
        with open_session(bus) as session:
            if not reachable(session, timeout):
                fail(f"no Zenoh router or peer reachable within {timeout:g} s (endpoints: {where})")
            snapshot = take_snapshot(session, timeout, min(timeout, 2.5 / STATE_RATE_HZ))
    except (BusError, ConfigError) as exc:
        fail(str(exc))
    print_snapshot(snapshot, console())


def _parse(keys: Keys, key: str | None) -> ParsedKey | None:
    from services.bus.keys import KeyNameError

    try:
        return None if key is None else keys.parse(key)
    except KeyNameError:
        return None


def _map_versions(bus: Bus, missions: list[str], timeout_s: float) -> dict[str, dict]:
    """Each mission's latest map version (`maps/<mid>/version`), for those the maps service has one of."""
    versions = {}
    for mission in missions:
        for answer in bus.ask(bus.keys.map_version(mission), None, _any_message, timeout_s):
            if answer.value is not None:
                versions[mission] = answer.value
    return versions


def _alive(bus: Bus, key: str, timeout_s: float) -> list[str]:
    return [str(reply.ok.key_expr) for reply in bus.session.liveliness().get(key, timeout=timeout_s) if reply.ok]


def _any_message(payload: Payload, encoding: Any = None) -> dict:
    """Any control message, as its JSON object: the operator's status model is not settled yet."""
    from services.bus.codec import JSON_ENCODING, MAX_CONTROL_BYTES, PayloadError

    raw = payload.to_bytes() if hasattr(payload, "to_bytes") else bytes(payload)
    if len(raw) > MAX_CONTROL_BYTES or (encoding is not None and str(encoding) != str(JSON_ENCODING)):
        raise PayloadError("not a control message")
    try:
        data = json.loads(raw)
    except ValueError as exc:
        raise PayloadError(f"not JSON: {exc}") from None
    if not isinstance(data, dict) or not isinstance(data.get("kind"), str):
        raise PayloadError("not a control message: no kind")
    return data
