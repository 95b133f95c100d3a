"""The delegation service apart from the operator (issue 12: every process may run on a different machine).

In this process: the two services on one session, the operator alone, and
the delegation service's rules for which goals it takes. As separate OS
processes on loopback: `skyfuse serve operator`, `skyfuse serve delegation`
and two `skyfuse agent`s around a router in this process. Every wait has a
timeout, so a hang fails its test instead of the suite.
"""

import logging
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from test_delegation_bus import FLEET, FLEET_FILE, GOAL

from services.bus.codec import JSON_ENCODING, Encoded, encode_message
from services.bus.session import BusConfig, Mode, open_session
from services.delegation_service import DelegationService
from services.inputs import read_tst
from services.operator import (
    PLAN_OUTCOMES,
    STATUSES,
    SUBMITTED,
    Abort,
    GoalMessage,
    OperatorConfig,
    OperatorService,
    PlanFailure,
    Status,
    Submit,
)
from services.store import MissionState, MissionStore
from tests.bus_peers import router_session, run_cli
from tst.serialization import to_data

ROOT = Path(__file__).resolve().parents[1]
WAIT_S = 30.0  # generous on two shared cores; a hang still fails
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
S = MissionState


def _wait_until(condition, what: str, timeout_s: float = WAIT_S):
    deadline = time.monotonic() + timeout_s
    while not (value := condition()):
        assert time.monotonic() < deadline, what
        time.sleep(0.05)
    return value


def _submit(bus) -> str:
    [answer] = bus.ask(bus.keys.submit(), encode_message(Submit(goal=GOAL.read_text())), SUBMITTED.decode, WAIT_S)
    assert answer.value is not None, answer.error
    return answer.value.mission


def _settled(store: MissionStore, mission: str):
    state = store.mission(mission).state
    return store.mission(mission) if state not in (S.SUBMITTED, S.DELEGATING) else None


# In this process


def test_operator_and_delegation_on_one_session_fail_a_goal_no_agent_can_take(tmp_path):
    with MissionStore(tmp_path / "missions.db") as store, router_session() as bus:
        with DelegationService(bus), OperatorService(bus, store):
            mission = _submit(bus)
            ended = _wait_until(lambda: _settled(store, mission), "the mission was not delegated")
        assert [s.state for s in store.status(mission)] == [S.SUBMITTED, S.DELEGATING, S.FAILED]
    assert ended.state == S.FAILED and "no agent can scan map-motala" in ended.reason


def test_with_no_delegation_service_a_mission_fails_after_the_wait_saying_so(tmp_path):
    with MissionStore(tmp_path / "missions.db") as store, router_session() as bus:
        with OperatorService(bus, store, OperatorConfig(delegation_wait_s=1.0)):
            started = time.monotonic()
            mission = _submit(bus)
            ended = _wait_until(lambda: _settled(store, mission), "the mission waits for ever")
            took = time.monotonic() - started
    assert ended.state == S.FAILED
    assert ended.reason == (
        "no delegation service on the bus for 1 s (skyfuse/services/delegation/alive); "
        "start one: skyfuse serve delegation"
    )
    assert 1.0 <= took < 5.0


def test_a_delegation_service_that_comes_within_the_wait_takes_the_goal(tmp_path):
    with MissionStore(tmp_path / "missions.db") as store, router_session() as bus:
        with OperatorService(bus, store, OperatorConfig(delegation_wait_s=5.0)):
            mission = _submit(bus)
            time.sleep(1.0)
            assert store.mission(mission).state == S.DELEGATING
            with open_session(BusConfig(mode=Mode.client, connect=[bus.endpoint])) as other, DelegationService(other):
                ended = _wait_until(lambda: _settled(store, mission), "the late delegation service took nothing")
    assert "no agent can scan map-motala" in ended.reason  # delegation's reason, not the wait's


class _Operator:
    """What an operator publishes for a mission, by hand: its goal and its status, through latest publishers."""

    def __init__(self, bus) -> None:
        self.bus = bus
        self.outcomes: dict[str, list] = {}
        self.lock = threading.Lock()
        bus.subscribe_latest(bus.keys.every_mission("plan"), PLAN_OUTCOMES.decode, self._on_outcome)

    def _on_outcome(self, key, outcome) -> None:
        with self.lock:
            self.outcomes.setdefault(outcome.mission, []).append(outcome)

    def publish(self, mission: str, state: MissionState, goal: bool = True) -> None:
        keys = self.bus.keys
        if goal:
            message = GoalMessage(mission=mission, tst=to_data(read_tst(GOAL)))
            self.bus.latest_publisher(keys.goal(mission), JSON_ENCODING).put(encode_message(message).payload)
        status = encode_message(Status(mission=mission, state=state)).payload
        self.bus.latest_publisher(keys.status(mission), JSON_ENCODING).put(status)

    def outcome(self, mission: str) -> list:
        with self.lock:
            return list(self.outcomes.get(mission, []))


def test_a_goal_is_delegated_once_only_while_its_status_says_delegating(caplog):
    """After a restart the caches bring every goal back: those planned or decided already are not delegated again."""
    with router_session() as bus, open_session(BusConfig(mode=Mode.client, connect=[bus.endpoint])) as other:
        operator = _Operator(other)
        operator.publish("planned", S.PLANNED)  # the operator moved on: planned, or failed, or aborted
        operator.publish("waiting", S.DELEGATING, goal=False)  # no goal yet
        operator.publish("wanted", S.DELEGATING)
        with caplog.at_level(logging.INFO, logger="services"), DelegationService(bus):
            [wanted] = _wait_until(lambda: operator.outcome("wanted"), "the wanted goal was not delegated")
            assert isinstance(wanted, PlanFailure) and "no agent can scan map-motala" in wanted.reason
            operator.publish("waiting", S.DELEGATING)  # its goal comes: now it is taken
            _wait_until(lambda: operator.outcome("waiting"), "the goal that came late was not delegated")
            operator.publish("wanted", S.DELEGATING)  # again: a second goal for a mission taken is not
            time.sleep(1.0)
    delegated = [
        r.getMessage().split()[2].rstrip(":") for r in caplog.records if "delegating mission" in r.getMessage()
    ]
    assert delegated == ["wanted", "waiting"]
    assert operator.outcome("planned") == [] and len(operator.outcome("wanted")) == 1


# Separate processes: a router here, `serve operator`, `serve delegation` and two `skyfuse agent`s


class _Process:
    """A skyfuse process whose stdout and stderr lines are read as they come, so a test can wait for a line."""

    def __init__(self, *args: str, cwd: Path = ROOT) -> None:
        self.args = args
        self.process = subprocess.Popen(
            [sys.executable, "-m", "services.cli", *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=ENV,
            cwd=cwd,
        )
        self.out: list[str] = []
        self.err: list[str] = []
        self.lock = threading.Lock()
        self._readers = [
            threading.Thread(target=self._read, args=(stream, lines), daemon=True)
            for stream, lines in ((self.process.stdout, self.out), (self.process.stderr, self.err))
        ]
        for reader in self._readers:
            reader.start()

    def _read(self, stream, lines: list[str]) -> None:
        for line in stream:
            with self.lock:
                lines.append(line.rstrip("\n"))

    def text(self, stream: str = "err") -> str:
        with self.lock:
            return "\n".join(self.out if stream == "out" else self.err)

    def wait_for(self, words: str, stream: str = "out", timeout_s: float = WAIT_S) -> None:
        deadline = time.monotonic() + timeout_s
        while words not in self.text(stream):
            if time.monotonic() >= deadline or self.process.poll() is not None:
                self.stop()
                pytest.fail(f"{' '.join(self.args[:2])} never said {words!r}; stderr:\n{self.text()}")
            time.sleep(0.05)

    def stop(self) -> int:
        """SIGTERM, then its exit code (it must exit promptly), its pipes read to the end."""
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
        try:
            code = self.process.wait(WAIT_S)
        except subprocess.TimeoutExpired:
            self.process.kill()
            code = self.process.wait(WAIT_S)
        for reader in self._readers:
            reader.join(WAIT_S)
        return code


def _skyfuse(*args: str) -> subprocess.CompletedProcess:
    return run_cli(*args, timeout=3 * WAIT_S)


@pytest.fixture(scope="module")
def router():
    with router_session() as bus:
        yield bus


@pytest.fixture(scope="module")
def deployment(router, tmp_path_factory):
    """The operator (with its store), the delegation service (in a folder of its own) and the fleet's agents."""
    folder = tmp_path_factory.mktemp("deployment")
    store = folder / "operator" / "missions.db"
    store.parent.mkdir()
    (folder / "delegation").mkdir()
    client = ("-m", "client", "-e", router.endpoint)
    started = []
    try:
        for agent in FLEET.agents:
            started.append(_Process("agent", "--fleet", str(FLEET_FILE), "--id", agent.id, *client))
        delegation = _Process("serve", "delegation", *client, cwd=folder / "delegation")
        operator = _Process("serve", "operator", "--store", str(store), *client)
        started += [delegation, operator]
        for process in started:
            process.wait_for(" ready: " if process.args[0] == "agent" else "serving ")
        yield operator, delegation, store
        for process in (operator, delegation):
            assert process.stop() == 0, process.text()
        assert "stopped operator" in operator.text() and "stopped delegation" in delegation.text()
        assert not list((folder / "delegation").iterdir())  # the delegation service keeps no store, no file
    finally:
        for process in started:
            process.stop()


def test_serve_operator_and_serve_delegation_apart_plan_a_goal_over_two_agents(deployment, router):
    operator, delegation, store_file = deployment
    done = _skyfuse("submit", str(GOAL), "--wait", "--until", "planned", "--timeout", str(2 * WAIT_S),
                    "-e", router.endpoint)  # fmt: skip
    assert done.returncode == 0, done.stderr
    mission = done.stdout.splitlines()[0].removeprefix("mission ")
    assert f"mission {mission} planned: planned over fw0, rmax0" in done.stdout
    assert "/fw0 " in done.stdout and "/rmax0 " in done.stdout, done.stdout
    assert f"delegating mission {mission}: map-motala" in delegation.text()
    assert f"mission {mission} planned" in delegation.text()
    with MissionStore(store_file) as store:
        assert [s.state for s in store.status(mission)] == [S.SUBMITTED, S.DELEGATING, S.PLANNED]
        plan = store.plan(mission)
        assert plan is not None and plan.version == 1
        assert {n.agent for _, n in plan.tst.walk() if n.kind == "scan-map-single"} == {"fw0", "rmax0"}


BAD_GOALS = [
    (Encoded(b"{not json", JSON_ENCODING), "payload is not JSON"),
    (Encoded(b'{"kind": "launch", "version": 1}', JSON_ENCODING), "unknown kind 'launch'; this key accepts 'goal'"),
    (Encoded(b'{"kind": "goal", "version": 7, "mission": "fuzz", "tst": {}}', JSON_ENCODING), "version 7"),
    (Encoded(b" " * (5 << 20), JSON_ENCODING), "over the limit"),
    (encode_message(GoalMessage(mission="other", tst={})), "naming mission 'other'"),
    (encode_message(GoalMessage(mission="fuzz", tst={"kind": "nosuch"})), "dropped the goal of mission fuzz"),
]


def test_bad_goals_are_dropped_with_a_log_line_and_the_next_valid_goal_is_planned(deployment, router):
    operator, delegation, store_file = deployment
    key = router.keys.goal("fuzz")
    for payload, _ in BAD_GOALS:
        router.put(key, payload)
    status = encode_message(Status(mission="fuzz", state=S.DELEGATING)).payload
    router.put(router.keys.status("fuzz"), Encoded(status, JSON_ENCODING))  # it would take a good goal now
    for _, logged in BAD_GOALS:
        delegation.wait_for(logged, "err")
    assert "delegating mission fuzz" not in delegation.text()
    done = _skyfuse("submit", str(GOAL), "--wait", "--until", "planned", "--timeout", str(2 * WAIT_S),
                    "-e", router.endpoint)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "planned: planned over fw0, rmax0" in done.stdout


def test_serve_operator_alone_fails_a_mission_saying_no_delegation_service_and_keeps_answering(tmp_path):
    with router_session() as alone:  # not the deployment's router, where a delegation service is
        _operator_alone(alone.endpoint, tmp_path)


def _operator_alone(endpoint_router: str, tmp_path: Path) -> None:
    operator = _Process("serve", "operator", "--store", str(tmp_path / "missions.db"), "-m", "client",
                        "-e", endpoint_router)  # fmt: skip
    try:
        operator.wait_for("serving operator")
        started = time.monotonic()
        done = _skyfuse("submit", str(GOAL), "--wait", "--timeout", str(2 * WAIT_S), "-e", endpoint_router)
        assert done.returncode == 1
        assert "no delegation service on the bus for 10 s" in done.stderr, done.stderr
        assert "start one: skyfuse serve delegation" in done.stderr
        assert 10.0 <= time.monotonic() - started < 10.0 + WAIT_S
        with open_session(BusConfig(mode=Mode.client, connect=[endpoint_router])) as bus:  # it still answers
            mission = _submit(bus)
            [aborted] = bus.ask(bus.keys.abort(mission), encode_message(Abort(reason="test")), STATUSES.decode, WAIT_S)
            assert aborted.value is not None and aborted.value.state == S.ABORTED, aborted.error
    finally:
        assert operator.stop() == 0, operator.text()


def test_a_restarted_operator_puts_its_planned_missions_plan_and_status_back_on_the_bus(tmp_path):
    """With the delegation service gone too, the plan a late agent needs comes from the operator's store."""
    from tst.model import node_from_dict

    region = {"type": "Polygon", "coordinates": [[[15.0, 58.5], [15.002, 58.5], [15.002, 58.5009], [15.0, 58.5]]]}
    leaf = {"kind": "scan-map-single", "agent": "rmax0", "params": {"region": region}}
    with MissionStore(tmp_path / "missions.db") as store, router_session() as bus:
        mission = store.add_mission(read_tst(GOAL)).id
        store.advance(mission, S.DELEGATING, "delegating")
        store.add_plan(mission, node_from_dict({"kind": "conc", "children": [leaf]}))
        store.advance(mission, S.PLANNED, "planned over rmax0")
        with OperatorService(bus, store), open_session(BusConfig(mode=Mode.client, connect=[bus.endpoint])) as late:
            heard: dict[str, object] = {}
            late.subscribe_latest(
                late.keys.plan(mission), PLAN_OUTCOMES.decode, lambda k, m: heard.setdefault("plan", m)
            )
            late.subscribe_latest(
                late.keys.status(mission), STATUSES.decode, lambda k, m: heard.setdefault("status", m)
            )
            _wait_until(lambda: len(heard) == 2, f"a late subscriber heard {heard}")
    assert heard["plan"].plan_version == 1 and heard["plan"].tst["children"][0]["agent"] == "rmax0"
    assert heard["status"].state == S.PLANNED and heard["status"].message == "planned over rmax0"
