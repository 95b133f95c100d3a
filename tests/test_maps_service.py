"""The maps service over the bus: a router session in the test, `skyfuse serve maps` and the robot's
`skyfuse map follow|get` as separate OS processes on loopback.

The test stands in for registration: it publishes registered chunks of a simulated parking lot (mapping.sim,
whose true ground height is known) placed in UTM 33N, two agents' strips of it, with the mission's plan and
status. Every wait has a timeout, so a hang fails its test instead of the suite.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pyproj
import pytest

from mapping.cloud import PointCloud
from mapping.sim import ParkingLot
from services.bus.chunks import ChunkMeta, encode_chunk
from services.bus.codec import CLOUD_ENCODING, JSON_ENCODING, Encoded, encode_message
from services.bus.session import BusConfig, Mode, open_session
from services.map_versions import MAP_VERSIONS, decode_dem_layer
from services.operator import PlanMessage, Status
from services.store import MissionState
from tests.bus_peers import expect_line, router_session, run_cli

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
WAIT_S = 60.0  # generous on two shared cores; a hang still fails
CRS = pyproj.CRS.from_epsg(32633)
OFFSET = np.array([500_000.0, 6_480_000.0, 100.0])  # the lot's local metres → UTM 33N, near Motala
LOT = ParkingLot()
LOT_M = (0.0, 0.0, *LOT.size_m)  # the region, in local metres
REGION = (OFFSET[0], OFFSET[1], OFFSET[0] + LOT.size_m[0], OFFSET[1] + LOT.size_m[1])  # … in UTM


def _skyfuse(*args: str, timeout: float = WAIT_S) -> subprocess.CompletedProcess:
    return run_cli(*args, timeout=timeout)


def _start(*args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "services.cli", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=ENV,
        cwd=ROOT,
    )


class Lines:
    """A process's stderr read on a thread, so a test can wait for a log line while the process runs."""

    def __init__(self, stream) -> None:
        self.lines: list[str] = []
        self._thread = threading.Thread(target=self._read, args=(stream,), daemon=True)
        self._thread.start()

    def _read(self, stream) -> None:
        for line in stream:
            self.lines.append(line)

    def wait_for(self, text: str, timeout_s: float = WAIT_S) -> str:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for line in self.lines:
                if text in line:
                    return line
            time.sleep(0.05)
        pytest.fail(f"no log line with {text!r}; got:\n{''.join(self.lines[-30:])}")

    def count(self, text: str) -> int:
        return sum(text in line for line in self.lines)


@pytest.fixture(scope="module")
def bus():
    """The router, in the test's own session: the test publishes registration's chunks on it."""
    with router_session() as router:
        yield router


@pytest.fixture(scope="module")
def maps(bus):
    """`skyfuse serve maps` as a client of the test's router; SIGTERM must stop it promptly and cleanly."""
    serve = _start("serve", "maps", "--mode", "client", "-e", bus.endpoint)
    log = Lines(serve.stderr)
    try:
        expect_line(serve, "serving maps on " + bus.endpoint, WAIT_S, "serve maps")
        _wait_for_token(bus, "maps")
        yield log
        serve.send_signal(signal.SIGTERM)
        serve.wait(timeout=WAIT_S)
        assert serve.returncode == 0, "".join(log.lines)
    finally:
        if serve.poll() is None:
            serve.kill()
            serve.wait(timeout=WAIT_S)


def _next_line(process: subprocess.Popen, timeout_s: float = WAIT_S) -> str:
    """The process's next stdout line within `timeout_s`, or '' (a reader thread: readline alone could hang)."""
    line: list[str] = []
    reader = threading.Thread(target=lambda: line.append(process.stdout.readline()), daemon=True)
    reader.start()
    reader.join(timeout_s)
    return line[0] if line else ""


def _wait_for_token(bus, service: str) -> None:
    seen = threading.Event()
    bus.watch_alive(bus.keys.service_alive(service), lambda key, alive: alive and seen.set())
    assert seen.wait(WAIT_S), f"the {service} service's token did not appear"


def _lot_cloud(seed: int = 1) -> np.ndarray:
    """A few tens of thousands of points of the parking lot, in UTM."""
    return LOT.simulate(density_per_m2=12.0, seed=seed).xyz_m + OFFSET


def _strips(xyz: np.ndarray, agents: tuple[str, ...], per_agent: int) -> list[tuple[str, int, np.ndarray]]:
    """(agent, seq, points) chunks: the lot cut into west-to-east strips, the west half flown by the first agent."""
    order = np.argsort(xyz[:, 0])
    strips = np.array_split(order, len(agents) * per_agent)
    return [(agents[k // per_agent], k % per_agent, xyz[strips[k]]) for k in range(len(strips))]


def _chunk(mission: str, agent: str, seq: int, xyz: np.ndarray, last: bool) -> Encoded:
    meta = ChunkMeta(mission=mission, agent=agent, seq=seq, leaf=f"leaf-{agent}", last=last, sent_at=time.time())
    return encode_chunk(PointCloud(xyz, CRS), meta)


def _plan(mission: str, agents: tuple[str, ...]) -> PlanMessage:
    """A plan whose scan-map-single leaves over the lot are flown by `agents`."""
    to_lonlat = pyproj.Transformer.from_crs(CRS, "EPSG:4326", always_xy=True)
    x0, y0, x1, y1 = REGION
    ring = [list(to_lonlat.transform(x, y)) for x, y in ((x0, y0), (x1, y0), (x1, y1), (x0, y1), (x0, y0))]
    region = {"type": "Polygon", "coordinates": [ring]}
    leaves = [{"kind": "scan-map-single", "agent": a, "params": {"region": region}} for a in agents]
    return PlanMessage(mission=mission, plan_version=1, tst={"kind": "conc", "children": leaves})


class Mission:
    """One mission as the operator and registration would show it to the maps service."""

    def __init__(self, bus, mission: str, agents: tuple[str, ...] = ("uav-a", "uav-b")) -> None:
        self.bus, self.id, self.agents = bus, mission, agents
        keys = bus.keys
        self.status = bus.latest_publisher(keys.status(mission), JSON_ENCODING)
        plan = bus.latest_publisher(keys.plan(mission), JSON_ENCODING)
        plan.put(encode_message(_plan(mission, agents)).payload)

    def state(self, state: MissionState) -> None:
        self.status.put(encode_message(Status(mission=self.id, state=state)).payload)

    def send(self, agent: str, seq: int, xyz: np.ndarray, last: bool = False) -> None:
        self.bus.put(self.bus.keys.registered(self.id, agent, seq), _chunk(self.id, agent, seq, xyz, last))


def _latest_dem(bus, mission: str):
    """(map_version, final) of the service's latest dem of `mission`, or None (an error reply, or no answer)."""
    answers = bus.ask(bus.keys.map(mission, "dem"), None, decode_dem_layer, 10.0)
    values = [a.value for a in answers if a.value is not None]
    return (values[0][0].map_version, values[0][0].final) if values else None


def _wait_version(bus, mission: str, above: int, timeout_s: float = WAIT_S) -> int:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        latest = _latest_dem(bus, mission)
        if latest is not None and latest[0] > above:
            return latest[0]
        time.sleep(0.2)
    pytest.fail(f"no version of {mission} above {above} within {timeout_s} s")


def _read_dem(path: Path):
    import rasterio

    with rasterio.open(path) as tif:
        bands = {tif.descriptions[i]: tif.read(i + 1) for i in range(tif.count)}
        return bands, tif.bounds, tif.transform, tif.crs


def test_a_robot_follows_the_versions_up_to_the_final_map_and_a_late_robot_gets_it_at_once(bus, maps, tmp_path):
    mission = Mission(bus, "lot-1")
    mission.state(MissionState.FLYING)
    follow_dir = tmp_path / "follow"
    follow = _start("map", "follow", mission.id, "--out", str(follow_dir), "--timeout", str(WAIT_S), "-e", bus.endpoint)
    try:
        expect_line(follow, f"following the map of mission {mission.id} into {follow_dir}", WAIT_S, "map follow")
        chunks = _strips(_lot_cloud(), mission.agents, per_agent=3)
        first, rest = chunks[:2], chunks[2:]  # the west strips of uav-a first
        for agent, seq, xyz in first:
            mission.send(agent, seq, xyz)
        line = _next_line(follow)
        assert line.startswith(f"wrote {follow_dir / 'v0001'}: map version 1"), line
        for k, (agent, seq, xyz) in enumerate(rest):
            mission.send(agent, seq, xyz, last=seq == 2)
            if k == 1:
                time.sleep(2.5)  # one publish interval: a version in between
        mission.state(MissionState.DONE)
        out, err = follow.communicate(timeout=WAIT_S)
        assert follow.returncode == 0, err
    finally:
        if follow.poll() is None:
            follow.kill()
            follow.communicate()

    folders = sorted(follow_dir.iterdir())
    numbers = [int(f.name[1:]) for f in folders]
    assert len(numbers) >= 2 and numbers == sorted(set(numbers)) and numbers[0] == 1, numbers
    for folder in folders:
        assert sorted(p.name for p in folder.iterdir()) == ["cloud.laz", "dem.tif", "version.json"]
    infos = [json.loads((f / "version.json").read_text()) for f in folders]
    for folder in folders:  # every version's cells on one lattice: a robot can overlay them cell by cell
        transform = _read_dem(folder / "dem.tif")[2]
        assert transform.c % 0.5 == 0.0 and transform.f % 0.5 == 0.0, (folder.name, transform)
    assert [i["final"] for i in infos] == [False] * (len(infos) - 1) + [True]
    assert infos[0]["points"] < infos[-1]["points"]

    # The final map covers the region, and its DEM is the lot's true ground within the sensor noise.
    bands, bounds, transform, crs = _read_dem(folders[-1] / "dem.tif")
    assert crs.to_epsg() == 32633
    cell = transform.a
    assert bounds.left <= REGION[0] + cell and bounds.bottom <= REGION[1] + cell
    assert bounds.right >= REGION[2] - cell and bounds.top >= REGION[3] - cell
    assert list(bands) == ["elevation", "variance", "traversability"]
    rows, cols = np.indices(bands["elevation"].shape)
    x = transform.c + (cols + 0.5) * cell - OFFSET[0]
    y = transform.f - (rows + 0.5) * cell - OFFSET[1]
    inside = (x > 1) & (x < LOT.size_m[0] - 1) & (y > 1) & (y < LOT.size_m[1] - 1)
    known = inside & np.isfinite(bands["elevation"])
    assert known.sum() > 0.9 * inside.sum()
    error = bands["elevation"][known] - (LOT.height(x[known], y[known]) + OFFSET[2])
    assert np.median(np.abs(error)) < 0.05, np.median(np.abs(error))

    # A robot that joins late gets the latest (final) version at once.
    started = time.monotonic()
    late = _skyfuse("map", "get", mission.id, "--out", str(tmp_path / "late"), "-e", bus.endpoint)
    assert late.returncode == 0, late.stderr
    assert time.monotonic() - started < 20.0
    latest = tmp_path / "late" / folders[-1].name
    assert json.loads((latest / "version.json").read_text())["final"] is True
    assert (latest / "dem.tif").read_bytes()[:4] in (b"II*\x00", b"MM\x00*")

    # `maps/<mid>/version` says which version is the latest without its data (what `skyfuse status` shows).
    (answer,) = bus.ask(bus.keys.map_version(mission.id), None, MAP_VERSIONS.decode, 10.0)
    assert answer.value.map_version == numbers[-1] and answer.value.final, answer
    (unknown,) = bus.ask(bus.keys.map_version("nobody"), None, MAP_VERSIONS.decode, 10.0)
    assert unknown.error == "unknown mission: mission nobody", unknown


def test_a_bbox_query_returns_only_what_lies_inside(bus, maps, tmp_path):
    from mapping.io import read_cloud

    mission = Mission(bus, "lot-bbox")
    for agent, seq, xyz in _strips(_lot_cloud(seed=2), mission.agents, per_agent=1):
        mission.send(agent, seq, xyz)
    _wait_version(bus, mission.id, 0)
    box = (OFFSET[0] + 10.0, OFFSET[1] + 5.0, OFFSET[0] + 30.0, OFFSET[1] + 25.0)
    got = _skyfuse(
        "map",
        "get",
        mission.id,
        "--out",
        str(tmp_path),
        "--bbox",
        ",".join(f"{v:.1f}" for v in box),
        "-e",
        bus.endpoint,
    )
    assert got.returncode == 0, got.stderr
    (folder,) = tmp_path.iterdir()
    cloud = read_cloud(folder / "cloud.laz")
    xy = cloud.world_xyz[:, :2]
    assert len(xy) > 1000
    assert (xy[:, 0] >= box[0]).all() and (xy[:, 0] <= box[2]).all()
    assert (xy[:, 1] >= box[1]).all() and (xy[:, 1] <= box[3]).all()
    _, bounds, transform, _ = _read_dem(folder / "dem.tif")
    assert box[0] - transform.a < bounds.left <= box[0] and box[2] <= bounds.right < box[2] + transform.a
    info = json.loads((folder / "version.json").read_text())
    assert info["bbox"] == list(box) and info["points"] == len(cloud)

    miss = _skyfuse(
        "map", "get", mission.id, "--out", str(tmp_path / "miss"), "--bbox", "0,0,10,10", "-e", bus.endpoint
    )
    assert miss.returncode == 5 and "bbox misses the map" in miss.stderr, miss.stderr
    assert not (tmp_path / "miss").exists()


def test_an_unknown_mission_and_one_without_a_map_get_errors_naming_them(bus, maps, tmp_path):
    unknown = _skyfuse("map", "get", "no-such-mission", "--out", str(tmp_path), "-e", bus.endpoint)
    assert unknown.returncode == 4, unknown.stderr
    assert "unknown mission no-such-mission" in unknown.stderr
    mission = Mission(bus, "lot-empty")
    mission.state(MissionState.PLANNED)
    deadline = time.monotonic() + WAIT_S
    while True:  # until the service has heard of the plan
        pending = _skyfuse("map", "get", mission.id, "--out", str(tmp_path), "-e", bus.endpoint)
        if pending.returncode != 4 or time.monotonic() > deadline:
            break
        time.sleep(0.2)
    assert pending.returncode == 3, pending.stderr
    assert f"no map yet of mission {mission.id}" in pending.stderr
    assert list(tmp_path.iterdir()) == []


def test_follow_exits_1_when_the_mission_is_aborted(bus, maps, tmp_path):
    mission = Mission(bus, "lot-aborted")
    mission.state(MissionState.ABORTED)
    result = _skyfuse("map", "follow", mission.id, "--out", str(tmp_path), "--timeout", str(WAIT_S), "-e", bus.endpoint)
    assert result.returncode == 1, result.stderr
    assert f"mission {mission.id} aborted" in result.stderr


# Fuzz: each bad payload is dropped (a log line) or refused (an error reply), and the next valid one works.


def _bad_chunks(mission: str) -> dict[str, bytes]:
    good = _chunk(mission, "uav-a", 0, _lot_cloud()[:10], False).payload
    header_length = int.from_bytes(good[4:8], "little")
    header = json.loads(good[8 : 8 + header_length])

    def with_header(change) -> bytes:
        edited = json.loads(json.dumps(header))
        change(edited)
        text = json.dumps(edited).encode()
        return (
            b"SKYB"
            + len(text).to_bytes(4, "little")
            + text
            + b"\0" * (-(8 + len(text)) % 8)
            + good[8 + header_length + (-(8 + header_length) % 8) :]
        )

    return {
        "malformed": b"\x00garbage, not a cloud",
        "unknown kind": with_header(lambda h: h["meta"].update(kind="cloud-blob")),
        "wrong version": with_header(lambda h: h["meta"].update(version=2)),
        # A header claiming 200 M points: refused from the header alone, before anything is allocated.
        "oversized": with_header(lambda h: h["arrays"][0].update(shape=[200_000_000, 3])),
    }


@pytest.mark.parametrize("case", ["malformed", "unknown kind", "wrong version", "oversized"])
def test_a_bad_registered_chunk_is_dropped_with_a_log_line_and_the_next_valid_one_works(bus, maps, case):
    mission = Mission(bus, f"fuzz-{case.replace(' ', '-')}")
    before = maps.count("dropped a payload on")
    bus.put(bus.keys.registered(mission.id, "uav-a", 0), Encoded(_bad_chunks(mission.id)[case], CLOUD_ENCODING))
    line = maps.wait_for(f"dropped a payload on {bus.keys.registered(mission.id, 'uav-a', 0)}")
    assert maps.count("dropped a payload on") == before + 1, line
    mission.send("uav-a", 0, _lot_cloud()[:5000])
    assert _wait_version(bus, mission.id, 0) == 1


def test_a_chunk_whose_key_and_header_disagree_is_dropped(bus, maps):
    mission = Mission(bus, "fuzz-key")
    bus.put(bus.keys.registered(mission.id, "uav-b", 7), _chunk(mission.id, "uav-a", 0, _lot_cloud()[:100], False))
    maps.wait_for(f"dropped a chunk on {bus.keys.registered(mission.id, 'uav-b', 7)}")
    mission.send("uav-a", 0, _lot_cloud()[:5000])
    assert _wait_version(bus, mission.id, 0) == 1


@pytest.mark.parametrize("layer", ["cloud", "dem"])
def test_bad_queries_get_error_replies_and_the_next_valid_one_works(bus, maps, layer):
    from services.map_versions import decode_cloud_layer

    mission = Mission(bus, f"fuzz-query-{layer}")
    mission.send("uav-a", 0, _lot_cloud()[:5000])
    _wait_version(bus, mission.id, 0)
    decode = decode_cloud_layer if layer == "cloud" else decode_dem_layer
    key = bus.keys.map(mission.id, layer)
    bad = {
        "malformed": b"{not json",
        "unknown kind": json.dumps({"kind": "map-ask", "version": 1, "bbox": [0, 0, 1, 1]}).encode(),
        "wrong version": json.dumps({"kind": "map-query", "version": 2, "bbox": [0, 0, 1, 1]}).encode(),
        "oversized": json.dumps(
            {"kind": "map-query", "version": 1, "bbox": [0, 0, 1, 1], "x": "y" * (2 << 20)}
        ).encode(),
        "bbox inside out": json.dumps({"kind": "map-query", "version": 1, "bbox": [5, 5, 1, 1]}).encode(),
    }
    for case, payload in bad.items():
        (answer,) = bus.ask(key, Encoded(payload, JSON_ENCODING), decode, 10.0)
        assert answer.value is None and answer.error, case
    (answer,) = bus.ask(key, None, decode, 10.0)
    assert answer.error is None and answer.value[0].mission == mission.id


def test_the_service_answers_a_query_for_every_mission_under_one_queryable(bus, maps):
    with open_session(BusConfig(mode=Mode.client, connect=[bus.endpoint])) as client:
        answers = client.ask(client.keys.map("nobody", "cloud"), None, decode_dem_layer, 10.0)
    assert [a.error for a in answers] == ["unknown mission nobody: this maps service has heard nothing of it"]


@pytest.mark.parametrize("topic", ["plan", "status"])
def test_bad_plans_and_statuses_are_dropped_with_a_log_line_and_the_next_valid_one_works(bus, maps, topic):
    mission = f"fuzz-{topic}"
    key = bus.keys.mission(mission, topic)
    limit = 16 << 20 if topic == "plan" else 1 << 20
    bad = {
        "malformed": b"{not json",
        "unknown kind": json.dumps({"kind": "plan-ish", "version": 1, "mission": mission}).encode(),
        "wrong version": json.dumps({"kind": topic, "version": 9, "mission": mission}).encode(),
        "oversized": json.dumps({"kind": topic, "version": 1, "mission": mission, "x": "y" * limit}).encode(),
    }
    before = maps.count(f"dropped a payload on {key}")
    for payload in bad.values():
        bus.put(key, Encoded(payload, JSON_ENCODING))
    deadline = time.monotonic() + WAIT_S
    while maps.count(f"dropped a payload on {key}") < before + len(bad):
        assert time.monotonic() < deadline, "".join(maps.lines[-10:])
        time.sleep(0.05)
    valid = _plan(mission, ("uav-a",)) if topic == "plan" else Status(mission=mission, state=MissionState.PLANNED)
    bus.put(key, encode_message(valid))
    deadline = time.monotonic() + WAIT_S
    while True:  # the service has heard of the mission: no map yet, not unknown
        (answer,) = bus.ask(bus.keys.map(mission, "dem"), None, decode_dem_layer, 10.0)
        if answer.error.startswith("no map yet") or time.monotonic() > deadline:
            break
        time.sleep(0.1)
    assert answer.error == f"no map yet of mission {mission}: no version is built yet"


@pytest.mark.parametrize(("signum", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_follow_stops_on_ctrl_c_or_sigterm_with_its_code_and_leaves_nothing_half_written(
    bus, maps, tmp_path, signum, code
):
    mission = Mission(bus, f"lot-waiting-{code}")
    mission.state(MissionState.FLYING)
    follow = _start("map", "follow", mission.id, "--out", str(tmp_path / "robot"), "-e", bus.endpoint)
    try:
        expect_line(follow, f"following the map of mission {mission.id} into {tmp_path / 'robot'}", WAIT_S, "follow")
        started = time.monotonic()
        follow.send_signal(signum)
        _, err = follow.communicate(timeout=WAIT_S)
        assert follow.returncode == code, err
        assert time.monotonic() - started < 10.0
    finally:
        if follow.poll() is None:
            follow.kill()
            follow.communicate()
    assert not (tmp_path / "robot").exists()


def test_serve_maps_with_a_store_records_versions_and_numbers_on_after_a_restart(bus, tmp_path):
    import re

    from services.store import MissionStore

    store = tmp_path / "maps.db"
    mission = Mission(bus, "lot-stored")
    strips = [xyz for _, _, xyz in _strips(_lot_cloud(seed=3), ("uav-a",), per_agent=10)]
    seq, numbers = 0, []
    for _ in range(2):
        serve = _start("serve", "maps", "--store", str(store), "--mode", "client", "-e", bus.endpoint)
        log = Lines(serve.stderr)
        try:
            expect_line(serve, "serving maps on " + bus.endpoint, WAIT_S, "serve maps --store")
            deadline = time.monotonic() + WAIT_S
            while not log.count(f"mission {mission.id}: map version"):  # until its subscription is up
                assert time.monotonic() < deadline, "".join(log.lines)
                mission.send("uav-a", seq, strips[seq % len(strips)])
                seq += 1
                time.sleep(1.0)
            found = [re.search(r"map version (\d+)", line) for line in log.lines]
            numbers.append([int(m.group(1)) for m in found if m])
        finally:
            serve.send_signal(signal.SIGTERM)
            serve.wait(timeout=WAIT_S)
        assert serve.returncode == 0, "".join(log.lines)
    first, second = numbers
    assert first[0] == 1 and second[0] == first[-1] + 1, numbers  # numbering went on after the restart
    with MissionStore(store) as missions:
        versions = missions.map_versions(mission.id)
        stored = [v.version for v in versions if v.layer == "cloud"]
        assert stored == first + second == [v.version for v in versions if v.layer == "dem"]
        assert all((missions.maps_dir / v.file).is_file() for v in versions)
