"""`skyfuse agent --mavlink` flies its leaves over the bus: a router session here, `skyfuse sitl` and `skyfuse agent`
as separate OS processes on loopback. The test plays the operator: it publishes a mission's plan and status
through latest publishers, and reads the agent's chunks and states. Every wait has a timeout."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
from mavlink_peers import free_udp_port, log_tail, peer_process, sitl_command, wait_until

from agents.agent import AgentConfig
from agents.sensors import mission_region, world_for_region
from delegation.plan import plan_mission
from delegation.profiles import Fleet
from services.agent_flight import flight_config
from services.agent_state import STATES, AgentState
from services.bus.chunks import Chunk, check_chunk_key, decode_chunk
from services.bus.codec import JSON_ENCODING, encode_message
from services.operator import PlanMessage, Status
from services.store import MissionState
from tests.bus_peers import free_endpoint, router_session
from tst.serialization import to_data
from tst.validate import parse_tst

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
WAIT_S = 45.0  # generous on two shared cores; a hang still fails
HOME = "58.4998,15.0,100"  # the sitl's --home, latitude first: the agent's fleet start, south of the region

# A few hectares south of Motala: one rotary-wing LiDAR agent covers it in one lane at 25 m.
GOAL = {
    "kind": "goal",
    "name": "tiny",
    "params": {
        "goal": "map-region",
        "region": {
            "type": "Polygon",
            "coordinates": [[[15.0, 58.5], [15.002, 58.5], [15.002, 58.5009], [15.0, 58.5009], [15.0, 58.5]]],
        },
    },
    "constraints": [{"type": "altitude", "min_m": 5, "max_m": 60}],
}
FLEET = {
    "agents": [
        {
            "id": "q0",
            "platform": "rotary-wing",
            "sensors": [{"type": "lidar", "fov_deg": 190, "range_m": 80, "rate_hz": 25}],
            "cruise_speed_mps": 8,
            "endurance_s": 1800,
            "survey_altitude_m": 25,
            "start": {"lon": 15.0, "lat": 58.4998},
        }
    ]
}


def _plan():
    result = plan_mission(parse_tst(GOAL), Fleet.model_validate(FLEET))
    assert result.ok, result.reason
    return result.plan


class Operator:
    """What the test sees of the agent, and the keys it publishes on as an operator would."""

    def __init__(self, bus) -> None:
        self.bus = bus
        self.lock = threading.Lock()
        self.chunks: dict[str, list[Chunk]] = {}
        self.states: list[AgentState] = []
        self.publishers: dict[str, object] = {}
        bus.subscribe(bus.keys.clouds(), decode_chunk, self._on_chunk)
        bus.subscribe(bus.keys.state("q0"), STATES.decode, self._on_state)

    def _on_chunk(self, key: str, chunk: Chunk) -> None:
        check_chunk_key(self.bus.keys, key, chunk.meta)
        with self.lock:
            self.chunks.setdefault(chunk.meta.mission, []).append(chunk)

    def _on_state(self, key: str, state: AgentState) -> None:
        with self.lock:
            self.states.append(state)

    def publish(self, key: str, message) -> None:
        publisher = self.publishers.get(key)
        if publisher is None:
            publisher = self.publishers[key] = self.bus.latest_publisher(key, JSON_ENCODING)
        publisher.put(encode_message(message, 16 << 20).payload)

    def plan(self, mission: str, plan) -> None:
        self.publish(self.bus.keys.plan(mission), PlanMessage(mission=mission, plan_version=1, tst=to_data(plan)))
        self.status(mission, MissionState.PLANNED, "planned over q0")

    def status(self, mission: str, state: MissionState, message: str = "") -> None:
        self.publish(self.bus.keys.status(mission), Status(mission=mission, state=state, message=message))

    def mission_states(self, mission: str) -> list[AgentState]:
        with self.lock:
            return [s for s in self.states if s.mission == mission]

    def mission_chunks(self, mission: str) -> list[Chunk]:
        with self.lock:
            return list(self.chunks.get(mission, []))


@pytest.fixture(scope="module")
def flying(tmp_path_factory):
    """A router here, `skyfuse sitl`, and `skyfuse agent --mavlink` on it; (operator, sitl log, agent process)."""
    tmp = tmp_path_factory.mktemp("flight")
    fleet_file = tmp / "fleet.json"
    fleet_file.write_text(json.dumps(FLEET))
    (tmp / "agent.yaml").write_text("chunk_s: 2.0\nflight_timeout_s: 120\n")
    port = free_udp_port()
    sitl_log, agent_log = tmp / "sitl.log", tmp / "agent.log"
    with router_session() as router, peer_process(sitl_command(port, HOME, speedup=10), sitl_log):
        operator = Operator(router)
        agent = [sys.executable, "-m", "services.cli", "agent", "--fleet", str(fleet_file), "--id", "q0",
                 "--mavlink", f"udpin:127.0.0.1:{port}", "-c", str(tmp / "agent.yaml"),
                 "-m", "client", "-e", router.endpoint]  # fmt: skip
        with peer_process(agent, agent_log, cwd=ROOT, env=ENV) as process:
            ready = wait_until(lambda: "ready" in agent_log.read_text(), WAIT_S, 0.1)
            assert ready, log_tail(agent_log)
            assert "flights through" in agent_log.read_text() and "(lidar)" in agent_log.read_text()
            yield operator, sitl_log, agent_log, process
            process.terminate()  # SIGTERM, as docker and systemd stop it: off the bus, exit 0, no hang
            assert process.wait(WAIT_S) == 0, log_tail(agent_log)
            assert "agent q0 left the bus" in agent_log.read_text(), log_tail(agent_log)


def test_the_agent_flies_its_leaf_and_publishes_utm_chunks_in_order_ending_with_last(flying):
    operator, sitl_log, agent_log, _ = flying
    operator.plan("m1", _plan())
    done = wait_until(lambda: any(s.leaf_state == "done" for s in operator.mission_states("m1")), 2 * WAIT_S, 0.1)
    assert done, log_tail(agent_log) + log_tail(sitl_log)
    assert wait_until(lambda: any(c.meta.last for c in operator.mission_chunks("m1")), 5.0)
    chunks = sorted(operator.mission_chunks("m1"), key=lambda c: c.meta.seq)
    assert [c.meta.seq for c in chunks] == list(range(len(chunks))) and len(chunks) >= 3
    assert [c.meta.last for c in chunks] == [False] * (len(chunks) - 1) + [True]
    assert all(c.cloud.crs.to_epsg() == 32633 for c in chunks)  # the region's UTM zone, the plan's
    assert all(c.meta.agent == "q0" and c.meta.sensor == "lidar" and not c.meta.anchor for c in chunks)
    assert len({c.meta.leaf for c in chunks}) == 1 and all(c.meta.t0 < c.meta.t1 for c in chunks)

    states = operator.mission_states("m1")
    flying_states = [s for s in states if s.leaf_state == "flying"]
    assert flying_states and all(s.source == "mavlink" and s.position.alt_m is not None for s in states)
    progress = [s.leaf_progress for s in flying_states]
    assert progress == sorted(progress) and progress[-1] > progress[0], progress  # rising
    final = [s for s in states if s.leaf_state == "done"][-1]
    assert final.leaf == chunks[0].meta.leaf and final.leaf_progress == 1.0
    assert (final.chunks, final.points) == (len(chunks), sum(len(c.cloud) for c in chunks))
    assert final.battery_fraction is not None and 0 < final.battery_fraction < 1
    # the vehicle was told to come home after its last waypoint
    assert "mode RTL" in sitl_log.read_text(), log_tail(sitl_log)


def test_an_aborted_mission_sends_the_vehicle_home_and_the_state_says_why(flying):
    operator, sitl_log, agent_log, _ = flying
    assert wait_until(lambda: "disarmed" in sitl_log.read_text().split("mode RTL")[-1], WAIT_S, 0.2), log_tail(
        sitl_log
    )  # the last test's flight ended: the vehicle landed and disarmed
    flown_before = sitl_log.read_text()
    operator.plan("m2", _plan())
    started = wait_until(
        lambda: any((s.leaf_progress or 0) > 0 for s in operator.mission_states("m2")), 2 * WAIT_S, 0.1
    )
    assert started, log_tail(agent_log)
    operator.status("m2", MissionState.ABORTED, "operator says stop")
    failed = wait_until(lambda: any(s.leaf_state == "failed" for s in operator.mission_states("m2")), WAIT_S, 0.1)
    assert failed, log_tail(agent_log)
    final = [s for s in operator.mission_states("m2") if s.leaf_state == "failed"][-1]
    assert "aborted (operator says stop)" in final.message and "sent home (RTL)" in final.message
    events = sitl_log.read_text()[len(flown_before) :]
    assert "mode RTL" in events, events
    chunks = operator.mission_chunks("m2")
    if chunks:  # what was captured before the abort still ends with its last
        assert wait_until(lambda: any(c.meta.last for c in operator.mission_chunks("m2")), 5.0)


def test_sigterm_during_a_flight_sends_the_vehicle_home_and_exits_0(flying):
    operator, sitl_log, agent_log, process = flying
    flown_before = sitl_log.read_text()
    operator.plan("m3", _plan())
    started = wait_until(
        lambda: any((s.leaf_progress or 0) > 0 for s in operator.mission_states("m3")), 2 * WAIT_S, 0.1
    )  # the vehicle lands after the last test's abort first
    assert started, log_tail(agent_log)
    process.terminate()
    assert process.wait(WAIT_S) == 0, log_tail(agent_log)
    assert wait_until(lambda: "mode RTL" in sitl_log.read_text()[len(flown_before) :], 10.0), log_tail(sitl_log)
    assert "agent q0 left the bus" in agent_log.read_text()
    assert "Traceback" not in agent_log.read_text(), log_tail(agent_log)


def test_without_a_vehicle_the_agent_fails_in_one_line():
    fleet = Path(__file__).parents[1] / "examples/motala/fleet.yaml"
    done = subprocess.run(
        [sys.executable, "-m", "services.cli", "agent", "--fleet", str(fleet), "--id", "rmax0",
         "--mavlink", f"udpin:127.0.0.1:{free_udp_port()}", "--heartbeat-timeout", "1", "-l", free_endpoint()],
        capture_output=True, text=True, env=ENV, cwd=ROOT, timeout=WAIT_S,
    )  # fmt: skip
    assert done.returncode == 1
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: no vehicle HEARTBEAT") and "skyfuse sitl" in lines[0], lines


def test_every_agent_of_a_mission_builds_the_same_world_from_the_plans_region():
    region = mission_region(_plan())
    worlds = [world_for_region(region, 100.0, seed=3) for _ in range(2)]
    assert worlds[0].crs.to_epsg() == 32633
    assert worlds[0].origin_lonlat_alt == worlds[1].origin_lonlat_alt
    assert repr(worlds[0]) == repr(worlds[1]) and worlds[0].site.houses == worlds[1].site.houses
    lon_min, lat_min, _, _ = region.bounds
    lon0, lat0, alt0 = worlds[0].origin_lonlat_alt
    assert lon0 < lon_min and lat0 < lat_min and alt0 == 100.0  # the margin is south-west of the region


def test_a_region_by_a_zone_boundary_gets_its_own_zone_even_when_the_margin_crosses_it():
    import shapely

    region = shapely.box(18.0005, 58.5, 18.003, 58.501)  # UTM 34N; 80 m of margin reach back into 33N
    world = world_for_region(region, 50.0)
    assert world.crs.to_epsg() == 32634
    assert world.origin_lonlat_alt[0] < 18.0  # the corner itself lies in 33N


def test_the_sensor_is_the_config_files_else_the_profiles_first():
    profile = (
        Fleet.model_validate(FLEET)
        .get("q0")
        .model_copy(
            update={"sensors": [Fleet.model_validate(FLEET).get("q0").sensors[0].model_copy(update={"type": "radar"})]}
        )
    )
    assert flight_config(profile, AgentConfig()).sensor == "radar"
    assert flight_config(profile, AgentConfig(sensor="camera")).sensor == "camera"
    assert flight_config(profile, AgentConfig.model_validate({"chunk_s": 1.0})).sensor == "radar"
