"""`skyfuse agent` and `skyfuse status` as separate OS processes around a router in this process, on loopback.

The two Motala agents run as `skyfuse agent` processes for the whole module;
the last test stops one with SIGTERM. Every wait has a timeout, so a hang
fails its test instead of the suite.
"""

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from services.agent_state import STATES, AgentState, resting_state
from services.bus.codec import JSON_ENCODING
from services.bus.session import BusConfig, Mode, open_session
from services.delegation_host import ZenohBroker
from tests.bus_peers import free_endpoint, router_session
from tests.test_delegation_bus import FLEET, FLEET_FILE, _call_for_proposals, _local_broker

ROOT = Path(__file__).resolve().parents[1]
WAIT_S = 15.0  # generous on two shared cores; a hang still fails
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def _skyfuse(*args: str) -> list[str]:
    return [sys.executable, "-m", "services.cli", *args]


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(_skyfuse(*args), capture_output=True, text=True, env=ENV, cwd=ROOT, timeout=60)


def _next_line(process: subprocess.Popen) -> str:
    line: list[str] = []
    reader = threading.Thread(target=lambda: line.append(process.stdout.readline()), daemon=True)
    reader.start()
    reader.join(WAIT_S)
    return line[0].strip() if line else ""


@pytest.fixture(scope="module")
def router():
    with router_session() as bus:
        yield bus


@pytest.fixture(scope="module")
def agents(router):
    """`skyfuse agent` for each of the fleet's agents, each a client of the router, ready; killed if left at the end."""
    processes = {
        agent.id: subprocess.Popen(
            _skyfuse("agent", "--fleet", str(FLEET_FILE), "--id", agent.id, "-m", "client", "-e", router.endpoint),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=ENV,
            cwd=ROOT,
        )
        for agent in FLEET.agents
    }
    for agent, process in processes.items():
        line = _next_line(process)
        if line != f"agent {agent} ready: profile, bids, delegations, state at 2 Hz":
            process.kill()
            pytest.fail(f"agent {agent} said {line!r}; stderr:\n{process.communicate(timeout=WAIT_S)[1]}")
    yield processes
    for process in processes.values():
        if process.poll() is None:
            process.kill()
        process.communicate(timeout=WAIT_S)


@pytest.fixture
def broker(router):
    with open_session(BusConfig(mode=Mode.client, connect=[router.endpoint])) as bus:
        yield ZenohBroker(bus, timeout_s=WAIT_S)


def _wait_for_agents(broker: ZenohBroker, expected: list[str]) -> None:
    deadline = time.monotonic() + WAIT_S
    while (seen := broker.agent_ids()) != expected:
        assert time.monotonic() < deadline, f"agents {seen}, expected {expected}"
        time.sleep(0.05)


def test_an_unknown_id_fails_in_one_line_naming_the_fleets_ids():
    result = _run("agent", "--fleet", str(FLEET_FILE), "--id", "ghost")
    assert result.returncode == 1
    assert result.stderr.strip().splitlines() == [f"error: --id 'ghost' is not in {FLEET_FILE}; its agents: rmax0, fw0"]


def test_a_bad_agent_config_or_mavlink_url_fails_in_one_line_before_joining_the_bus(tmp_path):
    config = tmp_path / "agent.yaml"
    config.write_text("sensor: sonar\n")
    result = _run("agent", "--fleet", str(FLEET_FILE), "--id", "rmax0", "-c", str(config), "--mavlink", "udpin:x")
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 1 and len(lines) == 1 and "sensor" in lines[0] and str(config) in lines[0], lines
    result = _run("agent", "--fleet", str(FLEET_FILE), "--id", "rmax0", "--mavlink", "carrier-pigeon:1")
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 1 and len(lines) == 1 and "carrier-pigeon:1" in lines[0], lines


def test_status_without_a_router_fails_in_one_line():
    endpoint = free_endpoint()
    result = _run("status", "-e", endpoint, "--timeout", "1")
    assert result.returncode == 1
    assert result.stderr.strip().splitlines() == [
        f"error: no Zenoh router or peer reachable within 1 s (endpoints: {endpoint})"
    ]


def test_status_lists_both_agents_with_their_platform_and_says_there_is_no_operator(router, agents):
    result = _run("status", "-e", router.endpoint)
    assert result.returncode == 0, result.stderr
    rows = {
        line.split()[0]: line.split() for line in result.stdout.splitlines() if line.split()[:1] in (["rmax0"], ["fw0"])
    }
    assert rows["rmax0"][1:4] == ["rotary-wing", "lidar", "14.99900"]
    assert rows["fw0"][1:4] == ["fixed-wing", "camera", "15.02500"]
    assert "agents alive: 2" in result.stdout
    assert "services alive: none" in result.stdout
    assert "missions: not shown, no operator on the bus" in result.stdout


def test_status_shows_the_services_and_the_missions_an_operator_keeps(router, agents, broker):
    bus = broker.bus
    publisher = bus.latest_publisher(bus.keys.status("m1"), JSON_ENCODING)
    status = {"kind": "status", "version": 1, "mission": "m1", "state": "planned", "message": "over [fw0, rmax0]"}
    publisher.put(json.dumps(status).encode())  # before status runs: it must come from the publisher's cache
    token = bus.token(bus.keys.service_alive("operator"))
    try:
        result = _run("status", "-e", router.endpoint)
    finally:
        token.undeclare()
        publisher.undeclare()
    assert result.returncode == 0, result.stderr
    assert "services alive: operator" in result.stdout
    assert "mission m1: planned, over [fw0, rmax0]" in result.stdout  # not read as rich markup


def test_a_broker_collects_both_agents_bids_as_in_one_process(agents, broker):
    _wait_for_agents(broker, ["fw0", "rmax0"])
    cfp = _call_for_proposals()
    bids = broker.call_for_proposals(cfp)
    assert [bid.agent for bid in bids] == ["fw0", "rmax0"]  # by agent id when no one is named, as LocalBroker gives
    assert bids == _local_broker().call_for_proposals(cfp)


def test_the_state_comes_at_about_2_hz_with_kind_and_version_and_validates(agents, broker):
    bus = broker.bus
    raw: list[dict] = []
    decoded: list[AgentState] = []

    def on_sample(sample) -> None:
        raw.append(json.loads(sample.payload.to_bytes()))
        decoded.append(STATES.decode(sample.payload, sample.encoding))

    subscriber = bus.session.declare_subscriber(bus.keys.state("rmax0"), on_sample)
    try:
        time.sleep(0.3)  # the subscription reaches the agent's publisher
        count = len(raw)
        time.sleep(3.0)
        count = len(raw) - count
    finally:
        subscriber.undeclare()
    assert 4 <= count <= 8, f"{count} states in 3 s"
    gaps = sorted((b.time - a.time).total_seconds() for a, b in zip(decoded, decoded[1:]))
    assert 0.4 <= gaps[len(gaps) // 2] <= 0.6, gaps  # the median: one late sample on a busy machine is no failure
    assert all(message["kind"] == "agent-state" and message["version"] == 1 for message in raw)
    expected = resting_state(FLEET.get("rmax0"))
    last = decoded[-1]
    assert last.position == expected.position and last.position.alt_m is None
    assert (last.agent, last.source, last.leaf_progress, last.battery_fraction) == ("rmax0", "fleet-start", None, None)


def test_sigterm_ends_an_agent_within_5_s_with_code_0_and_it_leaves_status(router, agents, broker):
    fw0 = agents["fw0"]
    _wait_for_agents(broker, ["fw0", "rmax0"])
    start = time.monotonic()
    fw0.send_signal(signal.SIGTERM)
    try:
        out, err = fw0.communicate(timeout=5)
    except subprocess.TimeoutExpired:
        pytest.fail("the agent was still running 5 s after SIGTERM")
    assert fw0.returncode == 0, err
    assert time.monotonic() - start < 5
    assert out.strip().splitlines()[-1] == "agent fw0 left the bus"
    _wait_for_agents(broker, ["rmax0"])
    result = _run("status", "-e", router.endpoint)
    assert result.returncode == 0, result.stderr
    assert "agents alive: 1" in result.stdout
    assert "fw0" not in result.stdout and "rmax0" in result.stdout


def test_ctrl_c_ends_an_agent_as_cleanly(agents, broker):
    rmax0 = agents["rmax0"]
    rmax0.send_signal(signal.SIGINT)
    try:
        out, err = rmax0.communicate(timeout=5)
    except subprocess.TimeoutExpired:
        pytest.fail("the agent was still running 5 s after SIGINT")
    assert rmax0.returncode == 0, err
    assert out.strip().splitlines()[-1] == "agent rmax0 left the bus"
    _wait_for_agents(broker, [])
