"""The registration service (issue 12, flow step 5): agents' cloud chunks in, corrected chunks and corrections out.

It subscribes `clouds/**`, decodes each chunk (`chunks.decode_chunk`, its key
checked against its header), and hands it to the mission's
`registration.incremental.IncrementalRegistrar`, which holds the map built so
far and decides what goes in and with which correction. What comes back is
published: each chunk, corrected, on `registered/<mid>/<agent>/<seq>` (the
same header), and the mission's `CorrectionsMessage` on
`missions/<mid>/corrections` through a latest publisher, so a late subscriber
gets the corrections at once. With a store, each new correction is kept too.

Registering takes seconds, so chunks are queued by the subscriber and
taken on a worker thread: Zenoh's own threads only decode. The worker places
and publishes an anchor's or registered agent's chunk at once; the
registrations a chunk makes due (`IncrementalRegistrar(defer=True)`) are
solved on other threads, outside the lock they all share, and their outcome
(held chunks, corrected) published when they conclude: first registrations
on one, refinements of agents placed already on another. So a registration
of several seconds holds up no chunk that needs none, and a refinement no
agent whose chunks are held. Chunks
and registrations still queued when the service closes are dropped.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, FiniteFloat

from mapping.cloud import PointCloud
from registration.incremental import AgentCorrection, IncrementalConfig, IncrementalRegistrar, Registration
from services.bus.chunks import Chunk, check_chunk_key, decode_chunk, encode_chunk
from services.bus.codec import JSON_ENCODING, MAX_BULK_BYTES, Messages, PayloadError, encode_message
from services.bus.keys import Keys
from services.bus.session import Bus, undeclare_all
from services.common import ConfigError
from services.store import MissionStore, StoreError

log = logging.getLogger("services.registration")


class RegistrationServiceConfig(IncrementalConfig):
    """The registration's method and thresholds (IncrementalConfig), the operator's reference, the chunk limit."""

    reference: Path | None = Field(
        None, description="a cloud file (LAS/LAZ/PLY) on this host that seeds every mission's map in its CRS"
    )
    max_chunk_bytes: int = Field(256 << 20, gt=0, le=MAX_BULK_BYTES, description="larger chunks are dropped")
    anchor_wait_s: float = Field(
        10.0,
        ge=0,
        description="how long a mission's first chunks wait for an anchor (an RTK-grade agent) before, with no "
        "reference, the first agent heard stands in as one; a stand-in's chunks go out twice once a real anchor "
        "comes",
    )


class AgentCorrectionEntry(BaseModel):
    """One agent's correction on the wire: the matrix is world-from-agent in the map's CRS."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    state: Literal["anchor", "pending", "registered", "unregistered"]
    matrix: list[list[FiniteFloat]] = Field(min_length=4, max_length=4)
    translation_m: list[FiniteFloat] = Field(min_length=3, max_length=3, description="the shift at the overlap, m")
    rotation_deg: FiniteFloat = 0.0
    fitness: FiniteFloat | None = None
    inlier_rmse_m: FiniteFloat | None = None
    points: int = Field(0, ge=0, description="the agent's points so far")
    reason: str = Field("", max_length=1000, description="why it is pending or unregistered, or how it registered")


class CorrectionsMessage(BaseModel):
    """`missions/<mid>/corrections`: every agent of the mission heard so far, with its correction."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    kind: Literal["corrections"] = "corrections"
    version: Literal[1] = 1
    mission: str = Field(min_length=1, max_length=128)
    agents: dict[str, AgentCorrectionEntry] = Field(default_factory=dict)


CORRECTIONS = Messages(CorrectionsMessage)


def corrections_message(
    mission: str, corrections: dict[str, AgentCorrection], holding: frozenset[str] = frozenset()
) -> CorrectionsMessage:
    """The wire form of a registrar's corrections. An agent whose chunks are still `holding` (held back) is pending
    on the wire even after a rejected registration: the maps service's final version waits for what is held."""
    return CorrectionsMessage(
        mission=mission,
        agents={
            agent: AgentCorrectionEntry(
                state="pending" if agent in holding and c.state == "unregistered" else c.state,
                matrix=c.matrix.tolist(),
                translation_m=[float(v) for v in c.translation_m],
                rotation_deg=c.rotation_deg,
                fitness=c.fitness,
                inlier_rmse_m=c.inlier_rmse_m,
                points=c.points,
                reason=c.reason[:1000],
            )
            for agent, c in sorted(corrections.items())
        },
    )


class RegistrationService:
    """`clouds/**` in, `registered/**` and `missions/*/corrections` out, on `bus`; a context manager."""

    def __init__(self, bus: Bus, config: RegistrationServiceConfig | None = None, store: MissionStore | None = None):
        self.bus = bus
        self.keys: Keys = bus.keys
        self.config = config or RegistrationServiceConfig()
        self.store = store
        self._reference: PointCloud | None = None
        self._missions: dict[str, IncrementalRegistrar] = {}
        self._publishers: dict[str, Any] = {}
        self._published: dict[str, str] = {}  # mission → the corrections last published, as JSON
        self._stored: dict[tuple[str, str], list] = {}  # (mission, agent) → the matrix last stored
        self._declared: list[Any] = []
        self._chunks: queue.Queue[tuple[str, Chunk] | None] = queue.Queue()
        self._waiting: dict[str, tuple[float, list[tuple[str, Chunk]]]] = {}  # mission → (since, its first chunks)
        self._worker: threading.Thread | None = None
        self._solvers: list[threading.Thread] = []
        # (mission, registration) to solve: first registrations (chunks held) and refinements each on their own
        # thread, so an agent's first never waits out another's refinement of several seconds
        self._registrations: dict[bool, queue.Queue[tuple[str, Registration] | None]] = {
            False: queue.Queue(),
            True: queue.Queue(),
        }
        self._lock = threading.Lock()  # the registrars and the publishing: the worker's and the solvers' turns
        self._stopping = threading.Event()  # chunks still queued at close are dropped, not registered

    def start(self) -> RegistrationService:
        """Load the reference, start the worker, subscribe to every cloud chunk, then show the service alive."""
        if self._worker is not None:
            raise RuntimeError("the registration service is already started")
        if self.config.reference is not None:
            from mapping.io import read_cloud

            try:
                self._reference = read_cloud(self.config.reference)
            except (OSError, ValueError) as exc:
                raise ConfigError(f"reference cloud {self.config.reference}: {exc}") from None
            log.info("reference cloud %s: %d points", self.config.reference, len(self._reference))
        self._worker = threading.Thread(target=self._work, name="registration", daemon=True)
        self._worker.start()
        for refinements, due in self._registrations.items():
            name = "registration-refiner" if refinements else "registration-solver"
            solver = threading.Thread(target=self._solve, args=(due,), name=name, daemon=True)
            solver.start()
            self._solvers.append(solver)
        limit = self.config.max_chunk_bytes
        declare = self._declared.append
        declare(self.bus.subscribe(self.keys.clouds(), lambda p, e: decode_chunk(p, e, limit), self._receive))
        declare(self.bus.token(self.keys.service_alive("registration")))
        return self

    def close(self, timeout_s: float = 10.0) -> None:
        """Stop receiving, let the worker finish the chunk it is registering, and stop."""
        declared, self._declared = self._declared, []
        undeclare_all(declared)
        if self._worker is not None:
            self._stopping.set()
            self._chunks.put(None)
            for due in self._registrations.values():
                due.put(None)
            self._worker.join(timeout_s)  # daemons: a registration still running cannot hold the exit
            for solver in self._solvers:
                solver.join(timeout_s)
            self._worker, self._solvers = None, []

    def __enter__(self) -> RegistrationService:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def corrections(self, mission: str) -> dict[str, AgentCorrection]:
        """The mission's corrections so far (empty for a mission not heard)."""
        with self._lock:
            registrar = self._missions.get(mission)
            return dict(registrar.corrections) if registrar else {}

    # --- receiving --------------------------------------------------------------------------------------------

    def _receive(self, key: str, chunk: Chunk) -> None:
        try:
            check_chunk_key(self.keys, key, chunk.meta)
        except PayloadError as exc:
            log.warning("dropped a chunk on %s: %s", key, exc)
            return
        self._chunks.put((key, chunk))

    def _work(self) -> None:
        while not self._stopping.is_set():
            try:
                job = self._chunks.get(timeout=0.25 if self._waiting else None)
            except queue.Empty:
                job = ()
            if job is None:
                break
            for key, chunk in self._due(job):
                try:
                    self._register(key, chunk)
                except Exception:  # one bad chunk must not stop the service
                    log.exception("registering the chunk on %s failed", key)

    def _due(self, job: tuple) -> list[tuple[str, Chunk]]:
        """The chunks to register now: a mission's first ones wait until an anchor's comes or `anchor_wait_s`
        passes, so an RTK agent a few seconds behind another is the map's anchor, not a stand-in."""
        now = time.monotonic()
        due = []
        if job:
            key, chunk = job
            mission = chunk.meta.mission
            started = mission in self._missions or self._reference is not None or self.config.anchor_wait_s == 0
            if started and mission not in self._waiting:
                due.append(job)
            else:
                self._waiting.setdefault(mission, (now, []))[1].append(job)
                if chunk.meta.anchor:  # the anchor first, then the others in the order they came
                    chunks = self._waiting.pop(mission)[1]
                    due.extend(sorted(chunks, key=lambda kc: not kc[1].meta.anchor))
        for mission, (since, _) in list(self._waiting.items()):
            if now - since >= self.config.anchor_wait_s:
                log.info("mission %s: no anchor within %g s; the first agent heard stands in", mission,
                         self.config.anchor_wait_s)  # fmt: skip
                due.extend(self._waiting.pop(mission)[1])
        return due

    def _register(self, key: str, chunk: Chunk) -> None:
        from registration.api import RegistrationError

        meta = chunk.meta
        with self._lock:
            registrar = self._registrar(meta.mission, chunk.cloud)
            try:
                placed = registrar.add(meta.agent, meta.seq, chunk.cloud, anchor=meta.anchor, tag=meta, last=meta.last)
            except RegistrationError as exc:
                log.warning("dropped the chunk on %s: %s", key, exc)
                return
            finally:
                self._log_notes(meta.mission, registrar)
            self._publish(meta.mission, registrar, placed)

    def _solve(self, due: queue.Queue) -> None:
        """A solver thread: each registration `due` solved without the lock, its outcome taken with it."""
        while not self._stopping.is_set():
            job = due.get()
            if job is None or self._stopping.is_set():
                break
            mission, registration = job
            try:
                solution = registration.solve()
                with self._lock:
                    registrar = self._missions[mission]
                    placed = registrar.conclude(registration, solution)
                    self._log_notes(mission, registrar)
                    self._publish(mission, registrar, placed)
            except Exception:  # one failed registration must not stop the service
                log.exception("mission %s: registering %s failed", mission, registration.agent)

    def _log_notes(self, mission: str, registrar: IncrementalRegistrar) -> None:
        for note in registrar.notes:
            log.info("mission %s: %s", mission, note)
        registrar.notes.clear()

    def _publish(self, mission: str, registrar: IncrementalRegistrar, placed: list) -> None:
        """The chunks placed, corrected; the corrections if they changed; the registrations now due to the solver."""
        for p in placed:
            self.bus.put(self.keys.registered(mission, p.agent, p.seq), encode_chunk(p.cloud, p.tag))
        self._publish_corrections(mission, registrar)
        for registration in registrar.take_due():
            self._registrations[registration.refinement].put((mission, registration))

    def _registrar(self, mission: str, first: PointCloud) -> IncrementalRegistrar:
        registrar = self._missions.get(mission)
        if registrar is None:
            reference = self._reference
            if reference is not None and not (first.crs is not None and first.crs.equals(reference.crs)):
                log.warning("mission %s is not in the reference cloud's CRS; its map starts without it", mission)
                reference = None
            registrar = self._missions[mission] = IncrementalRegistrar(self.config, reference, defer=True)
        return registrar

    # --- publishing -------------------------------------------------------------------------------------------

    def _publish_corrections(self, mission: str, registrar: IncrementalRegistrar) -> None:
        message = corrections_message(mission, registrar.corrections, registrar.holding)
        text = message.model_dump_json()
        if self._published.get(mission) == text:
            return
        self._published[mission] = text
        publisher = self._publishers.get(mission)
        if publisher is None:
            publisher = self._publishers[mission] = self.bus.latest_publisher(
                self.keys.corrections(mission), JSON_ENCODING
            )
        encoded = encode_message(message)
        publisher.put(encoded.payload, encoding=encoded.encoding)
        self._store(mission, registrar.corrections)

    def _store(self, mission: str, corrections: dict[str, AgentCorrection]) -> None:
        if self.store is None:
            return
        for agent, c in corrections.items():
            if c.state not in ("anchor", "registered") or self._stored.get((mission, agent)) == c.matrix.tolist():
                continue
            try:
                self.store.add_correction(mission, agent, c.matrix, c.fitness or 1.0, c.inlier_rmse_m or 0.0)
            except StoreError as exc:
                log.warning("mission %s: the correction of %s is not stored: %s", mission, agent, exc)
            self._stored[mission, agent] = c.matrix.tolist()
