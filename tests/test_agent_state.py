"""The agent's state message and its publisher, without other processes."""

import json
import threading
import time
from datetime import UTC, datetime

import pytest

from services.agent_state import STATES, AgentState, StatePosition, StatePublisher, resting_state
from services.bus.codec import PayloadError, encode_message
from services.bus.session import BusConfig, open_session
from tests.test_delegation_bus import FLEET


def test_an_agent_without_a_vehicle_is_at_its_fleet_start_with_nothing_else_known():
    now = datetime(2026, 12, 21, 12, tzinfo=UTC)
    state = resting_state(FLEET.get("fw0"), now)
    assert state == AgentState(agent="fw0", time=now, position=StatePosition(lon=15.025, lat=58.5395))
    assert (state.source, state.position.alt_m, state.leaf_progress, state.battery_fraction) == (
        "fleet-start", None, None, None
    )  # fmt: skip
    assert STATES.decode(encode_message(state).payload) == state
    assert (state.mission, state.leaf, state.leaf_state, state.chunks, state.points, state.message) == (
        None, None, "idle", 0, 0, ""
    )  # fmt: skip


def test_a_flying_state_round_trips_with_its_mission_leaf_and_counts():
    state = resting_state(FLEET.get("rmax0")).model_copy(
        update={"source": "mavlink", "mission": "m1", "leaf": "leaf-1", "leaf_state": "flying",
                "leaf_progress": 0.25, "chunks": 3, "points": 1200, "battery_fraction": 0.8}
    )  # fmt: skip
    assert STATES.decode(encode_message(state).payload) == state


@pytest.mark.parametrize(
    "change, problem",
    [
        ({"battery_fraction": 1.5}, "battery_fraction"),
        ({"leaf_progress": -0.1}, "leaf_progress"),
        ({"time": "2026-12-21T12:00:00"}, "time"),  # a time without its zone is ambiguous on another machine
        ({"source": "guess"}, "source"),
        ({"leaf_state": "landed"}, "leaf_state"),
        ({"chunks": -1}, "chunks"),
        ({"points": 1.5}, "points"),
        ({"speed": 3}, "speed"),
    ],
)
def test_a_state_out_of_range_or_misspelt_is_refused_naming_the_field(change, problem):
    message = resting_state(FLEET.get("rmax0")).model_dump(mode="json") | change
    with pytest.raises(PayloadError, match=problem):
        STATES.decode(json.dumps(message).encode())


def test_the_publisher_keeps_its_rate_and_stops_at_close():
    with open_session(BusConfig(mode="peer", listen=["tcp/127.0.0.1:0"])) as bus:
        seen: list[float] = []
        lock = threading.Lock()

        def sample() -> AgentState:
            with lock:
                seen.append(time.monotonic())
            return resting_state(FLEET.get("rmax0"))

        with StatePublisher(bus, "rmax0", sample, rate_hz=20):
            time.sleep(1.0)
        stopped = len(seen)
        time.sleep(0.2)
        assert len(seen) == stopped  # nothing after close
        assert 14 <= stopped <= 22, stopped  # 20 due in 1 s; fewer on a busy machine, never a burst
        with pytest.raises(ValueError, match="rate_hz"):
            StatePublisher(bus, "rmax0", sample, rate_hz=0)
