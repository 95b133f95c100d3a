"""`skyfuse status`'s printout from a snapshot: each agent's leaf, and the services' tokens (no bus needed)."""

from datetime import UTC, datetime

from rich.console import Console

from services.agent_state import resting_state
from services.status_cli import AgentRow, Snapshot, leaf_line, print_snapshot
from tests.test_delegation_bus import FLEET


def _state(agent: str, **fields):
    return resting_state(FLEET.get(agent)).model_copy(update=fields)


def test_each_agent_gets_a_line_with_its_leaf_state_mission_progress_and_what_it_published():
    flying = _state("rmax0", mission="m1", leaf="l1", leaf_state="flying", leaf_progress=0.4, chunks=3, points=1200)
    failed = _state("fw0", mission="m1", leaf="l2", leaf_state="failed", message="link lost [no heartbeat]")
    snapshot = Snapshot(
        [AgentRow("fw0", FLEET.get("fw0"), failed), AgentRow("rmax0", FLEET.get("rmax0"), flying), AgentRow("q9")],
        ["delegation", "operator"],
        {},
        datetime.now(UTC),
    )
    out = Console(record=True, width=120)
    print_snapshot(snapshot, out)
    text = out.export_text()
    assert "agent rmax0: flying, mission m1, leaf l1, 40%, 3 chunks, 1200 points" in text
    assert "agent fw0: failed, mission m1, leaf l2, 0 chunks, 0 points: link lost [no heartbeat]" in text
    assert "agent q9:" not in text and "no state yet" in text  # no state came: a table row, no leaf line
    assert "services alive: delegation, operator" in text
    assert "missions: none" in text


def test_an_agent_with_no_leaf_yet_is_idle():
    assert leaf_line(_state("rmax0")) == "idle, no leaf yet"
    done = _state("rmax0", mission="m1", leaf="l1", leaf_state="done", leaf_progress=1.0, chunks=9, points=10)
    assert leaf_line(done) == "done, mission m1, leaf l1, 100%, 9 chunks, 10 points"


def test_a_mission_with_a_map_shows_its_latest_version():
    snapshot = Snapshot(
        [],
        ["maps", "operator"],
        {
            "m1": {"kind": "status", "state": "done", "message": "flown by a"},
            "m2": {"kind": "status", "state": "flying"},
        },
        maps={"m1": {"kind": "map-version", "map_version": 7, "final": True, "points": 452098}},
    )
    out = Console(record=True, width=120)
    print_snapshot(snapshot, out)
    lines = out.export_text().splitlines()
    at = lines.index("mission m1: done, flown by a")
    assert lines[at + 1] == "  map version 7, final, 452,098 points"
    assert lines[at + 2] == "mission m2: flying"  # no map of m2 yet: no map line
