"""What the demo hears of one mission on the bus: statuses, plan, agents' tracks, their clouds, corrections.

The demo is a Zenoh client like any operator's tool: it learns everything it
reports from the bus, not from the other processes' files. `MissionRecorder`
subscribes to the mission's status, plan and corrections (latest first), to
every agent's state (the flown track, each leaf's start and end), and to the
mission's chunks before (`clouds/<mid>/**`) and after registration
(`registered/<mid>/**`), keeping each agent's clouds for the products. Every
event goes on a timeline, in seconds since the recorder started.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from datetime import datetime

from mapping.cloud import PointCloud
from services.agent_state import STATES, AgentState
from services.bus.chunks import Chunk, decode_chunk
from services.bus.session import Bus
from services.operator import STATUSES, PlanMessage, Status, plans_only
from services.registration_service import CORRECTIONS, CorrectionsMessage
from services.store import MissionState

ENDED = (MissionState.DONE, MissionState.FAILED, MissionState.ABORTED)


@dataclass(frozen=True)
class TimelineEvent:
    t_s: float  # seconds since the recorder started (the submit)
    kind: str  # delegation, leaf-start, leaf-done, map-version, mission
    agent: str | None
    text: str

    def as_dict(self) -> dict:
        return {"t_s": round(self.t_s, 2), "kind": self.kind, "agent": self.agent, "text": self.text}


@dataclass
class TrackPoint:
    lon: float
    lat: float
    alt_m: float | None
    time: datetime


@dataclass
class AgentRecord:
    """One agent of the mission as heard: its track while on the mission's leaf, its chunks, its last state."""

    agent: str
    track: list[TrackPoint] = field(default_factory=list)
    raw: dict[int, PointCloud] = field(default_factory=dict)  # by chunk seq: a re-sent chunk counts once
    registered: dict[int, PointCloud] = field(default_factory=dict)
    last_raw: bool = False  # its last chunk (the header's `last`) came
    last_registered: bool = False
    state: AgentState | None = None
    leaf_state: str = "idle"
    started_at: datetime | None = None
    ended_at: datetime | None = None


class MissionRecorder:
    """Subscribes on `start`, keeps what it hears under one lock; `changed` wakes a waiter on every message."""

    def __init__(self, bus: Bus, mission: str) -> None:
        self.bus = bus
        self.mission = mission
        self.t0 = time.monotonic()
        self.changed = threading.Condition()
        self.status: Status | None = None
        self.plan: PlanMessage | None = None
        self.corrections: CorrectionsMessage | None = None
        self.corrections_at: float | None = None  # monotonic time of the last corrections message
        self.agents: dict[str, AgentRecord] = {}
        self.timeline: list[TimelineEvent] = []
        self.dropped: list[str] = []  # chunks that did not decode, named

    def start(self) -> MissionRecorder:
        bus, mid = self.bus, self.mission
        bus.subscribe_latest(bus.keys.status(mid), STATUSES.decode, self._on_status)
        bus.subscribe_latest(bus.keys.plan(mid), plans_only, self._on_plan)
        bus.subscribe_latest(bus.keys.corrections(mid), CORRECTIONS.decode, self._on_corrections)
        bus.subscribe(bus.keys.every_agent("state"), STATES.decode, self._on_state)
        bus.subscribe(bus.keys.clouds(mid), decode_chunk, self._on_chunk(registered=False))
        bus.subscribe(bus.keys.every_registered(mid), decode_chunk, self._on_chunk(registered=True))
        return self

    def elapsed_s(self) -> float:
        return time.monotonic() - self.t0

    def note(self, kind: str, text: str, agent: str | None = None) -> None:
        """Put an event of the demo's own (a map version it saw) on the timeline."""
        with self.changed:
            self.timeline.append(TimelineEvent(self.elapsed_s(), kind, agent, text))
            self.changed.notify_all()

    def record(self, agent: str) -> AgentRecord:
        """The agent's record, made on first use; call with the lock held."""
        if agent not in self.agents:
            self.agents[agent] = AgentRecord(agent)
        return self.agents[agent]

    @property
    def ended(self) -> bool:
        return self.status is not None and self.status.state in ENDED

    # handlers, on Zenoh's threads

    def _on_status(self, key: str, status: Status) -> None:
        with self.changed:
            if self.status is None or status != self.status:
                self.status = status
                kind = "delegation" if status.state in (MissionState.DELEGATING, MissionState.PLANNED) else "mission"
                self.timeline.append(
                    TimelineEvent(self.elapsed_s(), kind, None, f"{status.state.value}: {status.message}")
                )
            self.changed.notify_all()

    def _on_plan(self, key: str, plan: PlanMessage | None) -> None:
        if plan is None:
            return  # a delegation failure: the status says it
        with self.changed:
            if self.plan is None or plan.plan_version > self.plan.plan_version:
                self.plan = plan
            self.changed.notify_all()

    def _on_corrections(self, key: str, corrections: CorrectionsMessage) -> None:
        with self.changed:
            self.corrections, self.corrections_at = corrections, time.monotonic()
            self.changed.notify_all()

    def _on_state(self, key: str, state: AgentState) -> None:
        if state.mission != self.mission:
            return
        with self.changed:
            record = self.record(state.agent)
            record.state = state
            if state.source == "mavlink" and state.leaf_state == "flying":
                record.track.append(
                    TrackPoint(state.position.lon, state.position.lat, state.position.alt_m, state.time)
                )
            if state.leaf_state != record.leaf_state:
                if state.leaf_state == "flying":
                    record.started_at = state.time
                    self.timeline.append(TimelineEvent(self.elapsed_s(), "leaf-start", state.agent, "leaf started"))
                elif state.leaf_state in ("done", "failed"):
                    record.ended_at = state.time
                    text = f"leaf {state.leaf_state}" + (f": {state.message}" if state.message else "")
                    self.timeline.append(TimelineEvent(self.elapsed_s(), "leaf-done", state.agent, text))
                record.leaf_state = state.leaf_state
            self.changed.notify_all()

    def _on_chunk(self, registered: bool):
        def handler(key: str, chunk: Chunk) -> None:
            meta = chunk.meta
            if meta.mission != self.mission:
                return
            with self.changed:
                record = self.record(meta.agent)
                (record.registered if registered else record.raw)[meta.seq] = chunk.cloud
                if meta.last:
                    if registered:
                        record.last_registered = True
                    else:
                        record.last_raw = True
                self.changed.notify_all()

        return handler
