"""The mission store: every record round-trips, transitions and map versions are checked, and the file stays
whole under threads, processes and a killed writer."""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import threading
import time
from datetime import UTC, datetime, timedelta
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from services.store import SCHEMA_VERSION, Bounds, MissionState, MissionStore, StoreError
from tst.validate import parse_tst

S = MissionState
REPO = Path(__file__).resolve().parents[1]
SQUARE = {
    "type": "Polygon",
    "coordinates": [[[15.0, 58.53], [15.01, 58.53], [15.01, 58.54], [15.0, 58.54], [15.0, 58.53]]],
}
WEST = {
    "type": "Polygon",
    "coordinates": [[[15.0, 58.53], [15.005, 58.53], [15.005, 58.54], [15.0, 58.54], [15.0, 58.53]]],
}
EAST = {
    "type": "Polygon",
    "coordinates": [[[15.005, 58.53], [15.01, 58.53], [15.01, 58.54], [15.005, 58.54], [15.005, 58.53]]],
}
T0 = datetime(2026, 6, 12, 11, 0, tzinfo=UTC)


def goal():
    return parse_tst({"kind": "goal", "name": "map-square", "params": {"goal": "map-region", "region": SQUARE}})


def plan():
    """What delegation makes of the goal: one scan-map-single per agent."""
    leaf = {"kind": "scan-map-single", "params": {"altitude_m": 40, "speed_mps": 8}}
    return parse_tst(
        {
            "kind": "conc",
            "name": "map-square",
            "children": [
                {**leaf, "agent": "rmax0", "params": {**leaf["params"], "region": WEST}},
                {**leaf, "agent": "quad1", "params": {**leaf["params"], "region": EAST}},
            ],
        }
    )


@pytest.fixture
def db(tmp_path) -> Path:
    return tmp_path / "missions.db"


@pytest.fixture
def store(db):
    with MissionStore(db) as opened:
        yield opened


def rigid(rotvec, translation) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    m[:3, 3] = translation
    return m


def write_map(store: MissionStore, name: str) -> str:
    path = store.maps_dir / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"map")
    return name


# --- round trips ------------------------------------------------------------------------------------------


def test_a_mission_round_trips_with_its_goal_tst(store):
    stored = store.add_mission(goal(), "m1", at=T0)
    assert stored == store.mission("m1")
    assert stored.goal == goal().model_copy(update={"id": stored.goal.id})
    assert stored.goal.id == store.mission("m1").goal.id  # the tree's UUIDs are kept, not made afresh
    assert (stored.state, stored.reason, stored.submitted_at) == (S.SUBMITTED, "submitted", T0)
    assert [m.id for m in store.missions()] == ["m1"]


def test_a_mission_gets_a_fresh_id_unless_given(store):
    a, b = store.add_mission(goal()), store.add_mission(goal())
    assert a.id != b.id and {m.id for m in store.missions()} == {a.id, b.id}


def test_missions_are_listed_oldest_first_and_by_state(store):
    store.add_mission(goal(), "late", at=T0 + timedelta(minutes=5))
    store.add_mission(goal(), "early", at=T0)
    store.advance("late", S.DELEGATING)
    assert [m.id for m in store.missions()] == ["early", "late"]
    assert [m.id for m in store.missions(S.DELEGATING)] == ["late"]


def test_plans_are_versioned_per_mission(store):
    store.add_mission(goal(), "m1")
    store.add_mission(goal(), "m2")
    first, second = plan(), plan()
    assert store.plan("m1") is None
    assert store.add_plan("m1", first).version == 1
    assert store.add_plan("m1", second).version == 2
    assert store.add_plan("m2", first).version == 1
    assert store.plan("m1").tst == second and store.plan("m1", 1).tst == first
    assert [p.version for p in store.plans("m1")] == [1, 2]
    assert [leaf.agent for leaf in store.plan("m1").tst.children] == ["rmax0", "quad1"]


def test_the_status_history_holds_transitions_and_notes_in_order(store):
    store.add_mission(goal(), "m1", at=T0)
    store.advance("m1", S.DELEGATING, "call for proposals", at=T0 + timedelta(seconds=1))
    store.note("m1", "2 bids", at=T0 + timedelta(seconds=2))
    mission = store.advance("m1", S.PLANNED, "2 agents", at=T0 + timedelta(seconds=3))
    history = [(e.state, e.message, e.at - T0) for e in store.status("m1")]
    assert history == [
        (S.SUBMITTED, "submitted", timedelta(0)),
        (S.DELEGATING, "call for proposals", timedelta(seconds=1)),
        (S.DELEGATING, "2 bids", timedelta(seconds=2)),
        (S.PLANNED, "2 agents", timedelta(seconds=3)),
    ]
    assert (mission.reason, mission.updated_at) == ("2 agents", T0 + timedelta(seconds=3))


def test_a_correction_round_trips_as_the_same_rigid_transform(store):
    store.add_mission(goal(), "m1")
    bias = rigid([0.0, 0.0, 0.01], [1.5, -2.0, 0.3])
    store.add_correction("m1", "quad1", bias, fitness=0.82, inlier_rmse=0.07, at=T0)
    store.add_correction("m1", "rmax0", np.eye(4), fitness=1.0, inlier_rmse=0.0)
    later = store.add_correction("m1", "quad1", rigid([0, 0, 0.012], [1.4, -2.1, 0.3]), 0.9, 0.05)
    [first] = store.corrections("m1", "quad1")[:1]
    np.testing.assert_array_equal(first.matrix, bias)  # JSON keeps float64 exactly
    assert Rotation.from_matrix(first.matrix[:3, :3]).as_rotvec() == pytest.approx([0, 0, 0.01])
    assert (first.fitness, first.inlier_rmse, first.at) == (0.82, 0.07, T0)
    assert [c.agent for c in store.corrections("m1")] == ["quad1", "rmax0", "quad1"]
    assert store.latest_corrections("m1")["quad1"] == later


@pytest.mark.parametrize(
    "transform, fitness, rmse, reason",
    [
        (np.diag([1.0, 1.0, -1.0, 1.0]), 0.9, 0.1, "reflection"),
        (np.diag([2.0, 2.0, 2.0, 1.0]), 0.9, 0.1, "orthonormal"),
        (np.vstack([np.eye(4)[:3], [0, 0, 1, 1]]), 0.9, 0.1, "last row"),
        (np.eye(3), 0.9, 0.1, "4×4"),
        (np.full((4, 4), np.nan), 0.9, 0.1, "4×4"),
        (np.eye(4), 1.5, 0.1, "fitness"),
        (np.eye(4), 0.9, -0.1, "inlier_rmse"),
    ],
)
def test_a_correction_that_is_not_a_rigid_transform_with_its_quality_is_refused(
    store, transform, fitness, rmse, reason
):
    store.add_mission(goal(), "m1")
    with pytest.raises(StoreError, match=reason):
        store.add_correction("m1", "quad1", transform, fitness, rmse)
    assert store.corrections("m1") == []


def test_map_versions_round_trip_and_name_their_file_beside_the_store(store, db):
    store.add_mission(goal(), "m1")
    assert store.maps_dir == db.parent / "missions-maps" and store.maps_dir.is_dir()
    bounds = Bounds(min_x=500100.0, min_y=6486000.0, max_x=500700.0, max_y=6487100.0)
    for version in (0, 3):
        name = write_map(store, f"m1/dem-{version}.tif")
        store.add_map_version("m1", "dem", version, name, bounds, "EPSG:32633", 66000, at=T0)
    store.add_map_version("m1", "cloud", 1, write_map(store, "m1/cloud-1.laz"), bounds, "EPSG:32633", 10**6)
    latest = store.latest_map("m1", "dem")
    assert (latest.version, latest.file, latest.bounds, latest.crs, latest.count, latest.at) == (
        3,
        "m1/dem-3.tif",
        bounds,
        "EPSG:32633",
        66000,
        T0,
    )
    assert store.map_path(latest).read_bytes() == b"map"
    assert [(v.layer, v.version) for v in store.map_versions("m1")] == [("cloud", 1), ("dem", 0), ("dem", 3)]
    assert store.latest_map("m1", "mesh") is None


def test_a_stale_map_version_is_refused_and_each_layer_counts_on_its_own(store):
    store.add_mission(goal(), "m1")
    bounds = Bounds(min_x=0, min_y=0, max_x=10, max_y=10)
    name = write_map(store, "dem.tif")
    store.add_map_version("m1", "dem", 2, name, bounds, "EPSG:32633", 100)
    for stale in (2, 1):
        with pytest.raises(StoreError, match=f"stale dem version {stale} .*version 2 is stored"):
            store.add_map_version("m1", "dem", stale, name, bounds, "EPSG:32633", 100)
    store.add_map_version("m1", "cloud", 1, name, bounds, "EPSG:32633", 100)
    assert [v.version for v in store.map_versions("m1", "dem")] == [2]


@pytest.mark.parametrize(
    "file, reason",
    [("absent.tif", "does not exist"), ("../escape.tif", "relative name"), ("/etc/passwd", "relative name")],
)
def test_a_map_version_must_name_a_written_file_under_maps_dir(store, file, reason):
    store.add_mission(goal(), "m1")
    with pytest.raises(StoreError, match=reason):
        store.add_map_version("m1", "dem", 1, file, Bounds(min_x=0, min_y=0, max_x=1, max_y=1), "EPSG:32633", 1)


def test_map_metadata_out_of_range_is_refused_naming_the_field(store):
    store.add_mission(goal(), "m1")
    name = write_map(store, "dem.tif")
    with pytest.raises(StoreError, match="layer"):
        store.add_map_version("m1", "ortho", 1, name, Bounds(min_x=0, min_y=0, max_x=1, max_y=1), "EPSG:32633", 1)
    with pytest.raises(StoreError, match="count"):
        store.add_map_version("m1", "dem", 1, name, Bounds(min_x=0, min_y=0, max_x=1, max_y=1), "EPSG:32633", -1)
    with pytest.raises(ValueError, match="min must not exceed max"):
        Bounds(min_x=1, min_y=0, max_x=0, max_y=1)


# --- transitions and ids ----------------------------------------------------------------------------------


def test_a_mission_flies_from_submitted_to_done_and_may_be_replanned(store):
    store.add_mission(goal(), "m1")
    for state in (S.DELEGATING, S.PLANNED, S.FLYING, S.DELEGATING, S.PLANNED, S.FLYING, S.DONE):
        assert store.advance("m1", state).state == state
    assert store.mission("m1").state.is_terminal


@pytest.mark.parametrize(
    "path, refused",
    [
        ([S.DELEGATING, S.PLANNED, S.FLYING, S.DONE], S.FLYING),
        ([], S.FLYING),
        ([], S.DONE),
        ([S.DELEGATING], S.DONE),
        ([S.ABORTED], S.DELEGATING),
        ([S.FAILED], S.ABORTED),
        ([S.DELEGATING], S.DELEGATING),
    ],
)
def test_a_transition_not_allowed_is_refused_and_writes_nothing(store, path, refused):
    store.add_mission(goal(), "m1")
    for state in path:
        store.advance("m1", state)
    before = store.mission("m1"), store.status("m1")
    with pytest.raises(StoreError, match=f"cannot go from {before[0].state.value} to {refused.value}"):
        store.advance("m1", refused, "should not stick")
    assert (store.mission("m1"), store.status("m1")) == before


def test_a_final_state_says_so(store):
    store.add_mission(goal(), "m1")
    store.advance("m1", S.ABORTED, "operator abort")
    with pytest.raises(StoreError, match="allowed: none, it is final"):
        store.advance("m1", S.FLYING)
    assert store.mission("m1").reason == "operator abort"


def test_unknown_missions_duplicate_and_bad_ids_are_store_errors(store):
    for call in (
        lambda: store.mission("nope"),
        lambda: store.advance("nope", S.DELEGATING),
        lambda: store.add_plan("nope", plan()),
        lambda: store.status("nope"),
    ):
        with pytest.raises(StoreError, match="no mission 'nope'"):
            call()
    store.add_mission(goal(), "m1")
    with pytest.raises(StoreError, match="already stored"):
        store.add_mission(goal(), "m1")
    for bad in ("a/b", "x*", "@admin", "submit"):
        with pytest.raises(StoreError, match="mission id"):
            store.add_mission(goal(), bad)
    with pytest.raises(StoreError, match="agent id"):
        store.add_correction("m1", "quad/1", np.eye(4), 1.0, 0.0)
    with pytest.raises(StoreError, match="no time zone"):
        store.add_mission(goal(), "m2", at=datetime(2026, 6, 12, 11, 0))


def test_a_transaction_stores_all_of_its_writes_or_none(store):
    with pytest.raises(RuntimeError), store.transaction():
        store.add_mission(goal(), "m1")
        store.add_plan("m1", plan())
        raise RuntimeError("delegation crashed")
    assert store.missions() == []
    with store.transaction():
        store.add_mission(goal(), "m1")
        store.add_plan("m1", plan())
        store.advance("m1", S.DELEGATING)
    assert store.plan("m1").version == 1 and store.mission("m1").state == S.DELEGATING


def test_a_nested_block_that_fails_undoes_only_its_own_writes(store):
    with store.transaction():
        store.add_mission(goal(), "m1")
        with pytest.raises(RuntimeError), store.transaction():
            store.add_mission(goal(), "m2")
            raise RuntimeError("one agent's part failed")
        store.add_plan("m1", plan())
    assert [m.id for m in store.missions()] == ["m1"] and store.plan("m1").version == 1


# --- the file ---------------------------------------------------------------------------------------------


def test_the_file_is_in_wal_mode_and_carries_the_schema_version(store, db):
    store.add_mission(goal(), "m1")
    with sqlite3.connect(db) as raw:
        assert raw.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        assert raw.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
        assert raw.execute("PRAGMA integrity_check").fetchone()[0] == "ok"


def test_reopening_keeps_everything(db):
    with MissionStore(db) as store:
        store.add_mission(goal(), "m1", at=T0)
        store.add_plan("m1", plan(), at=T0)
        store.advance("m1", S.DELEGATING, "auction")
        store.add_correction("m1", "quad1", rigid([0, 0.02, 0], [1, 2, 0]), 0.8, 0.1)
        name = write_map(store, "m1/dem-1.tif")
        store.add_map_version("m1", "dem", 1, name, Bounds(min_x=0, min_y=0, max_x=1, max_y=1), "EPSG:32633", 4)
        before = (store.missions(), store.plans("m1"), store.status("m1"), store.corrections("m1"))
        before += (store.map_versions("m1"),)
    with MissionStore(db) as store:
        after = (store.missions(), store.plans("m1"), store.status("m1"), store.corrections("m1"))
        after += (store.map_versions("m1"),)
        assert after == before
        with pytest.raises(StoreError, match="stale"):  # the version counter survives too
            store.add_map_version("m1", "dem", 1, name, Bounds(min_x=0, min_y=0, max_x=1, max_y=1), "EPSG:32633", 4)


def test_a_closed_store_says_so(db):
    store = MissionStore(db)
    store.close()
    with pytest.raises(StoreError, match="closed"):
        store.missions()


def test_a_forked_child_must_open_its_own_store(store):
    store.add_mission(goal(), "m1")
    pid = os.fork()
    if pid == 0:  # SQLite connections must not cross a fork: the child is told, not handed a broken one
        try:
            store.missions()
            os._exit(1)
        except StoreError:
            os._exit(0)
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0
    assert [m.id for m in store.missions()] == ["m1"]


@pytest.mark.parametrize("path", [":memory:", ""])
def test_an_in_memory_store_is_refused(path):
    with pytest.raises(StoreError, match="needs a file path"):
        MissionStore(path)


def test_a_file_that_is_not_sqlite_is_a_store_error_naming_it(tmp_path):
    text = tmp_path / "notes.db"
    text.write_text("these are my notes, not a database\n" * 100)
    with pytest.raises(StoreError, match=f"{text} is not a SQLite database"):
        MissionStore(text)
    assert text.read_text().startswith("these are my notes")
    with pytest.raises(StoreError, match=f"cannot open the mission store {tmp_path / 'no' / 'such.db'}"):
        MissionStore(tmp_path / "no" / "such.db")
    with pytest.raises(StoreError, match=f"cannot open the mission store {tmp_path}"):
        MissionStore(tmp_path)  # a folder


def test_a_sqlite_file_that_is_not_a_mission_store_is_refused(tmp_path):
    other = tmp_path / "other.db"
    with sqlite3.connect(other) as raw:
        raw.execute("CREATE TABLE photos (name TEXT)")
    with pytest.raises(StoreError, match="not a skyfuse mission store"):
        MissionStore(other)


def test_a_file_of_a_newer_schema_is_refused_and_left_alone(db):
    with MissionStore(db) as store:
        store.add_mission(goal(), "m1")
    with sqlite3.connect(db) as raw:
        raw.execute(f"PRAGMA user_version = {SCHEMA_VERSION + 1}")
    with pytest.raises(StoreError, match=f"{db} was written by a newer skyfuse .*schema {SCHEMA_VERSION + 1}"):
        MissionStore(db)
    with sqlite3.connect(db) as raw:
        assert raw.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION + 1
        assert raw.execute("SELECT id FROM missions").fetchall() == [("m1",)]


# --- threads ----------------------------------------------------------------------------------------------


def test_two_threads_write_at_once_and_lose_nothing(store):
    store.add_mission(goal(), "shared")
    errors: list[BaseException] = []
    start = threading.Barrier(2)

    def writer(name: str) -> None:
        try:
            start.wait()
            for i in range(20):
                store.add_mission(goal(), f"{name}-{i}")
                store.add_plan("shared", plan())
                store.note("shared", f"{name} {i}")
        except BaseException as exc:  # noqa: BLE001 - handed to the test thread
            errors.append(exc)

    threads = [threading.Thread(target=writer, args=(name,)) for name in ("a", "b")]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    assert len(store.missions()) == 41
    assert [p.version for p in store.plans("shared")] == list(range(1, 41))  # no version taken twice
    assert len(store.status("shared")) == 41


def test_a_reader_thread_is_not_blocked_by_a_writer_thread(store):
    store.add_mission(goal(), "m1")
    in_transaction, release = threading.Event(), threading.Event()

    def writer() -> None:
        with store.transaction():
            store.add_mission(goal(), "m2")
            in_transaction.set()
            release.wait(5)

    thread = threading.Thread(target=writer)
    thread.start()
    try:
        assert in_transaction.wait(5)
        began = time.monotonic()
        seen = [m.id for m in store.missions()]  # the last committed snapshot, at once
        assert time.monotonic() - began < 0.5
        assert seen == ["m1"]
    finally:
        release.set()
        thread.join()
    assert [m.id for m in store.missions()] == ["m1", "m2"]


# --- processes --------------------------------------------------------------------------------------------

# A child process: open the store, say "ready", wait for a line on stdin, then run its part.
_CHILD = textwrap.dedent(
    """
    import sys, time
    from services.store import MissionStore, MissionState
    from tst.validate import parse_tst

    db, part, name = sys.argv[1:4]
    square = {"type": "Polygon", "coordinates": [[[15.0, 58.53], [15.01, 58.53], [15.01, 58.54], [15.0, 58.53]]]}
    goal = parse_tst({"kind": "goal", "params": {"goal": "map-region", "region": square}})
    with MissionStore(db) as store:
        print("ready", flush=True)
        sys.stdin.readline()
        if part == "write":
            for i in range(20):
                store.add_mission(goal, f"{name}-{i}")
                store.add_plan("shared", goal)
        elif part == "hold":  # a transaction left open until told, or until killed
            with store.transaction():
                store.add_mission(goal, name)
                store.add_plan(name, goal)
                store.advance(name, MissionState.DELEGATING)
                # more than SQLite's page cache (2 MiB), so the pages spill to disk before the commit: with a
                # rollback journal that takes the exclusive lock and blocks readers; with WAL it does not
                store.note(name, "x" * (4 << 20))
                print("in transaction", flush=True)
                sys.stdin.readline()
        print("done", flush=True)
    """
)


def children(db: Path, part: str, *names: str) -> list[subprocess.Popen]:
    """One child per name, started together (their imports overlap), each with the store open."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", _CHILD, str(db), part, name],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            env=env,
        )
        for name in names
    ]
    for proc in procs:
        assert proc.stdout.readline() == "ready\n"
    return procs


def tell(proc: subprocess.Popen, expect: str) -> None:
    proc.stdin.write("go\n")
    proc.stdin.flush()
    assert proc.stdout.readline() == expect


def test_two_processes_write_at_once_and_lose_nothing(store, db):
    """This process and a child write the same file at once (one child: each costs ~0.6 s of imports)."""
    store.add_mission(goal(), "shared")
    [writer] = children(db, "write", "a")
    writer.stdin.write("go\n")
    writer.stdin.close()
    for i in range(20):
        store.add_mission(goal(), f"b-{i}")
        store.add_plan("shared", plan())
    assert writer.wait(10) == 0
    assert writer.stdout.read() == "done\n"
    assert len(store.missions()) == 41
    assert [p.version for p in store.plans("shared")] == list(range(1, 41))  # no version taken twice


def test_a_reader_is_not_blocked_by_a_writer_process(store, db):
    store.add_mission(goal(), "m1")
    [writer] = children(db, "hold", "m2")
    try:
        tell(writer, "in transaction\n")
        began = time.monotonic()
        assert [m.id for m in store.missions()] == ["m1"]
        assert time.monotonic() - began < 0.5
        tell(writer, "done\n")
        assert writer.wait(5) == 0
    finally:
        writer.kill()
    assert [m.id for m in store.missions()] == ["m1", "m2"]
    assert store.plan("m2").version == 1


def test_a_writer_killed_mid_transaction_leaves_the_store_whole(store, db):
    store.add_mission(goal(), "m1")
    [writer] = children(db, "hold", "m2")
    tell(writer, "in transaction\n")
    writer.send_signal(signal.SIGKILL)
    writer.wait(5)
    with MissionStore(db) as reopened:
        assert [m.id for m in reopened.missions()] == ["m1"]
        reopened.add_mission(goal(), "m2")  # the dead writer's lock is gone with it
        assert reopened.plan("m2") is None and reopened.mission("m2").state == S.SUBMITTED
    with sqlite3.connect(db) as raw:
        assert raw.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        assert raw.execute("PRAGMA foreign_key_check").fetchall() == []
