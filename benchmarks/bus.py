"""The bus under load (issue 12): map delivery, auctions and registration lag, over real Zenoh sessions on loopback.

Every part runs a Python router session in this process on 127.0.0.1, and
its peers as client sessions connected to it, in other OS processes where a
deployment has them.

Map delivery: a map version of 1 M points (a UTM cloud with intensity, GPS
time and class, `codec.encode_cloud`) goes out through a latest publisher
(`Bus.latest_publisher`, as the maps service publishes) to a subscriber
(`Bus.subscribe_latest` with `codec.decode_cloud`) in another process. The
time is from the put to the decoded cloud in the subscriber. Peer, in the
same run: writing the same cloud as LAZ and reading it back (`mapping.io`,
laspy + lazrs), what handing a map over as a file costs before it is even
copied anywhere. Goal: < 0.5 s.

Auctions: one call for proposals (the Motala region's scan-map, as the
delegator sends it) through `ZenohBroker.call_for_proposals`, answered by 100
`AgentHost`s, each with its own session, spread over 4 processes. Baseline:
the same auction through the in-process `LocalBroker` over the same agents'
delegation modules. Goal: < 1 s.

Registration lag: three agents in their own processes publish cloud chunks
in real time to `skyfuse serve registration` (a fourth process): the Motala
fleet's LiDAR at 25 Hz scans (an RTK anchor), camera at 1 Hz images and
radar at 10 Hz frames (each with a GNSS bias of 1–2 m), the points per scan,
image and frame taken from the simulated sensors' configs, one chunk per
`AgentConfig.chunk_s` (2 s) as a flight yields them, all over one line with
hummocks and blocks so their clouds overlap and pin a shift down; the RTK
agent starts a chunk ahead, so the map has its anchor. The lag is from a
chunk's `sent_at` to its arrival on `registered/<mid>/<agent>/<seq>`, per
agent; the service keeps up when every chunk comes out and the lag does not
grow. The notes give each agent's correction against its bias. Skipped,
saying so, where `serve` has no registration role.

    python benchmarks/bus.py                # full sizes, 5 runs each
    python benchmarks/bus.py --quick        # small sizes, 2 runs (a smoke test)
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import statistics
import sys
import tempfile
import time
import zlib
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import NamedTuple

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from mapping.cloud import PointCloud  # noqa: E402
from mapping.geo import utm_crs_for_bounds  # noqa: E402
from services.bus.session import BusConfig, Mode, open_session  # noqa: E402
from tests.bus_peers import free_endpoint  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
MOTALA_FLEET = ROOT / "examples/motala/fleet-radar.yaml"  # a LiDAR, a camera and a radar platform
MOTALA_GOAL = ROOT / "examples/motala/goal.json"
CRS = utm_crs_for_bounds(15.0, 58.53, 15.0, 58.53)  # UTM 33N, Motala
WAIT_S = 60.0  # any single wait: generous on two shared cores, yet a hang still ends the benchmark
SPAWN = multiprocessing.get_context("spawn")  # a forked Zenoh session is not usable: each process opens its own

Row = tuple[str, str, str, list[float], float | None, str]  # section, method, size, times (s), baseline s, note


def client(endpoint: str) -> BusConfig:
    """A client session of the benchmark's router."""
    return BusConfig(mode=Mode.client, connect=[endpoint])


@contextmanager
def router() -> Iterator[str]:
    """A router session in this process on its own loopback port; yields the endpoint its clients connect to."""
    endpoint = free_endpoint()
    with open_session(BusConfig(mode=Mode.router, listen=[endpoint])):
        yield endpoint


@contextmanager
def processes(target: Callable, arguments: list[tuple]) -> Iterator[list]:
    """One spawned process per argument tuple, each `target(*args, stop)`; at the end `stop` is set and all joined.

    A process still there after WAIT_S is killed: a benchmark that hung must not outlive its run.
    """
    stop = SPAWN.Event()
    started = [SPAWN.Process(target=target, args=(*args, stop), daemon=True) for args in arguments]
    try:
        for process in started:
            process.start()
        yield started
    finally:
        stop.set()
        for process in started:
            process.join(WAIT_S)
            if process.is_alive():
                print(f"  process {process.pid} did not exit; killing it", flush=True)
                process.kill()
                process.join(WAIT_S)


def receive(queue, what: str, timeout_s: float = WAIT_S):
    """The next message from a child process, or a RuntimeError naming what never came."""
    try:
        return queue.get(timeout=timeout_s)
    except Exception:  # queue.Empty
        raise RuntimeError(f"{what} did not come within {timeout_s:g} s") from None


# --- map delivery ---------------------------------------------------------------------------------


def map_cloud(n_points: int, seed: int = 3) -> PointCloud:
    """A map version's cloud: rolling ground over a square in UTM 33N, with intensity, GPS time and class."""
    rng = np.random.default_rng(seed)
    side = max(np.sqrt(n_points / 4.0), 10.0)  # ~4 points/m², as a fused LiDAR map holds
    xy = rng.uniform(0.0, side, size=(n_points, 2))
    z = 95.0 + 3.0 * np.sin(xy[:, 0] / 60.0) * np.cos(xy[:, 1] / 45.0) + rng.normal(scale=0.05, size=n_points)
    xyz = np.column_stack([xy + [500_000.0, 6_487_700.0], z])
    attributes = {
        "intensity": rng.integers(0, 4096, n_points).astype(np.float32),  # whole numbers: LAZ keeps them exactly
        "time": 1.7e9 + np.sort(rng.uniform(0.0, 600.0, n_points)),
        "classification": np.where(rng.uniform(size=n_points) < 0.8, 2, 1).astype(np.uint8),
    }
    return PointCloud(xyz, CRS, None, attributes)


def map_subscriber(endpoint: str, key: str, out, stop) -> None:
    """The robot's side: every map version decoded, then (map_version, decoded at, points) on `out`."""
    from services.bus.codec import decode_cloud

    with open_session(client(endpoint)) as bus:
        bus.subscribe_latest(
            key, decode_cloud, lambda _, bulk: out.put((bulk.meta["map_version"], time.time(), len(bulk.data)))
        )
        out.put("ready")
        stop.wait(10 * WAIT_S)


def map_section(n_points: int, runs: int) -> list[Row]:
    from mapping.io import read_cloud, write_cloud
    from services.bus.codec import CLOUD_ENCODING, decode_cloud, encode_cloud

    cloud = map_cloud(n_points)
    key = "skyfuse/maps/bench/cloud"

    def meta(version: int) -> dict:
        return {"kind": "map-version", "version": 1, "mission": "bench", "map_version": version, "final": False}

    size_mb = len(encode_cloud(cloud, meta(0)).payload) / 1e6
    print(f"map delivery: {n_points:,} points, {size_mb:.1f} MB on the wire", flush=True)
    encode_s, delivery_s, decode_s = [], [], []
    out = SPAWN.Queue()
    with router() as endpoint, open_session(client(endpoint)) as bus:
        publisher = bus.latest_publisher(key, CLOUD_ENCODING)
        with processes(map_subscriber, [(endpoint, key, out)]):
            if receive(out, "the subscriber's ready") != "ready":
                raise RuntimeError("the subscriber did not start")
            for version in range(runs + 1):  # version 0 warms the route up and is not counted
                t0 = time.perf_counter()
                encoded = encode_cloud(cloud, meta(version))
                encode_time = time.perf_counter() - t0
                put_at = time.time()
                publisher.put(encoded.payload, encoding=encoded.encoding)
                while True:  # a version can come twice (live, and from the cache), and an old one late
                    got, decoded_at, points = receive(out, f"map version {version}")
                    if got == version:
                        break
                if points != n_points:
                    raise RuntimeError(f"map version {version} arrived with {points:,} points, not {n_points:,}")
                if version:
                    encode_s.append(encode_time)
                    delivery_s.append(decoded_at - put_at)
                    t0 = time.perf_counter()
                    decode_cloud(encoded.payload, encoded.encoding)
                    decode_s.append(time.perf_counter() - t0)
    print(f"  bus done ({statistics.median(delivery_s):.3f} s median, put → decoded)", flush=True)

    laz_s, laz_mb = [], 0.0
    with tempfile.TemporaryDirectory(prefix="skyfuse-bus-bench-") as folder:
        path = Path(folder) / "map.laz"
        for _ in range(runs):
            t0 = time.perf_counter()
            write_cloud(cloud, path)
            back = read_cloud(path)
            laz_s.append(time.perf_counter() - t0)
            laz_mb = path.stat().st_size / 1e6
        if len(back) != n_points:
            raise RuntimeError(f"the LAZ file read back {len(back):,} points, not {n_points:,}")
    print(f"  LAZ done ({statistics.median(laz_s):.3f} s median, write + read)", flush=True)

    bus_total = statistics.median(encode_s) + statistics.median(delivery_s)
    points = f"{n_points:,} pts"
    return [
        ("map", "bus: put → decoded, other process", points, delivery_s, None, f"goal < 0.5 s; {size_mb:.1f} MB"),
        ("map", "  encode_cloud (before the put)", points, encode_s, None, "in the publisher"),
        ("map", "  decode_cloud (part of the above)", points, decode_s, None, "same payload, in this process"),
        (
            "map",
            "LAZ write_cloud + read_cloud (peer)",
            points,
            laz_s,
            bus_total,
            f"{laz_mb:.1f} MB file; ratio to encode + put → decoded",
        ),
    ]


# --- auctions -------------------------------------------------------------------------------------


def auction_profiles(n_agents: int) -> list:
    """`n_agents` profiles cycling through the Motala LiDAR, camera and radar platforms, each with its own id."""
    from delegation.profiles import Fleet
    from services.inputs import read_model

    fleet = read_model(MOTALA_FLEET, Fleet).agents
    return [
        fleet[i % len(fleet)].model_copy(update={"id": f"{fleet[i % len(fleet)].id}-{i:03d}"}) for i in range(n_agents)
    ]


def modules(profiles: list) -> list:
    """The agents' delegation modules, built as `skyfuse agent` builds them (PlanConfig's coverage settings)."""
    from delegation.module import DelegationModule
    from delegation.plan import PlanConfig

    coverage = PlanConfig().coverage
    return [DelegationModule(profile, coverage) for profile in profiles]


def agent_hosts(endpoint: str, profiles: list[dict], out, stop) -> None:
    """Some of the fleet: an AgentHost on its own session per profile, until `stop`."""
    from delegation.profiles import AgentProfile
    from services.agent_host import AgentHost

    with ExitStack() as hosts:
        for module in modules([AgentProfile.model_validate(p) for p in profiles]):
            bus = hosts.enter_context(open_session(client(endpoint)))
            hosts.enter_context(AgentHost(bus, None, module))
        out.put(len(profiles))
        stop.wait(10 * WAIT_S)


def call_for_proposals():
    """A call for proposals on the Motala region, as the delegator sends for the scan-map it expands."""
    from delegation.context import DelegationContext
    from delegation.messages import CallForProposals
    from delegation.plan import default_mission_start
    from services.inputs import read_tst
    from tst.model import ScanMapSingleNode, ScanMapSingleParams

    goal = read_tst(MOTALA_GOAL)
    node = ScanMapSingleNode(params=ScanMapSingleParams(region=goal.params.region, no_fly=goal.params.no_fly))
    return CallForProposals(node=node, context=DelegationContext(mission_start=default_mission_start(goal)))


def auction_section(n_agents: int, n_processes: int, runs: int) -> list[Row]:
    from delegation.broker import LocalBroker
    from services.delegation_host import ZenohBroker

    profiles = auction_profiles(n_agents)
    print(f"auctions: {n_agents} agents, each its own session, over {n_processes} processes", flush=True)
    shares = [profiles[i::n_processes] for i in range(n_processes)]
    out = SPAWN.Queue()
    bus_s, answered, ok = [], set(), 0
    with router() as endpoint, open_session(client(endpoint)) as bus:
        arguments = [(endpoint, [p.model_dump(mode="json") for p in share], out) for share in shares]
        with processes(agent_hosts, arguments):
            for _ in shares:
                receive(out, "an agents' process's ready", 4 * WAIT_S)
            broker = ZenohBroker(bus, timeout_s=WAIT_S)
            deadline = time.monotonic() + WAIT_S
            while len(broker.agent_ids()) < n_agents:  # every token seen, so every queryable is declared
                if time.monotonic() > deadline:
                    raise RuntimeError(f"only {len(broker.agent_ids())} of {n_agents} agents came up")
                time.sleep(0.1)
            broker.call_for_proposals(call_for_proposals())  # warm-up: routes and the agents' first bid
            for _ in range(runs):
                cfp = call_for_proposals()  # a new auction id each time
                t0 = time.perf_counter()
                bids = broker.call_for_proposals(cfp)
                bus_s.append(time.perf_counter() - t0)
                answered.add(len(bids))
                ok = sum(bid.ok for bid in bids)
    if answered != {n_agents}:
        raise RuntimeError(f"auctions collected {sorted(answered)} bids, not {n_agents}")
    print(f"  ZenohBroker done ({statistics.median(bus_s):.3f} s median)", flush=True)

    local = LocalBroker(modules(profiles))
    local.call_for_proposals(call_for_proposals())
    local_s = []
    for _ in range(runs):
        cfp = call_for_proposals()
        t0 = time.perf_counter()
        bids = local.call_for_proposals(cfp)
        local_s.append(time.perf_counter() - t0)
    print(f"  LocalBroker done ({statistics.median(local_s):.3f} s median)", flush=True)
    size = f"{n_agents} bids"
    return [
        (
            "auction",
            f"ZenohBroker, {n_processes} processes",
            size,
            bus_s,
            None,
            f"goal < 1 s; {ok} ok, {n_agents - ok} can't-do",
        ),
        ("auction", "LocalBroker, in-process (baseline)", size, local_s, statistics.median(bus_s), "same modules"),
    ]


# --- registration lag -----------------------------------------------------------------------------


class Flyer(NamedTuple):
    """One agent of the registration run: its sensor, at the real rate, flying one shared line back and forth.

    `per_capture`: points per LiDAR scan, camera image or radar frame, from the simulated sensors' configs.
    """

    agent: str
    sensor: str
    rate_hz: float
    per_capture: int
    speed_mps: float
    swath_m: float
    noise_m: float
    anchor: bool
    bias_m: tuple[float, float, float]


def flyers() -> list[Flyer]:
    """The Motala fleet's three sensors at their rates (fleet-radar.yaml); the LiDAR agent has RTK, the others a
    GNSS bias of 1–2 m for registration to find."""
    from agents.radar.config import RadarConfig
    from agents.sim.camera import CameraConfig
    from agents.sim.lidar import LidarConfig
    from agents.sim.radar import RadarSensorConfig
    from delegation.profiles import Fleet
    from services.inputs import read_model

    fleet = {agent.sensors[0].type: agent for agent in read_model(MOTALA_FLEET, Fleet).agents}
    lidar, camera, radar = LidarConfig(), CameraConfig(), RadarSensorConfig()
    beams = int(round(lidar.fov_deg / lidar.angular_resolution_deg)) + 1
    pixels = (camera.image_width_px // camera.pixels_per_point) * (camera.image_height_px // camera.pixels_per_point)
    frame_hz = 1.0 / RadarConfig().frame_period_s
    rates = {"lidar": fleet["lidar"].sensors[0].rate_hz, "camera": 1.0 / camera.image_interval_s, "radar": frame_hz}
    per_capture = {"lidar": beams, "camera": pixels, "radar": radar.max_points_per_frame}
    swath_m = {"lidar": 60.0, "camera": 120.0, "radar": 30.0}  # what each sees of the ground from its altitude
    noise_m = {"lidar": 0.03, "camera": 0.10, "radar": 0.15}
    bias_m = {"lidar": (0.0, 0.0, 0.0), "camera": (1.5, -1.0, 0.6), "radar": (-1.2, 0.8, -0.4)}
    return [
        Flyer(
            agent=fleet[sensor].id,
            sensor=sensor,
            rate_hz=rates[sensor],
            per_capture=per_capture[sensor],
            speed_mps=fleet[sensor].cruise_speed_mps,
            swath_m=swath_m[sensor],
            noise_m=noise_m[sensor],
            anchor=sensor == "lidar",
            bias_m=bias_m[sensor],
        )
        for sensor in ("lidar", "camera", "radar")
    ]


TRACK_M = 300.0  # the line every agent flies back and forth, so their clouds overlap from the start


def ground(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Hummocks that slope both along and across the track, and a 5 m block every 30 m: the structure
    registration needs to pin a shift down in every direction (a flat field pins none)."""
    z = 95.0 + 2.5 * np.sin(x / 9.0) * np.cos(y / 7.0) + 1.5 * np.sin(x / 23.0 + y / 13.0)
    for cx in np.arange(15.0, TRACK_M, 30.0):
        cy = 12.0 * np.sin(cx)  # blocks on either side of the line
        z = z + 5.0 * ((np.abs(x - cx) < 6.0) & (np.abs(y - cy) < 4.0))
    return z


def chunk_cloud(flyer: Flyer, t0: float, t1: float, rng: np.random.Generator) -> PointCloud:
    """The points `flyer` captures over [t0, t1): its swath along the stretch of track it covers, biased."""
    n = int(round(flyer.per_capture * flyer.rate_hz * (t1 - t0)))
    times = np.sort(rng.uniform(t0, t1, n))
    along = (flyer.speed_mps * times) % (2 * TRACK_M)
    x = np.where(along < TRACK_M, along, 2 * TRACK_M - along) + rng.normal(scale=2.0, size=n)
    y = rng.uniform(-0.5 * flyer.swath_m, 0.5 * flyer.swath_m, n)
    z = ground(x, y) + rng.normal(scale=flyer.noise_m, size=n)
    xyz = np.column_stack([x + 500_000.0, y + 6_487_700.0, z]) + np.asarray(flyer.bias_m)
    attributes = {"time": 1.7e9 + times, "intensity": rng.uniform(0.1, 0.5, n).astype(np.float32)}
    return PointCloud(xyz, CRS, None, attributes)


def chunk_publisher(endpoint: str, flyer: Flyer, mission: str, chunk_s: float, chunks: int, out, go, stop) -> None:
    """One agent: a chunk every `chunk_s` of wall time once `go` is set, as a flight in real time yields them."""
    from services.bus.chunks import ChunkMeta, encode_chunk

    rng = np.random.default_rng(zlib.crc32(flyer.agent.encode()))
    with open_session(client(endpoint)) as bus:
        out.put(flyer.agent)
        if not go.wait(WAIT_S):
            return
        start = time.monotonic() + (0.0 if flyer.anchor else chunk_s)  # the RTK agent first: the map's anchor
        for seq in range(chunks):
            t0, t1 = seq * chunk_s, (seq + 1) * chunk_s
            cloud = chunk_cloud(flyer, t0, t1, rng)
            if stop.wait(max(start + t1 - time.monotonic(), 0.0)):  # the window's end: when its points exist
                return
            meta = ChunkMeta(
                mission=mission,
                agent=flyer.agent,
                seq=seq,
                leaf=f"{mission}-{flyer.agent}",
                sensor=flyer.sensor,
                t0=t0,
                t1=t1,
                anchor=flyer.anchor,
                last=seq == chunks - 1,
                sent_at=time.time(),
            )
            bus.put(bus.keys.cloud(mission, flyer.agent, seq), encode_chunk(cloud, meta))
        stop.wait(10 * WAIT_S)


def registration_available() -> bool:
    """Whether `skyfuse serve` has the registration role in this checkout."""
    from services.serve_cli import Role

    return "registration" in Role.__members__


def registration_command(endpoint: str, store: Path) -> list[str]:
    """`skyfuse serve registration`, a client of the benchmark's router, its store (corrections) in `store`."""
    return [
        sys.executable,
        "-m",
        "services.cli",
        "serve",
        "registration",
        "--store",
        str(store),
        "-m",
        "client",
        "-e",
        endpoint,
    ]


def _json(payload, encoding) -> dict:
    from services.bus.codec import PayloadError

    try:
        return json.loads(payload.to_bytes())
    except ValueError as exc:
        raise PayloadError(str(exc)) from None


def registration_section(seconds: float, chunk_s: float) -> tuple[list[Row], list[str]]:
    import subprocess

    from services.bus.chunks import decode_chunk

    if not registration_available():
        print("registration: skipped, `skyfuse serve` has no registration role in this checkout", flush=True)
        return [], []
    team = flyers()
    chunks = max(int(seconds / chunk_s), 1)
    mission = f"bench{int(time.time())}"
    print(
        f"registration: {', '.join(f'{f.agent} ({f.sensor} {f.rate_hz:g} Hz)' for f in team)}, "
        f"a chunk of {chunk_s:g} s each every {chunk_s:g} s for {chunks * chunk_s:g} s",
        flush=True,
    )
    arrivals: dict[str, dict[int, float]] = {f.agent: {} for f in team}
    corrections: list[dict] = []

    def registered(key: str, chunk) -> None:
        arrivals[chunk.meta.agent].setdefault(chunk.meta.seq, time.time() - chunk.meta.sent_at)

    out, go = SPAWN.Queue(), SPAWN.Event()
    with ExitStack() as running:
        endpoint = running.enter_context(router())
        bus = running.enter_context(open_session(client(endpoint)))
        bus.subscribe(bus.keys.every_registered(mission), decode_chunk, registered)
        bus.subscribe_latest(bus.keys.corrections(mission), _json, lambda _, message: corrections.append(message))
        folder = Path(running.enter_context(tempfile.TemporaryDirectory(prefix="skyfuse-bus-bench-")))
        log = running.enter_context((folder / "registration.err").open("w+"))
        service = subprocess.Popen(
            registration_command(endpoint, folder / "missions.db"),
            stdout=subprocess.PIPE,
            stderr=log,
            text=True,
            cwd=ROOT,
        )
        running.callback(_stop_process, service)
        line = service.stdout.readline()
        if not line.startswith("serving"):
            log.seek(0)
            raise RuntimeError(f"serve registration said {line!r}; stderr:\n{log.read()[-2000:]}")
        arguments = [(endpoint, flyer, mission, chunk_s, chunks, out, go) for flyer in team]
        running.enter_context(processes(chunk_publisher, arguments))
        for _ in team:
            receive(out, "a publisher's ready", 4 * WAIT_S)
        time.sleep(1.0)  # the publishers' sessions and the service's subscription meet at the router
        go.set()
        flown = time.monotonic() + (chunks + 1) * chunk_s  # the non-anchors start a chunk late
        wait_for_registered(arrivals, chunks * len(team), flown, quiet_s=max(15.0, 4 * chunk_s))
        if service.poll() is not None:
            log.seek(0)
            raise RuntimeError(f"serve registration exited with {service.returncode}:\n{log.read()[-2000:]}")

    latest = corrections[-1].get("agents", {}) if corrections else {}
    rows = [lag_row(flyer, arrivals[flyer.agent], chunks, chunk_s, latest.get(flyer.agent, {})) for flyer in team]
    notes = [
        f"{flyer.agent}: {latest[flyer.agent].get('state')}, correction translation_m "
        f"{[round(v, 2) for v in latest[flyer.agent].get('translation_m', [])]} for a GNSS bias of {list(flyer.bias_m)}"
        f"{'; ' + latest[flyer.agent]['reason'] if latest[flyer.agent].get('reason') else ''}"
        for flyer in team
        if flyer.agent in latest
    ]
    return rows, notes


def wait_for_registered(arrivals: dict[str, dict], expected: int, flown: float, quiet_s: float) -> None:
    """Until every chunk came out, or, once the agents have flown, none came for `quiet_s` (the rest are held)."""
    count, changed = 0, time.monotonic()
    while time.monotonic() < flown + 2 * WAIT_S:  # a backlog drains within that, or the table says it did not
        now, seen = time.monotonic(), sum(map(len, arrivals.values()))
        if seen >= expected:
            return
        if seen != count:
            count, changed = seen, now
        elif now > flown and now - changed > quiet_s:
            return
        time.sleep(0.2)


def lag_row(flyer: Flyer, lags_by_seq: dict[int, float], chunks: int, chunk_s: float, correction: dict) -> Row:
    """One agent's row: the lag of every chunk registered, and whether the service keeps up with it.

    It keeps up when every chunk came out and the last third of them lagged
    less than a chunk period: a backlog shows as a lag that grows. An agent's
    first chunks wait longer, held until its overlap with the map pins its
    correction down (the note gives chunk 0's lag); an agent still pending at
    the end is held, not behind.
    """
    lags = [lags_by_seq[seq] for seq in sorted(lags_by_seq)]
    points = int(round(flyer.per_capture * flyer.rate_hz * chunk_s))
    method = f"{flyer.agent}: {flyer.sensor} {flyer.rate_hz:g} Hz, {'anchor' if flyer.anchor else 'GNSS bias'}"
    state = correction.get("state", "not heard")
    if state in ("pending", "unregistered", "not heard"):
        note = f"{len(lags)}/{chunks} chunks out; the rest held: {state}"
        return ("register", method, f"{points:,} pts", lags or [float("nan")], None, note)
    tail = statistics.median(lags[-max(len(lags) // 3, 1) :])
    verdict = "keeps up" if len(lags) == chunks and tail < chunk_s else "FALLS BEHIND"
    first = f"chunk 0 {lags_by_seq[0]:.2f} s" if 0 in lags_by_seq else "no chunk 0"
    note = f"{len(lags)}/{chunks} chunks, last third {tail:.2f} s, {first}: {verdict}"
    return ("register", method, f"{points:,} pts", lags, None, note)


def _stop_process(process) -> None:
    import signal

    if process.poll() is None:
        process.send_signal(signal.SIGTERM)
        try:
            process.wait(WAIT_S)
        except Exception:
            process.kill()
            process.wait(WAIT_S)


# --- the table ------------------------------------------------------------------------------------


def p95(times: list[float]) -> float:
    """The 95th percentile, by linear interpolation (the maximum of fewer than 20 runs, near enough)."""
    return float(np.percentile(times, 95))


def print_table(rows: list[Row], runs: int) -> None:
    print(f"\nmedian and p95 of {runs} run(s), of every chunk for registration lag (sent_at → registered/…);")
    print("ratio = the peer's or baseline's median / skyfuse's\n")
    header = f"{'section':<9}{'method':<38}{'size':>14}{'median s':>10}{'p95 s':>9}{'ratio':>9}  note"
    print(header)
    print("-" * len(header))
    for section, method, size, times, ours_s, note in rows:
        median = statistics.median(times)
        ratio = "—" if ours_s is None else f"{median / ours_s:.2f}×"
        print(f"{section:<9}{method:<38}{size:>14}{median:>10.3f}{p95(times):>9.3f}{ratio:>9}  {note}")
    print(
        "\nGoals: a 1 M-point map version delivered < 0.5 s; a call for proposals to 100 agents < 1 s;"
        " registration keeps up with three agents at their sensors' rates."
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=5, help="runs per timing; the table shows medians and p95")
    parser.add_argument("--quick", action="store_true", help="small sizes, 2 runs (a smoke test)")
    parser.add_argument("--points", type=int, default=1_000_000, help="points of the map version")
    parser.add_argument("--agents", type=int, default=100, help="agents answering the call for proposals")
    parser.add_argument("--processes", type=int, default=4, help="processes the agents are spread over")
    parser.add_argument("--seconds", type=float, default=60.0, help="how long the agents fly for registration")
    parser.add_argument("--chunk-s", type=float, default=2.0, help="seconds of capture per chunk (AgentConfig.chunk_s)")
    parser.add_argument(
        "--skip", action="append", default=[], choices=["map", "auction", "registration"], help="leave a part out"
    )
    args = parser.parse_args()
    if args.quick:
        runs, points, agents, spread, seconds = 2, 20_000, 6, 2, 3 * args.chunk_s
    else:
        runs, points, agents, spread, seconds = (
            max(args.runs, 1),
            args.points,
            args.agents,
            args.processes,
            args.seconds,
        )

    rows: list[Row] = []
    if "map" not in args.skip:
        rows += map_section(points, runs)
    if "auction" not in args.skip:
        rows += auction_section(agents, spread, runs)
    notes: list[str] = []
    if "registration" not in args.skip:
        lag_rows, notes = registration_section(seconds, args.chunk_s)
        rows += lag_rows
    print_table(rows, runs)
    for note in notes:
        print(f"  {note}")


if __name__ == "__main__":
    main()
