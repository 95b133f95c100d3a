"""An agent's telemetry on `agents/<id>/state` (issue 12): the message, and a thread that publishes it at a rate.

An agent without a vehicle (`skyfuse agent` with no `--mavlink`) knows only
its profile, so its state is where the fleet file puts it: the start, with
no altitude, no leaf and no battery reading. With a vehicle, the flight
(`services.agent_flight`) fills it from the bridge: position, the leaf it
flies and how far along, the chunks and points it has published, the
battery. `source` says which it is, so nobody mistakes a fleet file's start
for a position fix. The operator follows each mission's flight from these
states (`leaf_state` for the mission named), so done and failed persist until
the agent takes its next leaf.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from datetime import UTC, datetime
from typing import Annotated, Literal

from pydantic import AwareDatetime, BaseModel, ConfigDict, Field, FiniteFloat

from delegation.profiles import AgentProfile
from services.bus.codec import JSON_ENCODING, Messages, encode_message
from services.bus.session import Bus

STATE_RATE_HZ = 2.0  # issue 12: agents/<id>/state at 2 Hz

Fraction = Annotated[FiniteFloat, Field(ge=0, le=1)]
LeafState = Literal["idle", "flying", "done", "failed"]


class StatePosition(BaseModel):
    """WGS84 degrees; `alt_m` metres AMSL, None while nothing has measured it."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    lon: Annotated[FiniteFloat, Field(ge=-180, le=180)]
    lat: Annotated[FiniteFloat, Field(ge=-90, le=90)]
    alt_m: FiniteFloat | None = None


class AgentState(BaseModel):
    """One sample of `agents/<id>/state`: where the agent is, how far along its leaf, its battery (None: unknown)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    kind: Literal["agent-state"] = "agent-state"
    version: int = 1
    agent: str
    time: AwareDatetime
    position: StatePosition
    source: Literal["fleet-start", "mavlink"] = Field(
        "fleet-start", description="fleet-start: the fleet file's start, no vehicle yet; mavlink: the bridge's fix"
    )
    mission: str | None = Field(None, max_length=128, description="the mission of the leaf below; None: none yet")
    leaf: str | None = Field(None, max_length=128, description="the scan-map-single leaf's id; None: none yet")
    leaf_state: LeafState = Field(
        "idle", description="idle: no leaf yet; flying; done or failed: the last leaf's end, until the next one"
    )
    leaf_progress: Fraction | None = Field(None, description="share of the current leaf flown; None: no leaf")
    chunks: int = Field(0, ge=0, description="cloud chunks published for the leaf so far")
    points: int = Field(0, ge=0, description="points in those chunks")
    message: str = Field("", max_length=1000, description="why a leaf failed, or what the agent is doing")
    battery_fraction: Fraction | None = Field(None, description="remaining charge; None: unknown")


STATES = Messages(AgentState)


def resting_state(profile: AgentProfile, now: datetime | None = None) -> AgentState:
    """The state of an agent with no vehicle attached: at its fleet start, no leaf, battery unknown."""
    return AgentState(
        agent=profile.id,
        time=now or datetime.now(UTC),
        position=StatePosition(lon=profile.start.lon, lat=profile.start.lat),
    )


class StatePublisher:
    """Puts `sample()` on `agents/<agent>/state` every 1/`rate_hz` s from its own thread, until `close`.

    A context manager. The schedule is kept against the clock, so a slow
    sample delays one put, not every one after it.
    """

    def __init__(self, bus: Bus, agent: str, sample: Callable[[], AgentState], rate_hz: float = STATE_RATE_HZ):
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be positive, got {rate_hz}")
        self.bus = bus
        self.agent = agent
        self.sample = sample
        self.period_s = 1.0 / rate_hz
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._publisher = None

    def start(self) -> StatePublisher:
        self._publisher = self.bus.publisher(self.bus.keys.state(self.agent), JSON_ENCODING)
        self._thread = threading.Thread(target=self._run, name=f"state-{self.agent}", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop the thread and wait for it; the publisher goes with the bus."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None

    def __enter__(self) -> StatePublisher:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _run(self) -> None:
        due = time.monotonic()
        while not self._stop.is_set():
            self._publisher.put(encode_message(self.sample()).payload)
            due = max(due + self.period_s, time.monotonic())  # behind after a stall: go on from now, no burst
            self._stop.wait(due - time.monotonic())
