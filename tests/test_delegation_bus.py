"""Delegation over Zenoh: a router in this process, the agents' hosts in other OS processes, real sessions on loopback.

The Delegator behind a ZenohBroker must allocate the Motala goal exactly as
behind the in-process LocalBroker. Every wait has a timeout, so a hang fails
its test instead of the suite.
"""

import logging
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import shapely

from delegation.broker import LocalBroker
from delegation.context import DelegationContext
from delegation.delegate import Delegator
from delegation.messages import Bid, CallForProposals, DelegateReply, DelegateRequest
from delegation.module import DelegationModule
from delegation.plan import PlanConfig, default_mission_start
from delegation.profiles import Fleet
from services.agent_host import AgentHost, ProfileMessage
from services.bus.codec import JSON_ENCODING, Encoded, Messages, encode_message
from services.bus.session import BusConfig, Mode, open_session
from services.delegation_host import CALLS, REPLIES, ZenohBroker
from services.inputs import read_model, read_tst
from tests.bus_peers import expect_line, router_session
from tst.geojson import GeoPolygon
from tst.model import ScanMapSingleNode, ScanMapSingleParams

ROOT = Path(__file__).resolve().parents[1]
GOAL = ROOT / "examples/motala/goal.json"
FLEET_FILE = ROOT / "examples/motala/fleet.yaml"
FLEET = read_model(FLEET_FILE, Fleet)
CONFIG = PlanConfig()
WAIT_S = 15.0  # generous on two shared cores; a hang still fails

# The other process: the hosts of the agents named in argv (all the fleet's when none), until stdin says done.
HOSTS = textwrap.dedent(
    """
    import sys
    from contextlib import ExitStack
    from delegation.module import DelegationModule
    from delegation.plan import PlanConfig
    from delegation.profiles import Fleet
    from services.agent_host import AgentHost
    from services.bus.session import BusConfig, open_session
    from services.inputs import read_model

    endpoint, fleet_file, ids = sys.argv[1], sys.argv[2], sys.argv[3:]
    fleet = read_model(fleet_file, Fleet)
    coverage = PlanConfig().coverage
    with open_session(BusConfig(mode="client", connect=[endpoint])) as bus, ExitStack() as hosts:
        for agent in ids or [a.id for a in fleet.agents]:
            hosts.enter_context(AgentHost(bus, None, DelegationModule(fleet.get(agent), coverage)))
        print("ready", flush=True)
        sys.stdin.readline()
    print("closed", flush=True)
    """
)


@pytest.fixture
def router():
    """A router session in this process, on its own loopback port."""
    with router_session() as bus:
        yield bus


@pytest.fixture
def client(router):
    """A client session of the router, in this process: where the delegation service would sit."""
    with open_session(BusConfig(mode=Mode.client, connect=[router.endpoint])) as bus:
        yield bus


@pytest.fixture
def hosts(router):
    """Starts a process hosting the given agents and waits until it says ready; kills whatever is left at the end."""
    started: list[subprocess.Popen] = []

    def start(*agents: str) -> subprocess.Popen:
        process = subprocess.Popen(
            [sys.executable, "-c", HOSTS, router.endpoint, str(FLEET_FILE), *agents],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env={**os.environ, "PYTHONPATH": str(ROOT)},
            cwd=ROOT,
        )
        started.append(process)
        return process

    yield start
    for process in started:
        if process.poll() is None:
            process.kill()  # SIGKILL ends a stopped process too
        process.communicate(timeout=WAIT_S)


def _expect(process: subprocess.Popen, word: str) -> None:
    expect_line(process, word, WAIT_S, "the hosts")


def _wait_for_agents(broker: ZenohBroker, expected: list[str]) -> None:
    deadline = time.monotonic() + WAIT_S
    while (seen := broker.agent_ids()) != expected:
        assert time.monotonic() < deadline, f"agents {seen}, expected {expected}"
        time.sleep(0.05)


def _finish(process: subprocess.Popen) -> float:
    """Tell the hosts to close and return how long they took to exit, which they must do cleanly."""
    start = time.monotonic()
    process.stdin.write("done\n")
    process.stdin.flush()
    _expect(process, "closed")
    try:
        _, err = process.communicate(timeout=WAIT_S)
    except subprocess.TimeoutExpired:
        process.kill()
        pytest.fail(f"the hosts did not exit within {WAIT_S} s")
    assert process.returncode == 0, err
    return time.monotonic() - start


def _allocation(broker) -> tuple[list[tuple[str, float]], list[dict], list[tuple[str, str, str]]]:
    """Delegate the Motala goal as `skyfuse plan` does: each scan leaf's (agent, area in m²) and params, the log."""
    goal = read_tst(GOAL)
    delegator = Delegator(broker, CONFIG.delegator, CONFIG.partition)
    context = DelegationContext(mission_start=default_mission_start(goal))
    outcome = delegator.delegate(CONFIG.operator, CONFIG.delegator, goal, context)
    assert outcome.ok, outcome.reason
    leaves = [node for _, node in outcome.node.walk() if node.kind == "scan-map-single"]
    shares = [(leaf.agent, outcome.frame.to_metric(leaf.params.region.to_shapely()).area) for leaf in leaves]
    params = [leaf.params.model_dump() for leaf in leaves]
    return shares, params, [(e.delegatee, e.node, e.outcome) for e in delegator.events]


def _local_broker() -> LocalBroker:
    return LocalBroker([DelegationModule(agent, CONFIG.coverage) for agent in FLEET.agents])


def _call_for_proposals(invited: list[str] | None = None) -> CallForProposals:
    """A call for proposals on the Motala region, as the delegator sends for a scan-map it expands."""
    goal = read_tst(GOAL)
    node = ScanMapSingleNode(params=ScanMapSingleParams(region=goal.params.region, no_fly=goal.params.no_fly))
    return CallForProposals(
        node=node, context=DelegationContext(mission_start=default_mission_start(goal)), invited=invited
    )


def _delegate_request(agent: str) -> DelegateRequest:
    """A 200 m square beside the agent's start, for it to take on."""
    start = FLEET.get(agent).start
    square = shapely.box(start.lon + 0.001, start.lat + 0.001, start.lon + 0.0044, start.lat + 0.0028)
    node = ScanMapSingleNode(params=ScanMapSingleParams(region=GeoPolygon.from_shapely(square)))
    context = DelegationContext(mission_start=default_mission_start(read_tst(GOAL)))
    return DelegateRequest(delegator="gs", delegatee=agent, node=node, context=context)


def _raw(payload: bytes) -> Encoded:
    return Encoded(payload, JSON_ENCODING)


# The same allocation over the bus as in one process


@pytest.mark.parametrize("processes", [[()], [("rmax0",), ("fw0",)]], ids=["one process", "two processes"])
def test_the_motala_goal_is_allocated_over_zenoh_as_in_one_process(client, hosts, processes):
    started = [hosts(*agents) for agents in processes]
    for process in started:
        _expect(process, "ready")
    broker = ZenohBroker(client, timeout_s=WAIT_S)
    _wait_for_agents(broker, ["fw0", "rmax0"])

    over_bus, bus_params, bus_events = _allocation(broker)
    in_process, local_params, local_events = _allocation(_local_broker())

    assert [agent for agent, _ in over_bus] == [agent for agent, _ in in_process] == ["fw0", "rmax0"]
    assert [area for _, area in over_bus] == pytest.approx([area for _, area in in_process], abs=1e-6)
    assert bus_events == local_events
    assert bus_params == local_params  # paths and all: JSON carries every float exactly
    for process in started:
        assert _finish(process) < 5


def test_an_agent_answers_its_profile_and_refuses_a_payload_where_none_belongs(client, hosts):
    _expect(hosts("rmax0"), "ready")
    _wait_for_agents(ZenohBroker(client, timeout_s=WAIT_S), ["rmax0"])
    profiles = Messages(ProfileMessage)
    [answer] = client.ask(client.keys.profile("rmax0"), None, profiles.decode, WAIT_S)
    assert answer.value.profile == FLEET.get("rmax0")
    [refused] = client.ask(client.keys.profile("rmax0"), _raw(b"{}"), profiles.decode, WAIT_S)
    assert refused.value is None and "takes no payload" in refused.error


def test_a_call_for_proposals_reaches_only_the_invited(client, hosts):
    _expect(hosts(), "ready")
    broker = ZenohBroker(client, timeout_s=WAIT_S)
    _wait_for_agents(broker, ["fw0", "rmax0"])
    local = _local_broker()
    for invited in (None, ["rmax0"], ["rmax0", "fw0"], ["ghost", "fw0"], []):
        cfp = _call_for_proposals(invited)
        assert broker.call_for_proposals(cfp) == local.call_for_proposals(cfp), invited


# Agents that die or hang


def test_a_killed_agent_disappears_and_the_auction_goes_on_without_it(client, hosts):
    rmax, fw = hosts("rmax0"), hosts("fw0")
    _expect(rmax, "ready")
    _expect(fw, "ready")
    broker = ZenohBroker(client, timeout_s=2.0)
    _wait_for_agents(broker, ["fw0", "rmax0"])
    fw.kill()
    _wait_for_agents(broker, ["rmax0"])  # SIGKILL closes its link: the router drops its token at once

    start = time.monotonic()
    bids = broker.call_for_proposals(_call_for_proposals())
    assert [b.agent for b in bids] == ["rmax0"]
    assert time.monotonic() - start < 2.0  # it had no queryable left to wait for
    refused = broker.delegate(_delegate_request("fw0"))
    assert not refused.accepted and refused.reasons == ["no agent 'fw0' is reachable"]


def test_an_agent_that_hangs_is_absent_from_the_auction_after_the_timeout(client, hosts):
    rmax, fw = hosts("rmax0"), hosts("fw0")
    _expect(rmax, "ready")
    _expect(fw, "ready")
    broker = ZenohBroker(client, timeout_s=1.0)
    _wait_for_agents(broker, ["fw0", "rmax0"])
    os.kill(fw.pid, signal.SIGSTOP)  # its link stays up, so the router waits for its answer
    try:
        start = time.monotonic()
        bids = broker.call_for_proposals(_call_for_proposals())
        took = time.monotonic() - start
        assert [b.agent for b in bids] == ["rmax0"]
        assert 1.0 <= took < 3.0
        start = time.monotonic()
        refused = broker.delegate(_delegate_request("fw0"))
        assert time.monotonic() - start < 3.0
        assert not refused.accepted and refused.reasons == ["agent 'fw0' did not answer within 1 s"]
    finally:
        os.kill(fw.pid, signal.SIGKILL)
    assert _finish(rmax) < 5


# Bad payloads, both ways


BAD_CALLS = [
    (_raw(b"{not json"), "not JSON"),
    (None, "not JSON"),
    (_raw(b'{"kind": "delegate", "version": 1}'), "unknown kind 'delegate'; this key accepts 'cfp'"),
    (_raw(b'{"kind": "cfp", "version": 2}'), "cfp: version 2 is not supported"),
    (_raw(b'{"kind": "cfp", "version": 1, "node": {"kind": "scan-map-single"}}'), "cfp: node"),
    (_raw(b" " * (2 << 20)), "over the limit"),
]
BAD_REQUESTS = [
    (_raw(b"[1, 2"), "not JSON"),
    (None, "not JSON"),
    (_raw(encode_message(_call_for_proposals()).payload), "unknown kind 'cfp'; this key accepts 'delegate'"),
    (_raw(b'{"kind": "delegate", "version": 0}'), "delegate: version 0 is not supported"),
    (_raw(b'{"kind": "delegate", "version": 1, "delegator": "gs"}'), "delegate: delegatee"),
    (_raw(encode_message(_delegate_request("fw0")).payload), "the request is for agent 'fw0'; this is 'rmax0'"),
]


def test_each_malformed_request_gets_an_error_and_the_next_valid_one_its_answer(client, hosts):
    _expect(hosts("rmax0"), "ready")
    _wait_for_agents(ZenohBroker(client, timeout_s=WAIT_S), ["rmax0"])
    module = DelegationModule(FLEET.get("rmax0"), CONFIG.coverage)
    cfp, request = _call_for_proposals(), _delegate_request("rmax0")
    bids = Messages(Bid)
    for key, bad, valid, decode, expected in (
        (client.keys.bid("rmax0"), BAD_CALLS, cfp, bids.decode, module.bid(cfp)),
        (client.keys.delegate("rmax0"), BAD_REQUESTS, request, REPLIES.decode, module.accept(request)),
    ):
        for payload, reason in bad:
            [refused] = client.ask(key, payload, decode, WAIT_S)
            assert refused.value is None and reason in refused.error, (key, reason, refused.error)
            [answer] = client.ask(key, encode_message(valid), decode, WAIT_S)
            assert answer == (key, expected, None)
    assert expected.accepted  # the host planned the square for real, as the module does in this process


def test_malformed_and_foreign_bids_are_logged_and_dropped(router, client, hosts, caplog):
    _expect(hosts(), "ready")
    broker = ZenohBroker(client, timeout_s=WAIT_S)
    _wait_for_agents(broker, ["fw0", "rmax0"])
    # Bad bidders in this process: garbage, a bid signed with another agent's name, one for another auction, a crash.
    real = DelegationModule(FLEET.get("rmax0"), CONFIG.coverage)
    router.answer(router.keys.bid("liar"), CALLS.decode, lambda key, cfp: _raw(b"{"))
    router.answer(router.keys.bid("impostor"), CALLS.decode, lambda key, cfp: encode_message(real.bid(cfp)))
    router.answer(
        router.keys.bid("stale"),
        CALLS.decode,
        lambda key, cfp: encode_message(real.bid(cfp).model_copy(update={"agent": "stale", "auction_id": cfp.node.id})),
    )
    router.answer(router.keys.bid("broken"), CALLS.decode, lambda key, cfp: 1 / 0)
    with caplog.at_level(logging.WARNING, logger="services"):
        bids = broker.call_for_proposals(_call_for_proposals())
    assert [b.agent for b in bids] == ["fw0", "rmax0"]
    logged = "\n".join(r.getMessage() for r in caplog.records)
    assert "dropped a reply on skyfuse/agents/liar/delegation/bid: payload is not JSON" in logged
    assert "dropped a bid on skyfuse/agents/impostor/delegation/bid naming agent 'rmax0'" in logged
    assert "dropped a bid from stale for auction" in logged
    assert "refused the call for proposals of auction" in logged and "failed (ZeroDivisionError)" in logged


def test_a_delegation_nobody_can_take_is_refused_with_the_reason(router, client, caplog):
    broker = ZenohBroker(client, timeout_s=WAIT_S)
    start = time.monotonic()
    ghost = broker.delegate(_delegate_request("rmax0").model_copy(update={"delegatee": "ghost"}))
    assert ghost == DelegateReply(
        agent="ghost", accepted=False, failed_check="capability", reasons=["no agent 'ghost' is reachable"]
    )
    assert time.monotonic() - start < 2.0  # the router knows at once that no queryable matches
    bad = broker.delegate(_delegate_request("rmax0").model_copy(update={"delegatee": "a/b"}))
    assert not bad.accepted and "holds '/'" in bad.reasons[0]
    router.answer(router.keys.delegate("liar"), lambda p, e: None, lambda key, _: _raw(b"{}"))
    with caplog.at_level(logging.WARNING, logger="services"):
        liar = broker.delegate(_delegate_request("rmax0").model_copy(update={"delegatee": "liar"}))
    assert not liar.accepted and "could not be delegated to: no kind" in liar.reasons[0]
    assert any("delegation to liar failed" in r.getMessage() for r in caplog.records)


# Lifetimes


def test_a_closed_host_leaves_the_bus_and_its_session_can_go_on(router, client):
    module = DelegationModule(FLEET.get("rmax0"), CONFIG.coverage)
    broker = ZenohBroker(client, timeout_s=WAIT_S)
    with AgentHost(router, None, module) as host:
        _wait_for_agents(broker, ["rmax0"])
        with pytest.raises(RuntimeError, match="already started"):
            host.start()
    _wait_for_agents(broker, [])
    assert broker.call_for_proposals(_call_for_proposals()) == []
    host.close()  # again: nothing happens
    with AgentHost(router, None, module):  # the same agent again, on the same session
        _wait_for_agents(broker, ["rmax0"])


def test_a_host_refuses_a_profile_of_another_agent(router):
    with pytest.raises(ValueError, match="profile is agent 'fw0'"):
        AgentHost(router, None, DelegationModule(FLEET.get("rmax0")), FLEET.get("fw0"))
