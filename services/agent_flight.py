"""An agent's flights over the bus (issue 12): its leaves of every mission's plan flown, their clouds published.

`AgentFlight` is the flying half of `skyfuse agent --mavlink URL`; it holds
no algorithm:

- it subscribes (latest) to every mission's plan and status. A plan with
  `scan-map-single` leaves allocated to this agent, of a mission it has not
  taken yet and whose status is planned or flying, is queued; a worker thread
  flies the queue one mission at a time (its leaves in plan order) through
  the MAVLink bridge with `agents.agent.Agent.fly`, as `skyfuse fly` does;
- the world the sensor captures is the mission's (`agents.sensors.world_for_region`
  of the plan's whole region, at the vehicle's home altitude, seeded with
  AgentConfig.seed), so every agent of a mission sees the same one;
- each CloudChunk goes out on `clouds/<mid>/<id>/<seq>` as it comes
  (`services.bus.chunks.encode_chunk`), one held back so that the leaf's last
  carries `last=True`; seq counts from 0 per mission;
- a status `aborted` for the mission it flies cancels the flight: the bridge
  commands RTL;
- `state()` is the agent's `agents/<id>/state` sample: the bridge's position,
  the leaf and its progress, the chunks and points published, the battery
  (SYS_STATUS), for a `StatePublisher`.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

from agents.agent import Agent, AgentConfig
from agents.errors import AgentError
from agents.executor import FlightProgress, LeafFlight
from agents.mavlink.bridge import BridgeConfig, BridgeError, MavlinkBridge
from agents.sensors import mission_region, world_for_region
from delegation.profiles import AgentProfile
from services.agent_state import AgentState, LeafState, StatePosition, resting_state
from services.bus.chunks import ChunkMeta, encode_chunk
from services.bus.session import Bus
from services.operator import STATUSES, PlanMessage, Status, plans_only
from services.store import MissionState
from tst.model import Node, ScanMapSingleNode
from tst.validate import TSTValidationError, parse_tst

log = logging.getLogger(__name__)

FLYABLE = frozenset({MissionState.PLANNED, MissionState.FLYING})  # a plan whose mission is neither is not flown
CLOSE_JOIN_S = 20.0  # wall seconds for a cancelled flight to hand the vehicle its RTL and return


def flight_config(profile: AgentProfile, config: AgentConfig) -> AgentConfig:
    """`config` with its sensor: the one the config file set, else the profile's first sensor type."""
    if "sensor" in config.model_fields_set or not profile.sensors:
        return config
    return config.model_copy(update={"sensor": profile.sensors[0].type})


@dataclass(frozen=True)
class _Job:
    mission: str
    plan: Node
    leaves: tuple[ScanMapSingleNode, ...]


class AgentFlight:
    """Flies `profile`'s leaves of every mission's plan through the vehicle at `mavlink`; a context manager.

    `start` opens the bridge and waits `heartbeat_timeout_s` for the vehicle
    (BridgeError if none), then subscribes; `close` cancels a flight under
    way (RTL), waits for the worker, and closes the bridge.
    """

    def __init__(
        self,
        bus: Bus,
        profile: AgentProfile,
        config: AgentConfig,
        mavlink: str,
        *,
        bridge_config: BridgeConfig | None = None,
        heartbeat_timeout_s: float = 10.0,
    ) -> None:
        self.bus = bus
        self.keys = bus.keys
        self.profile = profile
        self.config = flight_config(profile, config)
        self.mavlink = mavlink
        # a flown leaf comes home rather than hover at its last waypoint until the battery fails (skyfuse fly's too)
        self.bridge_config = bridge_config or BridgeConfig(after_mission="rtl")
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.bridge: MavlinkBridge | None = None
        self._lock = threading.Lock()
        self._statuses: dict[str, Status] = {}
        self._plans: dict[str, _Job] = {}  # this agent's leaves of each mission, until its status lets it fly
        self._taken: set[str] = set()  # missions queued or flown: never flown twice
        self._jobs: queue.Queue[_Job | None] = queue.Queue()
        self._flight: LeafFlight | None = None
        self._flying: str | None = None  # the mission of the flight under way
        self._seq: dict[str, int] = {}  # the next chunk's seq, per mission
        self._state: dict[str, Any] = {"leaf_state": "idle"}
        self._battery: float | None = None
        self._unsubscribe_battery = None
        self._stop = threading.Event()
        self._worker: threading.Thread | None = None

    @property
    def id(self) -> str:
        return self.profile.id

    # lifetime

    def start(self) -> AgentFlight:
        if self.bridge is not None:
            raise RuntimeError(f"agent {self.id}'s flight is already started")
        self.bridge = MavlinkBridge(self.mavlink, config=self.bridge_config)
        try:
            self.bridge.wait_heartbeat(self.heartbeat_timeout_s)
        except BridgeError as exc:
            self.bridge.close()
            self.bridge = None
            raise BridgeError(f"{exc} (is the vehicle, e.g. `skyfuse sitl`, sending to {self.mavlink}?)") from None
        self._unsubscribe_battery = self.bridge.link.subscribe(self._on_sys_status, ["SYS_STATUS"])
        self._worker = threading.Thread(target=self._work, name=f"flight-{self.id}", daemon=True)
        self._worker.start()
        self.bus.subscribe_latest(self.keys.every_mission("status"), STATUSES.decode, self._on_status)
        self.bus.subscribe_latest(self.keys.every_mission("plan"), plans_only, self._on_plan)
        return self

    def close(self) -> None:
        """Cancel the flight under way (the vehicle returns), stop the worker, close the bridge; idempotent."""
        self._stop.set()
        with self._lock:
            flight = self._flight
        if flight is not None:
            flight.cancel()
        if self._worker is not None:
            self._jobs.put(None)
            self._worker.join(CLOSE_JOIN_S)
            if self._worker.is_alive():
                log.warning("agent %s: the flight did not end within %.0f s of its cancel", self.id, CLOSE_JOIN_S)
            self._worker = None
        if self._unsubscribe_battery is not None:
            self._unsubscribe_battery()
            self._unsubscribe_battery = None
        if self.bridge is not None:
            self.bridge.close()
            self.bridge = None

    def __enter__(self) -> AgentFlight:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # the state

    def state(self) -> AgentState:
        """The agent's state now: the bridge's position (else the fleet start), the leaf, the battery."""
        resting = resting_state(self.profile)
        pose = self.bridge.latest_pose if self.bridge is not None else None
        with self._lock:
            fields = dict(self._state)
        if pose is not None:
            fields.update(
                source="mavlink",
                position=StatePosition(lon=pose.lon_deg, lat=pose.lat_deg, alt_m=pose.alt_amsl_m),
            )
        return resting.model_copy(update={**fields, "battery_fraction": self._battery, "time": datetime.now(UTC)})

    def _set(self, **fields: Any) -> None:
        with self._lock:
            self._state.update(fields)

    def _on_sys_status(self, msg) -> None:
        remaining = getattr(msg, "battery_remaining", -1)
        self._battery = None if remaining is None or remaining < 0 else min(remaining, 100) / 100.0

    # the bus

    def _on_status(self, key: str, status: Status) -> None:
        with self._lock:
            self._statuses[status.mission] = status
            flight = self._flight if self._flying == status.mission else None
            job = self._plans.get(status.mission)
        if status.state == MissionState.ABORTED and flight is not None:
            log.info("agent %s: mission %s aborted (%s); returning to launch", self.id, status.mission, status.message)
            flight.cancel()
        if job is not None:
            self._queue(job)

    def _on_plan(self, key: str, message: PlanMessage | None) -> None:
        if message is None:
            return  # delegation failed: nothing to fly
        try:
            plan = parse_tst(message.tst)
        except TSTValidationError as exc:
            log.warning("dropped the plan of mission %s: %s", message.mission, str(exc).splitlines()[0])
            return
        leaves = tuple(n for _, n in plan.walk() if n.kind == "scan-map-single" and n.agent == self.id)
        if not leaves:
            return
        job = _Job(message.mission, plan, leaves)
        with self._lock:
            self._plans.setdefault(message.mission, job)  # the first plan heard is the one flown
        self._queue(self._plans[message.mission])

    def _queue(self, job: _Job) -> None:
        """Queue a mission's leaves once, when its status lets them fly."""
        with self._lock:
            status = self._statuses.get(job.mission)
            if job.mission in self._taken or status is None or status.state not in FLYABLE:
                return
            self._taken.add(job.mission)
        log.info("agent %s: queued %d leaf(s) of mission %s", self.id, len(job.leaves), job.mission)
        self._jobs.put(job)

    # the worker

    def _work(self) -> None:
        while (job := self._jobs.get()) is not None and not self._stop.is_set():
            with self._lock:
                status = self._statuses.get(job.mission)
            if status is not None and status.state not in FLYABLE:
                log.info("agent %s: mission %s is %s; its leaves are not flown", self.id, job.mission, status.state)
                continue
            try:
                self._fly_mission(job)
            except Exception as exc:  # one mission's failure (the bus closing under it) must not stop the next
                log.exception("agent %s: flying mission %s failed", self.id, job.mission)
                self._set(leaf_state="failed", message=f"the agent failed ({type(exc).__name__}: {exc})")
                with self._lock:
                    self._flying = None

    def _fly_mission(self, job: _Job) -> None:
        """Fly the mission's leaves in order; the state says done once all are, failed at the first that is not."""
        state: LeafState = "done"
        message = ""
        chunks = points = 0
        for leaf in job.leaves:
            state, message, flown = self._fly_leaf(job, leaf, chunks, points)
            chunks, points = chunks + flown[0], points + flown[1]
            if state != "done" or self._stop.is_set():
                break
        self._set(leaf_state=state, message=message)
        with self._lock:
            self._flying = None
        log.info("agent %s: mission %s %s: %s", self.id, job.mission, state, message)

    def _fly_leaf(self, job: _Job, leaf: ScanMapSingleNode, chunks0: int, points0: int):
        """One leaf through the bridge; (leaf_state, message, (chunks, points)) of it."""
        self._set(
            mission=job.mission, leaf=str(leaf.id), leaf_state="flying", leaf_progress=0.0,
            chunks=chunks0, points=points0, message=f"flying {leaf.label}",
        )  # fmt: skip
        published = [0, 0]
        held = None
        report, failure = None, None
        try:
            self._wait_landed(job.mission)
            home = self.bridge.home or self.bridge.wait_position()
            started = time.monotonic()
            world = world_for_region(mission_region(job.plan), home.alt_amsl_m, seed=self.config.seed)
            log.info("agent %s: world built in %.1f s", self.id, time.monotonic() - started)
            agent = Agent(self.profile, config=self.config, world=world)

            def progress(p: FlightProgress) -> None:
                share = 1.0 if p.state == "done" else p.items_reached / max(p.items_total, 1)
                self._set(leaf_progress=min(max(share, 0.0), 1.0))

            flight = agent.fly(leaf, self.bridge, on_progress=progress)
            with self._lock:
                self._flight, self._flying = flight, job.mission
                status = self._statuses.get(job.mission)
            if self._stop.is_set() or (status is not None and status.state == MissionState.ABORTED):
                flight.cancel()  # aborted (or closing) between the queue and here: nothing is armed
            with flight:
                for chunk in flight:
                    if held is not None:
                        self._publish(job.mission, held, False, published, (chunks0, points0))
                    held = chunk
            report = flight.report
        except (AgentError, BridgeError) as exc:
            log.warning("agent %s: leaf %s of mission %s failed: %s", self.id, leaf.label, job.mission, exc)
            failure = str(exc)
        finally:
            with self._lock:
                self._flight = None
            if held is not None:  # the leaf's last, even from a failed flight: nothing more will follow it
                self._publish(job.mission, held, True, published, (chunks0, points0))
        if failure is None and report is not None and report.completed:
            return "done", f"flown: {published[0]} chunks, {published[1]} points", tuple(published)
        with self._lock:
            status = self._statuses.get(job.mission)
        if status is not None and status.state == MissionState.ABORTED:
            failure = f"the mission was aborted ({status.message}); the vehicle was sent home (RTL)"
        elif failure is None:
            failure = f"the flight did not complete: {report.abort_reason if report is not None else 'no report'}"
        return "failed", failure, tuple(published)

    def _wait_landed(self, mission: str) -> None:
        """A vehicle still coming home from its last leaf lands (and disarms) before it takes the next."""
        deadline = time.monotonic() + self.config.flight_timeout_s
        while self.bridge.armed and not self._stop.is_set():
            with self._lock:
                status = self._statuses.get(mission)
            if status is not None and status.state not in FLYABLE:
                return  # aborted meanwhile: the flight below is cancelled at once
            if time.monotonic() > deadline:
                raise AgentError(f"the vehicle was still armed {self.config.flight_timeout_s:g} s after its last leaf")
            time.sleep(0.2)

    def _publish(self, mission: str, chunk, last: bool, published: list[int], base: tuple[int, int]) -> None:
        """Put `chunk` on clouds/<mission>/<id>/<seq>; count it in `published` and the state (from `base`)."""
        with self._lock:
            seq = self._seq.get(mission, 0)
            self._seq[mission] = seq + 1
        meta = ChunkMeta(
            mission=mission,
            agent=self.id,
            seq=seq,
            leaf=chunk.leaf_id,
            sensor=chunk.sensor,
            t0=chunk.t0,
            t1=chunk.t1,
            anchor=self.profile.positioning == "rtk",
            last=last,
            sent_at=time.time(),
        )
        encoded = encode_chunk(chunk.cloud, meta)
        self.bus.put(self.keys.cloud(mission, self.id, seq), encoded)  # bulk: it blocks rather than drop
        published[0] += 1
        published[1] += len(chunk.cloud)
        self._set(chunks=base[0] + published[0], points=base[1] + published[1])
