"""The Zenoh key space (DESIGN.md, Zenoh key space): every key built from ids, and parsed back.

Keys are built here and nowhere else, so a service never spells a key by
hand and a typo cannot make two processes talk past each other. Ids are
checked on the way in: a `/` would shift every chunk after it, and `*`, `$`,
`#`, `?` are Zenoh's wildcard and selector characters, so an id holding one
would widen a subscription or a query past what was meant.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, TypeVar, get_args

AgentTopic = Literal["alive", "profile", "state", "delegation/bid", "delegation/delegate", "delegation/abort"]
MissionTopic = Literal["goal", "plan", "status", "abort", "corrections"]
MapLayer = Literal["cloud", "dem", "mesh"]

DEFAULT_PREFIX = "skyfuse"
K = TypeVar("K")
_FORBIDDEN = frozenset("/*$#?")
_SUBMIT = "submit"  # missions/submit is a key of its own, so no mission may be called that


class KeyNameError(ValueError):
    """An id that cannot be a key chunk, or a key outside the key space; the message says which and why."""


def check_id(value: str, what: str = "id") -> str:
    """`value` if it can be one chunk of a key, else KeyNameError naming `what` and the bad character."""
    if not isinstance(value, str) or not value:
        raise KeyNameError(f"{what} must be a non-empty string, got {value!r}")
    bad = sorted(_FORBIDDEN.intersection(value))
    if bad:
        raise KeyNameError(f"{what} {value!r} holds {' '.join(repr(c) for c in bad)}; ids may not hold / * $ # ?")
    if value.startswith("@"):  # Zenoh reads a chunk starting with @ as verbatim (the admin space is @/...)
        raise KeyNameError(f"{what} {value!r} starts with '@', which Zenoh reserves")
    return value


def check_prefix(prefix: str) -> str:
    """`prefix` if it is one or more valid chunks joined by `/` (e.g. `skyfuse` or `site-3/skyfuse`)."""
    if not isinstance(prefix, str) or not prefix:
        raise KeyNameError(f"prefix must be a non-empty string, got {prefix!r}")
    for chunk in prefix.split("/"):
        check_id(chunk, f"prefix chunk of {prefix!r}")
    return prefix


@dataclass(frozen=True)
class AgentKey:
    """`agents/<agent>/<topic>`."""

    agent: str
    topic: AgentTopic


@dataclass(frozen=True)
class ServiceKey:
    """`services/<service>/alive`: a service's liveliness token (issue 12: one per agent and per service)."""

    service: str


@dataclass(frozen=True)
class MissionKey:
    """`missions/<mission>/<topic>`."""

    mission: str
    topic: MissionTopic


@dataclass(frozen=True)
class SubmitKey:
    """`missions/submit`, where operators submit goals."""


@dataclass(frozen=True)
class CloudKey:
    """`clouds/<mission>/<agent>/<seq>`: one chunk of one agent's cloud."""

    mission: str
    agent: str
    seq: int


@dataclass(frozen=True)
class RegisteredKey:
    """`registered/<mission>/<agent>/<seq>`: one agent's chunk after registration, for the map service."""

    mission: str
    agent: str
    seq: int


@dataclass(frozen=True)
class MapVersionKey:
    """`maps/<mission>/version`: what the mission's latest map version is, without its data."""

    mission: str


@dataclass(frozen=True)
class MapKey:
    """`maps/<mission>/<layer>`."""

    mission: str
    layer: MapLayer


ParsedKey = AgentKey | ServiceKey | MissionKey | SubmitKey | CloudKey | RegisteredKey | MapKey | MapVersionKey


@dataclass(frozen=True)
class Keys:
    """The key space under one prefix: methods build concrete keys and the wildcards services listen on."""

    prefix: str = DEFAULT_PREFIX

    def __post_init__(self) -> None:
        check_prefix(self.prefix)

    # agents/<id>/...

    def agent(self, agent: str, topic: AgentTopic) -> str:
        """`agents/<agent>/<topic>`."""
        if topic not in get_args(AgentTopic):
            raise KeyNameError(f"unknown agent topic {topic!r}; known: {', '.join(get_args(AgentTopic))}")
        return self._join("agents", check_id(agent, "agent id"), topic)

    def alive(self, agent: str) -> str:
        """The agent's liveliness token."""
        return self.agent(agent, "alive")

    def profile(self, agent: str) -> str:
        """The queryable that answers with the agent's capabilities."""
        return self.agent(agent, "profile")

    def state(self, agent: str) -> str:
        """The agent's telemetry."""
        return self.agent(agent, "state")

    def bid(self, agent: str) -> str:
        """The agent's call-for-proposals queryable."""
        return self.agent(agent, "delegation/bid")

    def delegate(self, agent: str) -> str:
        """The queryable an award goes to."""
        return self.agent(agent, "delegation/delegate")

    def abort_delegation(self, agent: str) -> str:
        """The queryable that withdraws a delegation."""
        return self.agent(agent, "delegation/abort")

    def every_agent(self, topic: AgentTopic) -> str:
        """`agents/*/<topic>`: an auction's `get` on every bid queryable, or a watch on every token."""
        if topic not in get_args(AgentTopic):
            raise KeyNameError(f"unknown agent topic {topic!r}; known: {', '.join(get_args(AgentTopic))}")
        return self._join("agents", "*", topic)

    # services/<name>/alive

    def service_alive(self, service: str) -> str:
        """The liveliness token of a service (operator, delegation, registration, maps), one per process."""
        return self._join("services", check_id(service, "service name"), "alive")

    def every_service_alive(self) -> str:
        """`services/*/alive`: every service's token."""
        return self._join("services", "*", "alive")

    # missions/...

    def submit(self) -> str:
        """`missions/submit`: the operator's queryable for goals."""
        return self._join("missions", _SUBMIT)

    def mission(self, mission: str, topic: MissionTopic) -> str:
        """`missions/<mission>/<topic>`."""
        if topic not in get_args(MissionTopic):
            raise KeyNameError(f"unknown mission topic {topic!r}; known: {', '.join(get_args(MissionTopic))}")
        return self._join("missions", check_mission_id(mission), topic)

    def every_mission(self, topic: MissionTopic) -> str:
        """`missions/*/<topic>`: one queryable for every mission's abort, a watch on every status."""
        if topic not in get_args(MissionTopic):
            raise KeyNameError(f"unknown mission topic {topic!r}; known: {', '.join(get_args(MissionTopic))}")
        return self._join("missions", "*", topic)

    def goal(self, mission: str) -> str:
        """The mission's goal TST."""
        return self.mission(mission, "goal")

    def plan(self, mission: str) -> str:
        """The mission's plan TST."""
        return self.mission(mission, "plan")

    def status(self, mission: str) -> str:
        """The mission's status."""
        return self.mission(mission, "status")

    def abort(self, mission: str) -> str:
        """The queryable that aborts the mission."""
        return self.mission(mission, "abort")

    # clouds/<mid>/<agent>/<seq>

    def cloud(self, mission: str, agent: str, seq: int) -> str:
        """One chunk of one agent's cloud; `seq` counts up from 0 per agent and mission."""
        if isinstance(seq, bool) or not isinstance(seq, int) or seq < 0:
            raise KeyNameError(f"cloud seq must be an integer ≥ 0, got {seq!r}")
        return self._join("clouds", check_mission_id(mission), check_id(agent, "agent id"), str(seq))

    def clouds(self, mission: str | None = None, agent: str | None = None) -> str:
        """The wildcard over clouds: every mission's, one mission's, or one agent's in one mission."""
        if agent is not None and mission is None:
            raise KeyNameError("clouds of an agent are per mission; give the mission too")
        if mission is None:
            return self._join("clouds", "**")
        if agent is None:
            return self._join("clouds", check_mission_id(mission), "**")
        return self._join("clouds", check_mission_id(mission), check_id(agent, "agent id"), "*")

    def corrections(self, mission: str) -> str:
        """The registration service's per-agent correction transforms of the mission."""
        return self.mission(mission, "corrections")

    # registered/<mid>/<agent>/<seq>

    def registered(self, mission: str, agent: str, seq: int) -> str:
        """A cloud chunk after registration (the agent's correction applied): the same seq as the agent's chunk."""
        if isinstance(seq, bool) or not isinstance(seq, int) or seq < 0:
            raise KeyNameError(f"registered seq must be an integer ≥ 0, got {seq!r}")
        return self._join("registered", check_mission_id(mission), check_id(agent, "agent id"), str(seq))

    def every_registered(self, mission: str | None = None) -> str:
        """Every registered chunk, of every mission or of one."""
        if mission is None:
            return self._join("registered", "**")
        return self._join("registered", check_mission_id(mission), "**")

    # maps/<mid>/<layer>

    def map(self, mission: str, layer: MapLayer) -> str:
        """A map layer of the mission, published on every new version."""
        if layer not in get_args(MapLayer):
            raise KeyNameError(f"unknown map layer {layer!r}; known: {', '.join(get_args(MapLayer))}")
        return self._join("maps", check_mission_id(mission), layer)

    def maps(self, mission: str) -> str:
        """Every layer of the mission's map."""
        return self._join("maps", check_mission_id(mission), "*")

    def every_map(self, layer: MapLayer) -> str:
        """`maps/*/<layer>`: one queryable for that layer of every mission's map."""
        if layer not in get_args(MapLayer):
            raise KeyNameError(f"unknown map layer {layer!r}; known: {', '.join(get_args(MapLayer))}")
        return self._join("maps", "*", layer)

    def map_version(self, mission: str) -> str:
        """The queryable that answers the mission's latest map version (number, final, points), not its data."""
        return self._join("maps", check_mission_id(mission), "version")

    def every_map_version(self) -> str:
        """`maps/*/version`: one query for every mission's latest map version."""
        return self._join("maps", "*", "version")

    # parsing

    def parse(self, key: str) -> ParsedKey:
        """What a concrete key names (agent, mission, seq, ...), or KeyNameError saying why it is not ours."""
        rest = self._relative(key)
        parts = rest.split("/")
        head, tail = parts[0], parts[1:]
        try:
            if head == "agents" and len(tail) >= 2:
                topic = "/".join(tail[1:])
                if topic in get_args(AgentTopic):
                    return AgentKey(check_id(tail[0], "agent id"), topic)  # type: ignore[arg-type]
            elif head == "services" and len(tail) == 2 and tail[1] == "alive":
                return ServiceKey(check_id(tail[0], "service name"))
            elif head == "missions" and tail == [_SUBMIT]:
                return SubmitKey()
            elif head == "missions" and len(tail) == 2 and tail[1] in get_args(MissionTopic):
                return MissionKey(check_mission_id(tail[0]), tail[1])  # type: ignore[arg-type]
            elif head == "clouds" and len(tail) == 3:
                return CloudKey(check_mission_id(tail[0]), check_id(tail[1], "agent id"), _seq(tail[2]))
            elif head == "registered" and len(tail) == 3:
                return RegisteredKey(check_mission_id(tail[0]), check_id(tail[1], "agent id"), _seq(tail[2]))
            elif head == "maps" and tail[1:] == ["version"]:
                return MapVersionKey(check_mission_id(tail[0]))
            elif head == "maps" and len(tail) == 2 and tail[1] in get_args(MapLayer):
                return MapKey(check_mission_id(tail[0]), tail[1])  # type: ignore[arg-type]
        except KeyNameError as exc:
            raise KeyNameError(f"key {key!r}: {exc}") from None
        raise KeyNameError(f"key {key!r} is not in the key space under {self.prefix!r}")

    def parse_as(self, key: str, kind: type[K] | tuple[type, ...], what: str) -> K:
        """`parse(key)` if it is a `kind` key; else KeyNameError saying the key is not `what` (e.g. "a map layer's")."""
        parsed = self.parse(key)
        if not isinstance(parsed, kind):
            raise KeyNameError(f"key {key!r} is not {what} key")
        return parsed  # type: ignore[return-value]

    def parse_cloud(self, key: str) -> CloudKey:
        """The mission, agent and seq of a cloud chunk's key."""
        return self.parse_as(key, CloudKey, "a cloud chunk's (clouds/<mission>/<agent>/<seq>)")

    def parse_registered(self, key: str) -> RegisteredKey:
        """The mission, agent and seq of a registered chunk's key."""
        return self.parse_as(key, RegisteredKey, "a registered chunk's (registered/<mission>/<agent>/<seq>)")

    def _relative(self, key: str) -> str:
        start = self.prefix + "/"
        if not isinstance(key, str) or not key.startswith(start) or len(key) == len(start):
            raise KeyNameError(f"key {key!r} is not under the prefix {self.prefix!r}")
        return key[len(start) :]

    def _join(self, *chunks: str) -> str:
        return "/".join((self.prefix, *chunks))


def check_mission_id(mission: str) -> str:
    """`mission` if it can be a mission id: a key chunk, and not `submit` (missions/submit is the queryable)."""
    check_id(mission, "mission id")
    if mission == _SUBMIT:
        raise KeyNameError(f"mission id {_SUBMIT!r} is reserved: missions/{_SUBMIT} is the submit queryable")
    return mission


def _seq(text: str) -> int:
    if not (text.isascii() and text.isdigit()) or (len(text) > 1 and text.startswith("0")):
        raise KeyNameError(f"cloud seq {text!r} is not an integer ≥ 0 written without leading zeros")
    return int(text)
