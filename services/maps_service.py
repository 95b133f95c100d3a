"""The maps service (issue 12, flow step 6): registered chunks in, versioned terrain maps out.

It holds no algorithm. Per mission it fuses the registered chunks
(`registration.fusion.FusedMapBuilder`) and, every `publish_interval_s`
while new points came, builds issue 3's terrain layers from the fused cloud
(`mapping.terrain.pipeline.build_terrain`, as `skyfuse terrain` does) and
publishes version n on `maps/<mid>/cloud` and `maps/<mid>/dem` through
latest publishers, so a robot that joins late gets it at once:

    registered/** ──▶ inbox ──▶ worker: fuse, build, publish ──▶ maps/<mid>/{cloud,dem}
    missions/*/plan, missions/*/status ──┘        queryables maps/*/{cloud,dem} ◀── latest version

The Zenoh callbacks only check and queue; the worker does the rest, so a
slow build never runs on Zenoh's threads and never drops a chunk: chunks
that come during a build wait in the (unbounded) inbox and are fused, all
together, before the next one. Versions count from 1 (from the store's
latest + 1 with a store) and only increase. The version built once the
mission is done and every leaf agent's last chunk is in (or no chunk came for
`final_grace_s` since done and since the last one, with registration holding no
agent's chunks) is `final`; later chunks are
ignored with a log line.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from mapping.cloud import CloudError, PointCloud
from mapping.terrain.dem import GridSizeError
from mapping.terrain.pipeline import TerrainConfig, build_terrain
from registration.fusion import FusedMapBuilder, FusionConfig, FusionError
from services.bus.chunks import Chunk, check_chunk_key, decode_chunk
from services.bus.codec import (
    MAX_BULK_BYTES,
    Encoded,
    PayloadError,
    encode_cloud,
    encode_message,
    encode_raster,
    no_payload,
)
from services.bus.keys import MapKey, MapLayer, MapVersionKey
from services.bus.session import Bus, asked_key
from services.map_versions import (
    NO_MAP_YET,
    UNKNOWN_MISSION,
    MapQuery,
    MapVersion,
    MapVersionMeta,
    decode_query,
    is_final,
    publish_due,
    terrain_raster,
)
from services.operator import STATUSES, PlanMessage, Status, plans_only
from services.registration_service import CORRECTIONS, CorrectionsMessage
from services.store import Bounds, MissionState, MissionStore, StoreError
from tst.model import node_from_dict

log = logging.getLogger(__name__)

LAYERS: tuple[MapLayer, ...] = ("cloud", "dem")


class MapsServiceConfig(BaseModel):
    """How often versions go out, how long a done mission waits for lost last chunks, fusion and terrain."""

    model_config = ConfigDict(extra="forbid")
    publish_interval_s: float = Field(2.0, gt=0, description="at most one version per this many seconds")
    final_grace_s: float = Field(
        60.0,
        ge=0,
        description="after done, how long no chunk may come before missing last chunks are given up (registration "
        "may be minutes into an agent's backlog)",
    )
    max_chunk_bytes: int = Field(
        256 << 20,
        gt=0,
        le=MAX_BULK_BYTES,
        description="larger registered chunks are dropped with a log line (Zenoh itself drops what passes its "
        "largest message unseen)",
    )
    fusion: FusionConfig = FusionConfig()
    terrain: TerrainConfig = TerrainConfig()


@dataclass
class MissionMap:
    """One mission's map so far, and what decides its next version."""

    id: str
    builder: FusedMapBuilder
    next_version: int = 1
    points: int = 0  # input points fused
    new_points: bool = False  # since the last version
    leaf_agents: frozenset[str] = frozenset()
    plan_version: int = 0
    finished: set[str] = field(default_factory=set)  # agents whose last chunk came
    done_at: float | None = None  # monotonic time the mission was seen done
    last_chunk_at: float | None = None  # monotonic time of the last chunk fused
    pending: frozenset[str] = frozenset()  # agents registration still holds chunks of (missions/<mid>/corrections)
    ended: MissionState | None = None  # failed or aborted: no final version
    last_publish: float | None = None
    final_sent: bool = False
    latest: MapVersion | None = None


class MapsService:
    """The maps role on `bus`, with map versions recorded in `store` when given; a context manager."""

    def __init__(
        self,
        bus: Bus,
        config: MapsServiceConfig | None = None,
        store: MissionStore | None = None,
        listeners: Sequence[Callable[[MapVersion], None]] = (),  # also given each version, e.g. the ROS 2 topics
    ) -> None:
        self.bus = bus
        self._listeners = tuple(listeners)
        self.keys = bus.keys
        self.config = config or MapsServiceConfig()
        self.store = store
        self._inbox: queue.Queue[tuple[str, Any] | None] = queue.Queue()  # unbounded: a slow build drops nothing
        self._missions: dict[str, MissionMap] = {}  # the worker's own, as is _plans
        self._plans: dict[str, Any] = {}  # each mission's latest plan root, to record the mission in a store
        self._lock = threading.Lock()  # guards what the queryables read: _latest, _encoded, _known
        self._latest: dict[str, MapVersion] = {}
        self._encoded: dict[tuple[str, MapLayer], Encoded] = {}
        self._known: set[str] = set()
        self._publishers: dict[tuple[str, MapLayer], Any] = {}
        self._declared: list[Any] = []
        self._worker: threading.Thread | None = None

    def start(self) -> MapsService:
        """Start the worker, subscribe chunks, plans and statuses, answer the map queries, show the service alive."""
        if self._worker is not None:
            raise RuntimeError("the maps service is already started")
        self._worker = threading.Thread(target=self._work, name="maps-worker", daemon=True)
        self._worker.start()
        keys, declare = self.keys, self._declared.append
        limit = self.config.max_chunk_bytes
        declare(self.bus.subscribe(keys.every_registered(), lambda p, e: decode_chunk(p, e, limit), self._on_chunk))
        declare(self.bus.subscribe_latest(keys.every_mission("plan"), plans_only, self._on_plan))
        declare(self.bus.subscribe_latest(keys.every_mission("status"), STATUSES.decode, self._on_status))
        declare(self.bus.subscribe_latest(keys.every_mission("corrections"), CORRECTIONS.decode, self._on_corrections))
        for layer in LAYERS:
            declare(self.bus.answer(keys.every_map(layer), decode_query, self._responder(layer)))
        declare(self.bus.answer(keys.every_map_version(), no_payload, self._answer_version))
        declare(self.bus.token(keys.service_alive("maps")))
        return self

    def close(self, timeout_s: float = 10.0) -> None:
        """Stop listening, let the worker finish the build under way, then stop it."""
        declared, self._declared = self._declared, []
        for entity in reversed(declared):
            try:
                entity.undeclare()
            except Exception as exc:  # gone with its session already
                log.debug("undeclaring %r: %s", entity, exc)
        if self._worker is not None:
            self._inbox.put(None)
            self._worker.join(timeout_s)  # a daemon: a build still running cannot hold the exit
            self._worker = None

    def __enter__(self) -> MapsService:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def latest(self, mission: str) -> MapVersion | None:
        """The latest version published for `mission`, or None."""
        with self._lock:
            return self._latest.get(mission)

    # Zenoh callbacks: check, note the mission, queue

    def _on_chunk(self, key: str, chunk: Chunk) -> None:
        try:
            check_chunk_key(self.keys, key, chunk.meta)
        except PayloadError as exc:
            log.warning("dropped a chunk on %s: %s", key, exc)
            return
        self._heard(chunk.meta.mission)
        self._inbox.put(("chunk", chunk))

    def _on_plan(self, key: str, plan: PlanMessage | None) -> None:
        if plan is None:
            return  # delegation failed: there is no plan to map
        self._heard(plan.mission)
        self._inbox.put(("plan", plan))

    def _on_status(self, key: str, status: Status) -> None:
        self._heard(status.mission)
        self._inbox.put(("status", status))

    def _on_corrections(self, key: str, corrections: CorrectionsMessage) -> None:
        self._inbox.put(("corrections", corrections))

    def _heard(self, mission: str) -> None:
        with self._lock:
            self._known.add(mission)

    # queryables

    def _answer_version(self, key: str, _: None) -> Encoded | None:
        """The latest version's meta of the mission asked (`maps/<mid>/version`); `maps/*/version` gets every one."""
        parsed = asked_key(self.keys, key, MapVersionKey, "a map version's")
        with self._lock:
            latest, known = self._latest.get(parsed.mission), parsed.mission in self._known
        if latest is None:
            what = NO_MAP_YET if known else UNKNOWN_MISSION
            raise PayloadError(f"{what}: mission {parsed.mission}")
        return encode_message(latest.meta)

    def _responder(self, layer: MapLayer):
        def respond(key: str, query: MapQuery | None) -> Encoded:
            parsed = asked_key(self.keys, key, MapKey, "a map layer's")
            mission = parsed.mission
            with self._lock:
                latest, whole, known = (
                    self._latest.get(mission),
                    self._encoded.get((mission, layer)),
                    mission in self._known,
                )
            if latest is None or whole is None:
                if known:
                    raise PayloadError(f"{NO_MAP_YET} of mission {mission}: no version is built yet")
                raise PayloadError(f"{UNKNOWN_MISSION} {mission}: this maps service has heard nothing of it")
            if query is None:
                return whole
            return _encoded(latest.cropped(query.bbox), layer)

        return respond

    # the worker

    def _work(self) -> None:
        while True:
            try:
                items = [self._inbox.get(timeout=0.2)]
            except queue.Empty:
                items = []
            while True:  # all that came during the last build, fused together
                try:
                    items.append(self._inbox.get_nowait())
                except queue.Empty:
                    break
            if None in items:
                return
            try:
                self._take(items)
                for mission in list(self._missions.values()):
                    self._maybe_publish(mission, time.monotonic())
            except Exception:
                log.exception("the maps worker failed; it goes on with the next messages")

    def _mission(self, mission_id: str) -> MissionMap:
        mission = self._missions.get(mission_id)
        if mission is None:
            mission = MissionMap(mission_id, FusedMapBuilder(self.config.fusion), self._stored_version(mission_id) + 1)
            self._missions[mission_id] = mission
        return mission

    def _take(self, items: list[tuple[str, Any]]) -> None:
        chunks: dict[str, list[Chunk]] = {}
        for kind, value in items:
            if kind == "chunk":
                chunks.setdefault(value.meta.mission, []).append(value)
            elif kind == "plan":
                self._take_plan(value)
            elif kind == "status":
                self._take_status(value)
            elif kind == "corrections":
                pending = (agent for agent, entry in value.agents.items() if entry.state == "pending")
                self._mission(value.mission).pending = frozenset(pending)
        for mission_id, batch in chunks.items():
            self._fuse(self._mission(mission_id), batch)

    def _take_plan(self, plan: PlanMessage) -> None:
        mission = self._mission(plan.mission)
        if plan.plan_version <= mission.plan_version:
            return
        try:
            root = node_from_dict(plan.tst)
        except (ValidationError, RecursionError) as exc:
            log.warning("mission %s: plan version %d does not parse: %s", plan.mission, plan.plan_version, exc)
            return
        mission.plan_version = plan.plan_version
        mission.leaf_agents = frozenset(n.agent for _, n in root.walk() if n.kind == "scan-map-single" and n.agent)
        self._plans[plan.mission] = root

    def _take_status(self, status: Status) -> None:
        mission = self._mission(status.mission)
        if status.state == MissionState.DONE and mission.done_at is None:
            mission.done_at = time.monotonic()
        elif status.state in (MissionState.FAILED, MissionState.ABORTED) and mission.ended is None:
            mission.ended = status.state
            log.info(
                "mission %s %s: its map stays at version %d",
                status.mission,
                status.state.value,
                mission.next_version - 1,
            )

    def _fuse(self, mission: MissionMap, chunks: list[Chunk]) -> None:
        if mission.final_sent:
            log.warning("mission %s: ignored %d chunk(s) after its final map version", mission.id, len(chunks))
            return
        mission.last_chunk_at = time.monotonic()
        groups: dict[tuple[str, str], list[PointCloud]] = {}
        for chunk in chunks:
            groups.setdefault((chunk.meta.agent, chunk.meta.sensor), []).append(chunk.cloud)
            if chunk.meta.last:
                mission.finished.add(chunk.meta.agent)
        for (agent, sensor), clouds in groups.items():
            try:
                added = mission.builder.add(agent, PointCloud.concatenate(clouds), sensor)
            except (FusionError, CloudError):  # one bad chunk must not cost the others: add them one by one
                added = sum(self._fuse_one(mission, agent, sensor, cloud) for cloud in clouds)
            mission.points += added
            mission.new_points |= added > 0

    def _fuse_one(self, mission: MissionMap, agent: str, sensor: str, cloud: PointCloud) -> int:
        try:
            return mission.builder.add(agent, cloud, sensor)
        except FusionError as exc:
            log.warning("mission %s: dropped a chunk of %s: %s", mission.id, agent, exc)
            return 0

    def _maybe_publish(self, mission: MissionMap, now: float) -> None:
        if mission.final_sent or mission.ended is not None:
            return
        quiet_for = 0.0 if mission.done_at is None else now - max(mission.done_at, mission.last_chunk_at or 0.0)
        final = is_final(
            mission.done_at is not None,
            mission.leaf_agents,
            frozenset(mission.finished),
            quiet_for,
            self.config.final_grace_s,
            mission.pending,
        )
        if not publish_due(now, mission.last_publish, self.config.publish_interval_s, mission.new_points, final):
            return
        if mission.new_points or mission.latest is None:
            built = self._build(mission)
            if built is None:
                return
            cloud, dem = built
        else:  # done with nothing new since: the last build, now final
            cloud, dem = mission.latest.cloud, mission.latest.dem
        meta = MapVersionMeta(mission=mission.id, map_version=mission.next_version, final=final, points=len(cloud))
        self._publish(mission, MapVersion(meta, cloud, dem))
        mission.last_publish, mission.final_sent = time.monotonic(), final

    def _build(self, mission: MissionMap):
        mission.new_points = False
        if mission.points == 0:
            return None
        started = time.monotonic()
        try:
            fused = mission.builder.result().cloud
            terrain = build_terrain(fused, self.config.terrain, aligned=True)  # versions share cells
        except (CloudError, GridSizeError, FusionError) as exc:
            log.warning("mission %s: no terrain from %d fused points yet: %s", mission.id, mission.points, exc)
            return None
        log.info(
            "mission %s: terrain of %d fused points built in %.2f s", mission.id, len(fused), time.monotonic() - started
        )
        return fused, terrain_raster(terrain)

    def _publish(self, mission: MissionMap, version: MapVersion) -> None:
        encoded = {layer: _encoded(version, layer) for layer in LAYERS}
        if self.store is not None:
            self._record(version)
        with self._lock:
            self._latest[mission.id] = version
            for layer in LAYERS:
                self._encoded[(mission.id, layer)] = encoded[layer]
        for layer in LAYERS:
            publisher = self._publishers.get((mission.id, layer))
            if publisher is None:
                key = self.keys.map(mission.id, layer)
                publisher = self.bus.latest_publisher(key, encoded[layer].encoding)
                self._publishers[(mission.id, layer)] = publisher
            publisher.put(encoded[layer].payload)
        for listener in self._listeners:
            try:
                listener(version)
            except Exception:  # a listener's failure costs the bus's version nothing
                log.exception("mission %s: a map version listener failed", mission.id)
        mission.latest, mission.next_version = version, mission.next_version + 1
        meta = version.meta
        log.info(
            "mission %s: map version %d%s, %d points",
            mission.id,
            meta.map_version,
            " (final)" * meta.final,
            meta.points,
        )

    # the store: version numbers that survive a restart, files beside it

    def _stored_version(self, mission_id: str) -> int:
        if self.store is None:
            return 0
        try:
            return max((v.version for layer in LAYERS if (v := self.store.latest_map(mission_id, layer))), default=0)
        except StoreError:  # a mission this store has not seen: numbering starts at 1
            return 0

    def _record(self, version: MapVersion) -> None:
        from services.map_files import version_folder, write_map_version
        from services.map_versions import cloud_bounds, raster_bounds

        store, meta = self.store, version.meta
        mission_dir = store.maps_dir / meta.mission
        try:
            self._ensure_stored_mission(meta.mission)
            write_map_version(mission_dir, version)
            relative = version_folder(mission_dir, meta.map_version).relative_to(store.maps_dir)
            for layer, name, bounds, count in (
                ("cloud", "cloud.laz", cloud_bounds(version.cloud), len(version.cloud)),
                ("dem", "dem.tif", raster_bounds(version.dem), version.dem.shape[0] * version.dem.shape[1]),
            ):
                if layer == "cloud" and count == 0:
                    continue
                box = Bounds(min_x=bounds[0], min_y=bounds[1], max_x=bounds[2], max_y=bounds[3])
                crs = version.dem.crs.to_string()
                store.add_map_version(meta.mission, layer, meta.map_version, f"{relative}/{name}", box, crs, count)
        except (StoreError, OSError, ValueError) as exc:  # the version still goes out on the bus
            log.error("mission %s: map version %d not stored: %s", meta.mission, meta.map_version, exc)

    def _ensure_stored_mission(self, mission_id: str) -> None:
        """A maps service with a store of its own has not seen the operator's missions: record it from its plan."""
        try:
            self.store.mission(mission_id)
            return
        except StoreError:
            pass
        plan = self._plans.get(mission_id)
        if plan is None:
            raise StoreError(f"mission {mission_id!r} is not in {self.store.path}, and no plan of it came to record it")
        self.store.add_mission(plan, mission_id=mission_id)
        log.info("mission %s recorded in %s from its plan, for its map versions", mission_id, self.store.path)


def _encoded(version: MapVersion, layer: MapLayer) -> Encoded:
    meta = version.meta.model_dump(mode="json")
    return encode_cloud(version.cloud, meta) if layer == "cloud" else encode_raster(version.dem, meta)
