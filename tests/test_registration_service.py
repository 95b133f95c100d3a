"""`skyfuse serve registration` as its own OS process, a client of a router in the test: chunks in, corrected
chunks and corrections out, bad payloads dropped with a log line. Every wait has a timeout.

The slow test flies the fixture of tests/registration_flights.py: an RTK anchor's LiDAR chunks and a camera
agent's chunks with a known 2.2 m GNSS bias, from one simulated world, published as the agents publish them.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import zenoh

from mapping.cloud import PointCloud
from services.bus.chunks import ChunkMeta, decode_chunk, encode_chunk
from services.bus.codec import CLOUD_ENCODING, Encoded, encode_cloud
from services.registration_service import CORRECTIONS
from tests.bus_peers import router_session

ROOT = Path(__file__).resolve().parents[1]
WAIT_S = 30.0  # generous on two shared cores; a hang still fails
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
MAX_CHUNK_BYTES = 4 << 20
MISSION = "m-reg"
UTM_33N = "EPSG:32633"


class Service:
    """The running process, its stderr lines as they come, and what it published."""

    def __init__(self, process: subprocess.Popen):
        self.process = process
        self.log: list[str] = []
        self.registered: dict[tuple[str, int], object] = {}
        self.corrections: list = []
        self.lock = threading.Lock()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.process.stderr:
            with self.lock:
                self.log.append(line)

    def wait_for(self, what: str, condition, timeout_s: float = WAIT_S):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                got = condition()
            if got:
                return got
            time.sleep(0.05)
        pytest.fail(f"no {what} within {timeout_s} s; the service's log:\n{''.join(self.log)}")

    def logged(self, text: str) -> int:
        return sum(text in line for line in self.log)


@pytest.fixture
def service(tmp_path):
    """A router here, `skyfuse serve registration` as a client of it; SIGTERM must stop it promptly and cleanly."""
    with serving(tmp_path) as running:
        yield running


@contextmanager
def serving(tmp_path, *options: str):
    config = tmp_path / "registration.yaml"
    config.write_text(f"max_chunk_bytes: {MAX_CHUNK_BYTES}\n")
    with router_session() as bus:
        process = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "serve", "registration", "-m", "client", "-e", bus.endpoint]
            + ["--registration-config", str(config), *options],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=ENV,
            cwd=ROOT,
        )
        try:
            running = Service(process)
            alive = threading.Event()
            bus.watch_alive(bus.keys.service_alive("registration"), lambda key, up: up and alive.set())
            if not alive.wait(WAIT_S):
                process.kill()
                pytest.fail(f"the service never came up: {process.communicate(timeout=WAIT_S)}")

            def on_registered(key, chunk):
                with running.lock:
                    running.registered[chunk.meta.agent, chunk.meta.seq] = chunk

            def on_corrections(key, message):
                with running.lock:
                    running.corrections.append(message)

            bus.subscribe(bus.keys.every_registered(MISSION), decode_chunk, on_registered)
            bus.subscribe_latest(bus.keys.corrections(MISSION), CORRECTIONS.decode, on_corrections)
            time.sleep(0.5)  # the subscriptions reach the router before anything is published
            yield bus, running
            started = time.monotonic()
            process.send_signal(signal.SIGTERM)
            process.wait(timeout=WAIT_S)
            assert process.returncode == 0, "".join(running.log)
            assert time.monotonic() - started < 10.0, "serve registration took too long to stop"
        finally:
            if process.poll() is None:
                process.kill()
                process.wait(timeout=WAIT_S)


def chunk(agent: str, seq: int, cloud: PointCloud, anchor: bool, last: bool = False, mission=MISSION) -> Encoded:
    meta = ChunkMeta(mission=mission, agent=agent, seq=seq, sensor="lidar" if anchor else "camera", anchor=anchor)
    return encode_chunk(cloud, meta.model_copy(update={"last": last, "sent_at": time.time()}))


def small_cloud(offset: float = 0.0) -> PointCloud:
    xy = np.random.default_rng(0).uniform(0, 50, (500, 2)) + [500_000.0 + offset, 6_480_000.0]
    return PointCloud(np.column_stack([xy, np.full(500, 120.0)]), UTM_33N, None, {"time": np.arange(500.0)})


def bad_payloads(bus) -> list[tuple[str, Encoded]]:
    """A malformed chunk, an unknown kind, a wrong version and an oversized payload, each on a chunk's key."""
    cloud = small_cloud()
    meta = ChunkMeta(mission=MISSION, agent="rtk", seq=0, anchor=True).model_dump(mode="json")
    key = bus.keys.cloud(MISSION, "rtk", 0)
    return [
        (key, Encoded(b"SKYB\x00\x00not a cloud", CLOUD_ENCODING)),
        (key, encode_cloud(cloud, {**meta, "kind": "map-version"})),
        (key, encode_cloud(cloud, {**meta, "version": 2})),
        (key, Encoded(bytes(MAX_CHUNK_BYTES + 1024), CLOUD_ENCODING)),
    ]


def put(bus, key: str, encoded: Encoded) -> None:
    bus.session.put(key, encoded.payload, encoding=encoded.encoding, congestion_control=zenoh.CongestionControl.BLOCK)


def test_bad_payloads_are_each_dropped_with_a_log_line_and_the_next_valid_chunk_still_goes_through(service):
    bus, running = service
    for key, encoded in bad_payloads(bus):
        put(bus, key, encoded)
    # A chunk whose header says it is another agent's, on rtk's key, is dropped too.
    put(bus, bus.keys.cloud(MISSION, "rtk", 1), chunk("other", 1, small_cloud(), anchor=True))
    put(bus, bus.keys.cloud(MISSION, "rtk", 0), chunk("rtk", 0, small_cloud(), anchor=True))

    got = running.wait_for("registered chunk", lambda: running.registered.get(("rtk", 0)))
    assert np.array_equal(got.cloud.world_xyz, small_cloud().world_xyz) and got.meta.anchor
    assert running.logged("dropped a payload on") == 4, "".join(running.log)
    for problem in ("kind", "version", "over the limit of 4,194,304"):
        assert any(problem in line and "dropped a payload" in line for line in running.log), problem
    assert running.logged("dropped a chunk on") == 1
    message = running.wait_for("corrections", lambda: running.corrections and running.corrections[-1])
    assert message.mission == MISSION and message.agents["rtk"].state == "anchor"
    assert message.agents["rtk"].matrix == np.eye(4).tolist() and message.agents["rtk"].points == 500


def test_an_agent_with_no_overlap_is_reported_pending_with_the_reason(service):
    bus, running = service
    put(bus, bus.keys.cloud(MISSION, "rtk", 0), chunk("rtk", 0, small_cloud(), anchor=True))
    put(bus, bus.keys.cloud(MISSION, "gnss", 0), chunk("gnss", 0, small_cloud(offset=5_000.0), anchor=False))

    message = running.wait_for(
        "gnss in the corrections",
        lambda: running.corrections and "gnss" in running.corrections[-1].agents and running.corrections[-1],
    )
    assert message.agents["gnss"].state == "pending"
    assert "0 of its points lie over the map so far" in message.agents["gnss"].reason
    time.sleep(0.5)
    assert ("gnss", 0) not in running.registered and ("rtk", 0) in running.registered


def test_with_a_store_the_corrections_are_stored_for_the_missions_it_knows(tmp_path):
    from services.inputs import read_tst
    from services.store import MissionStore

    store_file = tmp_path / "missions.db"
    with MissionStore(store_file) as store:
        store.add_mission(read_tst(ROOT / "examples/motala/goal.json"), mission_id=MISSION)
    with serving(tmp_path, "--store", str(store_file)) as (bus, running):
        put(bus, bus.keys.cloud(MISSION, "rtk", 0), chunk("rtk", 0, small_cloud(), anchor=True))
        put(
            bus, bus.keys.cloud("m-unknown", "rtk", 0), chunk("rtk", 0, small_cloud(), anchor=True, mission="m-unknown")
        )
        running.wait_for("corrections", lambda: running.corrections)
        running.wait_for("the unknown mission's warning", lambda: running.logged("is not stored"))
    with MissionStore(store_file) as store:
        stored = store.latest_corrections(MISSION)
    assert set(stored) == {"rtk"} and np.array_equal(stored["rtk"].matrix, np.eye(4))


@pytest.mark.slow
def test_the_agents_gnss_bias_is_corrected_against_the_rtk_anchor_to_within_0_2_m(service):
    from tests.registration_flights import AGENT_BIAS, agent_chunks, anchor_chunks

    bus, running = service
    anchor, agent = anchor_chunks(), agent_chunks()
    # As two agents flying at once publish: interleaved in time, each in its own seq order.
    order = sorted(
        [("rtk", i, c, True) for i, c in enumerate(anchor)] + [("gnss", i, c, False) for i, c in enumerate(agent)],
        key=lambda item: item[1] / (len(anchor) if item[0] == "rtk" else len(agent)),
    )
    for name, seq, cloud, is_anchor in order:
        last = seq == (len(anchor) if is_anchor else len(agent)) - 1
        put(bus, bus.keys.cloud(MISSION, name, seq), chunk(name, seq, cloud, is_anchor, last))

    total = len(anchor) + len(agent)
    running.wait_for("every registered chunk", lambda: len(running.registered) == total, timeout_s=180.0)
    message = running.wait_for(
        "gnss registered",
        lambda: (
            running.corrections
            and running.corrections[-1].agents.get("gnss")
            and running.corrections[-1].agents["gnss"].state == "registered"
            and running.corrections[-1]
        ),
    )
    gnss = message.agents["gnss"]
    assert np.abs(np.array(gnss.translation_m) + AGENT_BIAS).max() < 0.2, gnss
    assert gnss.fitness > 0.9 and gnss.inlier_rmse_m < 1.0
    assert message.agents["rtk"].state == "anchor"
    for seq, cloud in enumerate(agent):  # shifted back by the correction, header kept
        out = running.registered["gnss", seq]
        assert out.meta.seq == seq and not out.meta.anchor and out.meta.last == (seq == len(agent) - 1)
        assert np.abs(out.cloud.world_xyz - cloud.world_xyz + AGENT_BIAS).max() < 0.2
    for seq, cloud in enumerate(anchor):
        assert np.array_equal(running.registered["rtk", seq].cloud.world_xyz, cloud.world_xyz)


def test_the_first_chunks_wait_for_an_anchor_and_the_anchor_goes_first():
    from types import SimpleNamespace

    from services.bus.chunks import Chunk
    from services.bus.keys import Keys
    from services.registration_service import RegistrationService, RegistrationServiceConfig

    xyz = np.array([[500_000.0, 6_480_000.0, 100.0]])
    cloud = PointCloud(xyz, "EPSG:32633")

    def job(mission, agent, anchor=False):
        meta = ChunkMeta(mission=mission, agent=agent, seq=0, anchor=anchor)
        return Keys().cloud(mission, agent, 0), Chunk(cloud=cloud, meta=meta)

    service = RegistrationService(SimpleNamespace(keys=Keys()), RegistrationServiceConfig(anchor_wait_s=0.3))
    gnss = job("m1", "uav-gnss")
    assert service._due(gnss) == []  # held: an RTK agent may be a few seconds behind
    rtk = job("m1", "uav-rtk", anchor=True)
    assert service._due(rtk) == [rtk, gnss]  # the anchor first, so it anchors the map
    alone = job("m2", "uav-gnss")
    assert service._due(alone) == []
    time.sleep(0.35)
    assert service._due(()) == [alone]  # no anchor came: the first agent heard stands in
