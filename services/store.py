"""The mission store (issue 12): missions, plans, status, agent corrections and map versions, in SQLite (WAL).

One file on the operator's machine, read and written by the operator and the
delegation services, possibly from several threads and processes:

- **WAL**, so a reader sees the last committed snapshot and is never blocked
  by a writer; writers take the write lock up front (`BEGIN IMMEDIATE`), so a
  read-then-write (a state transition, the next plan version) cannot be
  overtaken by another writer, and they wait for each other (`busy_timeout`)
  instead of failing. `synchronous=FULL`: a commit the operator has answered
  for survives a power cut, not only a killed process.
- **One connection per thread**, not one shared behind a lock: a sqlite3
  connection must not be used by two threads at once, and with a connection
  each, a thread reading is never queued behind a thread writing (WAL gives
  each its own snapshot). `close()` closes them all.
- **The maps themselves are files** in `maps_dir`, beside the database; the
  store keeps each version's metadata and the file's name relative to it.
- **The schema version is `PRAGMA user_version`.** A file written by a newer
  schema, a SQLite database that is not a mission store, and a file that is
  not SQLite at all are each a StoreError naming the file.

Every method is one transaction; `with store.transaction():` groups several
(a mission, its plan and its status) so that they are stored together or not
at all. A store is closed once the threads using it are done with it.
"""

from __future__ import annotations

import json
import math
import os
import sqlite3
import threading
import uuid
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from datetime import UTC, datetime
from enum import Enum
from pathlib import Path, PurePosixPath
from typing import Annotated

import numpy as np
from pydantic import AwareDatetime, BaseModel, ConfigDict, Field, FiniteFloat, ValidationError, model_validator

from services.bus.keys import KeyNameError, MapLayer, check_id, check_mission_id
from services.common import describe
from tst.model import Node
from tst.serialization import dumps, loads
from tst.validate import TSTValidationError

SCHEMA_VERSION = 1
BUSY_TIMEOUT_S = 10.0  # how long a writer waits for another writer's transaction before giving up
RIGID_TOLERANCE = 1e-6  # registration's transforms are orthonormal to ~1e-12; this only catches a wrong matrix


class StoreError(Exception):
    """The store cannot do what was asked; the message names the file or the record and the reason."""


class MissionState(str, Enum):
    SUBMITTED = "submitted"
    DELEGATING = "delegating"
    PLANNED = "planned"
    FLYING = "flying"
    DONE = "done"
    FAILED = "failed"
    ABORTED = "aborted"

    @property
    def is_terminal(self) -> bool:
        return not NEXT_STATES[self]


S = MissionState
_ENDS = frozenset({S.FAILED, S.ABORTED})
#: The states each state may move to. A plan may be redone (planned or flying back to delegating: an agent
#: refused its award or went silent), hence the plans' versions; done, failed and aborted are final.
NEXT_STATES: dict[MissionState, frozenset[MissionState]] = {
    S.SUBMITTED: frozenset({S.DELEGATING}) | _ENDS,
    S.DELEGATING: frozenset({S.PLANNED}) | _ENDS,
    S.PLANNED: frozenset({S.FLYING, S.DELEGATING}) | _ENDS,
    S.FLYING: frozenset({S.DONE, S.DELEGATING}) | _ENDS,
    S.DONE: frozenset(),
    S.FAILED: frozenset(),
    S.ABORTED: frozenset(),
}


class _Row(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class Mission(_Row):
    """A submitted goal and where it stands; `reason` is the message of the transition into `state`."""

    id: str
    goal: Node
    submitted_at: AwareDatetime
    state: MissionState
    reason: str
    updated_at: AwareDatetime


class Plan(_Row):
    """One version of a mission's plan: the delegated TST. Versions count 1, 2, … per mission."""

    mission: str
    version: Annotated[int, Field(ge=1)]
    tst: Node
    created_at: AwareDatetime


class StatusEntry(_Row):
    """One line of a mission's history: a transition, or a note at the state it was in."""

    mission: str
    at: AwareDatetime
    state: MissionState
    message: str


_Row4 = tuple[float, float, float, float]


class Correction(_Row):
    """An agent's estimated correction: the world-from-agent-world rigid 4×4 transform and its quality."""

    mission: str
    agent: str
    transform: tuple[_Row4, _Row4, _Row4, _Row4]
    fitness: Annotated[float, Field(ge=0, le=1)]
    inlier_rmse: Annotated[FiniteFloat, Field(ge=0)]
    at: AwareDatetime

    @model_validator(mode="after")
    def _rigid(self) -> Correction:
        m = np.asarray(self.transform, dtype=float)
        if not np.isfinite(m).all():
            raise ValueError("transform must be 4×4 finite numbers")
        rotation = m[:3, :3]
        if not np.allclose(m[3], [0, 0, 0, 1], atol=RIGID_TOLERANCE):
            raise ValueError(f"transform's last row must be 0 0 0 1, got {m[3].tolist()}")
        if not np.allclose(rotation.T @ rotation, np.eye(3), atol=RIGID_TOLERANCE):
            raise ValueError("transform's rotation block is not orthonormal")
        if np.linalg.det(rotation) < 0:
            raise ValueError("transform's rotation block is a reflection (determinant -1)")
        return self

    @property
    def matrix(self) -> np.ndarray:
        return np.asarray(self.transform, dtype=float)


class Bounds(_Row):
    """The plan extent of a map version, in its CRS's units."""

    min_x: FiniteFloat
    min_y: FiniteFloat
    max_x: FiniteFloat
    max_y: FiniteFloat

    @model_validator(mode="after")
    def _ordered(self) -> Bounds:
        if self.min_x > self.max_x or self.min_y > self.max_y:
            raise ValueError(f"min must not exceed max, got x {self.min_x}..{self.max_x}, y {self.min_y}..{self.max_y}")
        return self


class MapVersion(_Row):
    """A map version's metadata; the map is the file `file` under the store's maps_dir."""

    mission: str
    layer: MapLayer
    version: Annotated[int, Field(ge=0)]
    file: Annotated[str, Field(min_length=1)]
    bounds: Bounds
    crs: Annotated[str, Field(min_length=1)]  # EPSG:<code> or WKT, as the bus carries it
    count: Annotated[int, Field(ge=0)]  # points of a cloud or mesh vertices, cells of a DEM
    at: AwareDatetime


_SCHEMA = """
CREATE TABLE missions (
    id TEXT PRIMARY KEY,
    goal TEXT NOT NULL,
    submitted_at TEXT NOT NULL,
    state TEXT NOT NULL,
    reason TEXT NOT NULL,
    updated_at TEXT NOT NULL
);
CREATE TABLE plans (
    mission TEXT NOT NULL REFERENCES missions(id),
    version INTEGER NOT NULL CHECK (version >= 1),
    tst TEXT NOT NULL,
    created_at TEXT NOT NULL,
    PRIMARY KEY (mission, version)
);
CREATE TABLE status (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    mission TEXT NOT NULL REFERENCES missions(id),
    at TEXT NOT NULL,
    state TEXT NOT NULL,
    message TEXT NOT NULL
);
CREATE INDEX status_by_mission ON status (mission, seq);
CREATE TABLE corrections (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    mission TEXT NOT NULL REFERENCES missions(id),
    agent TEXT NOT NULL,
    transform TEXT NOT NULL,
    fitness REAL NOT NULL,
    inlier_rmse REAL NOT NULL,
    at TEXT NOT NULL
);
CREATE INDEX corrections_by_mission ON corrections (mission, agent, seq);
CREATE TABLE map_versions (
    mission TEXT NOT NULL REFERENCES missions(id),
    layer TEXT NOT NULL CHECK (layer IN ('cloud', 'dem', 'mesh')),
    version INTEGER NOT NULL CHECK (version >= 0),
    file TEXT NOT NULL,
    min_x REAL NOT NULL,
    min_y REAL NOT NULL,
    max_x REAL NOT NULL,
    max_y REAL NOT NULL,
    crs TEXT NOT NULL,
    count INTEGER NOT NULL CHECK (count >= 0),
    at TEXT NOT NULL,
    PRIMARY KEY (mission, layer, version)
);
"""
_MAP_COLUMNS = "mission, layer, version, file, min_x, min_y, max_x, max_y, crs, count, at"


class MissionStore:
    """The mission store in the SQLite file `path`, its maps in `maps_dir` beside it. Use it as a context manager."""

    def __init__(self, path: os.PathLike | str, busy_timeout_s: float = BUSY_TIMEOUT_S):
        if str(path) in ("", ":memory:"):
            raise StoreError(f"the mission store needs a file path (WAL does not work in memory), got {str(path)!r}")
        self.path = Path(path)
        self.maps_dir = self.path.with_name(f"{self.path.stem}-maps")
        self._busy_timeout_s = busy_timeout_s
        self._local = threading.local()
        self._connections: list[sqlite3.Connection] = []
        self._lock = threading.Lock()  # guards the list of connections, not the database
        self._pid = os.getpid()
        self._closed = False
        self._open_schema()
        try:
            self.maps_dir.mkdir(exist_ok=True)
        except OSError as exc:
            self.close()
            raise StoreError(f"cannot make the maps folder {self.maps_dir}: {exc.strerror}") from None

    def __enter__(self) -> MissionStore:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def close(self) -> None:
        """Close every thread's connection; the last one to close checkpoints the WAL into the file."""
        with self._lock:
            self._closed = True
            connections, self._connections = self._connections, []
        for connection in connections:
            connection.close()

    # --- missions and their state -------------------------------------------------------------------------

    def add_mission(self, goal: Node, mission_id: str | None = None, at: datetime | None = None) -> Mission:
        """Store a submitted goal, state `submitted`; the id is a fresh one unless given."""
        mission_id = _check_name(mission_id or uuid.uuid4().hex[:12], "mission id")
        at_text = _time(at)
        with self.transaction() as db:
            if db.execute("SELECT 1 FROM missions WHERE id = ?", (mission_id,)).fetchone():
                raise StoreError(f"mission {mission_id!r} is already stored")
            db.execute(
                "INSERT INTO missions VALUES (?, ?, ?, ?, ?, ?)",
                (mission_id, dumps(goal, "json"), at_text, S.SUBMITTED.value, "submitted", at_text),
            )
            db.execute(
                "INSERT INTO status (mission, at, state, message) VALUES (?, ?, ?, ?)",
                (mission_id, at_text, S.SUBMITTED.value, "submitted"),
            )
        return self.mission(mission_id)

    def mission(self, mission_id: str) -> Mission:
        row = self._read_one("SELECT * FROM missions WHERE id = ?", (mission_id,))
        if row is None:
            raise StoreError(f"no mission {mission_id!r} in {self.path}")
        return self._mission(row)

    def missions(self, state: MissionState | None = None) -> list[Mission]:
        """Every mission, oldest first; only those in `state` when given."""
        if state is None:
            rows = self._read("SELECT * FROM missions ORDER BY submitted_at, id")
        else:
            rows = self._read("SELECT * FROM missions WHERE state = ? ORDER BY submitted_at, id", (S(state).value,))
        return [self._mission(row) for row in rows]

    def advance(self, mission_id: str, state: MissionState, message: str = "", at: datetime | None = None) -> Mission:
        """Move a mission to `state` (one of NEXT_STATES of its current one), recording `message` as the reason."""
        state = S(state)
        at_text = _time(at)
        with self.transaction() as db:
            current = self._state(db, mission_id)
            if state not in NEXT_STATES[current]:
                allowed = ", ".join(s.value for s in MissionState if s in NEXT_STATES[current]) or "none, it is final"
                raise StoreError(
                    f"mission {mission_id!r} cannot go from {current.value} to {state.value} (allowed: {allowed})"
                )
            db.execute(
                "UPDATE missions SET state = ?, reason = ?, updated_at = ? WHERE id = ?",
                (state.value, message, at_text, mission_id),
            )
            db.execute(
                "INSERT INTO status (mission, at, state, message) VALUES (?, ?, ?, ?)",
                (mission_id, at_text, state.value, message),
            )
        return self.mission(mission_id)

    def note(self, mission_id: str, message: str, at: datetime | None = None) -> StatusEntry:
        """Add a line to a mission's history without changing its state (e.g. `leaf 3 of 8 flown`)."""
        at_text = _time(at)
        with self.transaction() as db:
            current = self._state(db, mission_id)
            db.execute(
                "INSERT INTO status (mission, at, state, message) VALUES (?, ?, ?, ?)",
                (mission_id, at_text, current.value, message),
            )
        return StatusEntry(mission=mission_id, at=at_text, state=current, message=message)

    def status(self, mission_id: str) -> list[StatusEntry]:
        """A mission's history, in the order it was written."""
        self.mission(mission_id)
        rows = self._read(
            "SELECT mission, at, state, message FROM status WHERE mission = ? ORDER BY seq", (mission_id,)
        )
        return [StatusEntry(mission=r[0], at=r[1], state=r[2], message=r[3]) for r in rows]

    # --- plans --------------------------------------------------------------------------------------------

    def add_plan(self, mission_id: str, plan: Node, at: datetime | None = None) -> Plan:
        """Store the next version of a mission's plan (1 for the first)."""
        at_text = _time(at)
        with self.transaction() as db:
            self._state(db, mission_id)
            (latest,) = db.execute("SELECT MAX(version) FROM plans WHERE mission = ?", (mission_id,)).fetchone()
            version = (latest or 0) + 1
            db.execute("INSERT INTO plans VALUES (?, ?, ?, ?)", (mission_id, version, dumps(plan, "json"), at_text))
        return Plan(mission=mission_id, version=version, tst=plan, created_at=at_text)

    def plan(self, mission_id: str, version: int | None = None) -> Plan | None:
        """A mission's plan: the latest version unless one is named; None when there is none."""
        self.mission(mission_id)
        if version is None:
            query = "SELECT * FROM plans WHERE mission = ? ORDER BY version DESC LIMIT 1"
            row = self._read_one(query, (mission_id,))
        else:
            row = self._read_one("SELECT * FROM plans WHERE mission = ? AND version = ?", (mission_id, version))
        return None if row is None else self._plan(row)

    def plans(self, mission_id: str) -> list[Plan]:
        self.mission(mission_id)
        rows = self._read("SELECT * FROM plans WHERE mission = ? ORDER BY version", (mission_id,))
        return [self._plan(row) for row in rows]

    # --- agent corrections --------------------------------------------------------------------------------

    def add_correction(
        self,
        mission_id: str,
        agent: str,
        transform: np.ndarray | Sequence[Sequence[float]],
        fitness: float,
        inlier_rmse: float,
        at: datetime | None = None,
    ) -> Correction:
        """Record an agent's estimated correction (a rigid 4×4 transform) with its fitness and inlier RMSE."""
        _check_name(agent, "agent id")
        try:
            matrix = np.asarray(transform, dtype=float)
        except (TypeError, ValueError):
            raise StoreError("invalid correction: transform must be 4×4 numbers") from None
        if matrix.shape != (4, 4):
            raise StoreError(f"invalid correction: transform must be 4×4 numbers, got shape {matrix.shape}")
        correction = _valid(
            Correction,
            mission=mission_id,
            agent=agent,
            transform=matrix.tolist(),
            fitness=fitness,
            inlier_rmse=inlier_rmse,
            at=_time(at),
        )
        with self.transaction() as db:
            self._state(db, mission_id)
            db.execute(
                "INSERT INTO corrections (mission, agent, transform, fitness, inlier_rmse, at) VALUES (?, ?, ?, ?, ?, ?)",
                (mission_id, agent, json.dumps(correction.transform), fitness, inlier_rmse, _time(correction.at)),
            )
        return correction

    def corrections(self, mission_id: str, agent: str | None = None) -> list[Correction]:
        """Every correction of a mission (of one agent when given), in the order they were recorded."""
        self.mission(mission_id)
        query = "SELECT mission, agent, transform, fitness, inlier_rmse, at FROM corrections WHERE mission = ?"
        args: tuple = (mission_id,)
        if agent is not None:
            query, args = query + " AND agent = ?", (mission_id, agent)
        return [self._correction(row) for row in self._read(query + " ORDER BY seq", args)]

    def latest_corrections(self, mission_id: str) -> dict[str, Correction]:
        """Each agent's last correction in a mission."""
        return {c.agent: c for c in self.corrections(mission_id)}

    # --- map versions -------------------------------------------------------------------------------------

    def add_map_version(
        self,
        mission_id: str,
        layer: MapLayer,
        version: int,
        file: str,
        bounds: Bounds,
        crs: str,
        count: int,
        at: datetime | None = None,
    ) -> MapVersion:
        """Record a map version whose file is already written under maps_dir; versions only increase per layer."""
        record = _valid(
            MapVersion,
            mission=mission_id,
            layer=layer,
            version=version,
            file=file,
            bounds=bounds,
            crs=crs,
            count=count,
            at=_time(at),
        )
        path = self.map_path(record)
        if not path.is_file():
            raise StoreError(f"map file {str(path)!r} does not exist: write the map before recording its version")
        b = record.bounds
        with self.transaction() as db:
            self._state(db, mission_id)
            query = "SELECT MAX(version) FROM map_versions WHERE mission = ? AND layer = ?"
            (latest,) = db.execute(query, (mission_id, layer)).fetchone()
            if latest is not None and version <= latest:
                raise StoreError(
                    f"stale {layer} version {version} for mission {mission_id!r}: version {latest} is stored, "
                    "and versions only increase"
                )
            db.execute(
                f"INSERT INTO map_versions ({_MAP_COLUMNS}) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (mission_id, layer, version, file, b.min_x, b.min_y, b.max_x, b.max_y, crs, count, _time(record.at)),
            )
        return record

    def map_versions(self, mission_id: str, layer: MapLayer | None = None) -> list[MapVersion]:
        """A mission's map versions, per layer in increasing version order."""
        self.mission(mission_id)
        query = f"SELECT {_MAP_COLUMNS} FROM map_versions WHERE mission = ?"
        args: tuple = (mission_id,)
        if layer is not None:
            query, args = query + " AND layer = ?", (mission_id, layer)
        return [_map_version(row) for row in self._read(query + " ORDER BY layer, version", args)]

    def latest_map(self, mission_id: str, layer: MapLayer) -> MapVersion | None:
        """The highest version of one layer, or None before the first."""
        self.mission(mission_id)
        query = f"SELECT {_MAP_COLUMNS} FROM map_versions WHERE mission = ? AND layer = ? ORDER BY version DESC LIMIT 1"
        row = self._read_one(query, (mission_id, layer))
        return None if row is None else _map_version(row)

    def map_path(self, record: MapVersion) -> Path:
        """Where a map version's file lives: its relative name under maps_dir."""
        return self.maps_dir / record.file

    # --- transactions and connections ---------------------------------------------------------------------

    @contextmanager
    def transaction(self) -> Iterator[sqlite3.Connection]:
        """One write transaction on this thread's connection; a nested block is a savepoint inside it.

        So every method stays all-or-nothing inside a caller's transaction too: a nested block that raises
        undoes its own writes, and the outer one may still commit the rest.
        """
        db = self._connection()
        depth = getattr(self._local, "depth", 0)
        begin, commit, undo = "BEGIN IMMEDIATE", "COMMIT", ("ROLLBACK",)
        if depth:
            name = f"nested_{depth}"
            begin, commit, undo = f"SAVEPOINT {name}", f"RELEASE {name}", (f"ROLLBACK TO {name}", f"RELEASE {name}")
        with self._sqlite_errors():
            db.execute(begin)
            self._local.depth = depth + 1
            try:
                yield db
                db.execute(commit)
            except BaseException:
                if db.in_transaction:
                    for statement in undo:
                        db.execute(statement)
                raise
            finally:
                self._local.depth = depth

    def _read(self, query: str, args: tuple = ()) -> list[tuple]:
        with self._sqlite_errors():
            return self._connection().execute(query, args).fetchall()

    def _read_one(self, query: str, args: tuple = ()) -> tuple | None:
        rows = self._read(query, args)
        return rows[0] if rows else None

    def _state(self, db: sqlite3.Connection, mission_id: str) -> MissionState:
        row = db.execute("SELECT state FROM missions WHERE id = ?", (mission_id,)).fetchone()
        if row is None:
            raise StoreError(f"no mission {mission_id!r} in {self.path}")
        return S(row[0])

    def _connection(self) -> sqlite3.Connection:
        if self._closed:
            raise StoreError(f"the mission store {self.path} is closed")
        if os.getpid() != self._pid:  # a forked child must open its own store: SQLite connections do not survive fork
            raise StoreError(f"the mission store {self.path} was opened by process {self._pid}; open it again here")
        db = getattr(self._local, "connection", None)
        if db is None:
            db = self._connect()
            with self._lock:
                self._connections.append(db)
            self._local.connection = db
        return db

    def _connect(self) -> sqlite3.Connection:
        with self._sqlite_errors():
            # check_same_thread=False only so that close() may close every thread's connection; each is used by
            # its own thread. isolation_level=None: transactions are the explicit BEGIN IMMEDIATE ones.
            db = sqlite3.connect(self.path, timeout=self._busy_timeout_s, isolation_level=None, check_same_thread=False)
            try:
                db.execute("PRAGMA foreign_keys = ON")
                db.execute("PRAGMA synchronous = FULL")
            except BaseException:
                db.close()
                raise
        return db

    def _open_schema(self) -> None:
        """Check the file is a mission store of a schema this code knows, creating the schema in a new file."""
        db = self._connection()
        try:
            with self._sqlite_errors():
                found = db.execute("PRAGMA user_version").fetchone()[0]
                self._refuse_newer(found)
                (mode,) = db.execute("PRAGMA journal_mode = WAL").fetchone()
                if mode.lower() != "wal":
                    raise StoreError(f"{self.path}: SQLite refused WAL mode here (journal mode {mode!r})")
            with self.transaction():
                found = db.execute("PRAGMA user_version").fetchone()[0]  # again: another process may have made it
                if found == 0:
                    if db.execute("SELECT COUNT(*) FROM sqlite_master").fetchone()[0]:
                        raise StoreError(f"{self.path} is a SQLite database but not a skyfuse mission store")
                    for statement in _SCHEMA.split(";"):
                        if statement.strip():
                            db.execute(statement)
                    db.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
                self._refuse_newer(found)
        except BaseException:
            self.close()
            raise

    def _refuse_newer(self, found: int) -> None:
        if found > SCHEMA_VERSION:
            raise StoreError(
                f"{self.path} was written by a newer skyfuse (mission store schema {found}; this one knows up to "
                f"{SCHEMA_VERSION}): upgrade skyfuse to open it"
            )

    @contextmanager
    def _sqlite_errors(self) -> Iterator[None]:
        try:
            yield
        except sqlite3.DatabaseError as exc:
            text = str(exc)
            if "not a database" in text:
                raise StoreError(f"{self.path} is not a SQLite database (the mission store cannot use it)") from None
            if "unable to open" in text:
                raise StoreError(f"cannot open the mission store {self.path}: {text}") from None
            raise StoreError(f"mission store {self.path}: {text}") from None

    def _mission(self, row: tuple) -> Mission:
        mission_id, goal, submitted_at, state, reason, updated_at = row
        goal_node = self._tst(goal, f"goal of {mission_id!r}")
        return Mission(
            id=mission_id, goal=goal_node, submitted_at=submitted_at, state=state, reason=reason, updated_at=updated_at
        )

    def _plan(self, row: tuple) -> Plan:
        return Plan(
            mission=row[0], version=row[1], tst=self._tst(row[2], f"plan {row[1]} of {row[0]!r}"), created_at=row[3]
        )

    def _correction(self, row: tuple) -> Correction:
        mission, agent, transform, fitness, rmse, at = row
        return Correction(
            mission=mission, agent=agent, transform=json.loads(transform), fitness=fitness, inlier_rmse=rmse, at=at
        )

    def _tst(self, text: str, what: str) -> Node:
        try:
            return loads(text, "json")
        except TSTValidationError as exc:
            raise StoreError(f"{self.path}: the stored {what} is not a valid TST any more: {exc}") from None


def _map_version(row: tuple) -> MapVersion:
    mission, layer, version, file, min_x, min_y, max_x, max_y, crs, count, at = row
    bounds = Bounds(min_x=min_x, min_y=min_y, max_x=max_x, max_y=max_y)
    return MapVersion(
        mission=mission, layer=layer, version=version, file=file, bounds=bounds, crs=crs, count=count, at=at
    )


def _valid(model: type[BaseModel], **fields):
    try:
        record = model(**fields)
    except ValidationError as exc:
        raise StoreError(f"invalid {model.__name__.lower()}: {describe(exc)}") from None
    if isinstance(record, MapVersion):
        _check_relative(record.file)
    return record


def _check_relative(file: str) -> None:
    parts = PurePosixPath(file).parts
    if file.startswith(("/", "\\")) or ".." in parts or "\\" in file or (parts and ":" in parts[0]):
        raise StoreError(f"map file {file!r} must be a relative name under maps_dir, without '..'")


def _check_name(value: str, what: str) -> str:
    try:
        return check_mission_id(value) if what == "mission id" else check_id(value, what)
    except KeyNameError as exc:
        raise StoreError(str(exc)) from None


def _time(at: datetime | str | None) -> str:
    """UTC ISO 8601 with microseconds, so that text order is time order; now when not given."""
    if at is None:
        at = datetime.now(UTC)
    elif isinstance(at, str):
        at = datetime.fromisoformat(at)
    if at.tzinfo is None:
        raise StoreError(f"time {at.isoformat()} has no time zone; give an aware datetime")
    if not math.isfinite(at.timestamp()):
        raise StoreError(f"time {at!r} is not a time")
    return at.astimezone(UTC).isoformat(timespec="microseconds")
