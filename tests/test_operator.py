"""The operator over the bus: `skyfuse serve all`, the Motala agents' hosts and `skyfuse submit` as separate OS
processes on loopback. Every wait has a timeout, so a hang fails its test instead of the suite."""

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from test_delegation_bus import FLEET_FILE, GOAL, HOSTS

from services.bus.codec import JSON_ENCODING, Encoded, PayloadError, encode_message
from services.bus.session import BusConfig, Mode, open_session
from services.operator import STATUSES, SUBMITTED, Abort, Submit, goal_of
from services.store import MissionState, MissionStore
from tests.bus_peers import free_endpoint, run_cli
from tst.validate import TSTValidationError

ROOT = Path(__file__).resolve().parents[1]
WAIT_S = 30.0  # generous on two shared cores; a hang still fails
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def _start(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen(
        args, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV, cwd=ROOT
    )


def _line(process: subprocess.Popen, starts: str) -> str:
    """The process's next stdout line, which must start with `starts`, within the timeout."""
    line: list[str] = []
    reader = threading.Thread(target=lambda: line.append(process.stdout.readline()), daemon=True)
    reader.start()
    reader.join(WAIT_S)
    if not line or not line[0].startswith(starts):
        process.kill()
        _, err = process.communicate(timeout=WAIT_S)
        pytest.fail(f"the process said {line!r}, expected {starts!r}…; stderr:\n{err}")
    return line[0]


def _skyfuse(*args: str) -> subprocess.CompletedProcess:
    return run_cli(*args, timeout=2 * WAIT_S)


@pytest.fixture
def serve_all(tmp_path):
    """`skyfuse serve all` on its own port, with its store in tmp_path; SIGTERM must stop it promptly and cleanly."""
    endpoint = free_endpoint()
    store = tmp_path / "missions.db"
    serve = _start([sys.executable, "-m", "services.cli", "serve", "all", "--store", str(store), "-l", endpoint])
    try:
        _line(serve, "serving router, operator, delegation")
        yield endpoint, store
        started = time.monotonic()
        serve.send_signal(signal.SIGTERM)
        _, err = serve.communicate(timeout=WAIT_S)
        assert serve.returncode == 0, err
        assert time.monotonic() - started < 10.0, "serve took too long to stop"
        assert "stopped router, operator, delegation" in err
    finally:
        if serve.poll() is None:
            serve.kill()
            serve.communicate(timeout=WAIT_S)


@pytest.fixture
def system(serve_all):
    """`serve all`, and the Motala fleet hosted in another process, which must close cleanly."""
    endpoint, _ = serve_all
    hosts = _start([sys.executable, "-c", HOSTS, endpoint, str(FLEET_FILE)])
    try:
        _line(hosts, "ready")
        yield serve_all
        hosts.stdin.write("done\n")
        hosts.stdin.flush()
        _line(hosts, "closed")
        _, err = hosts.communicate(timeout=WAIT_S)
        assert hosts.returncode == 0, err
    finally:
        if hosts.poll() is None:
            hosts.kill()
            hosts.communicate(timeout=WAIT_S)


def test_a_submitted_goal_is_planned_over_both_agents_and_stored(system):
    endpoint, store_file = system
    done = _skyfuse("submit", str(GOAL), "--wait", "--until", "planned", "--timeout", str(WAIT_S), "-e", endpoint)
    assert done.returncode == 0, done.stderr
    mission = done.stdout.splitlines()[0].removeprefix("mission ")
    assert "scan-map-single" in done.stdout
    assert "/fw0 " in done.stdout and "/rmax0 " in done.stdout, done.stdout
    assert f"mission {mission} planned: planned over fw0, rmax0" in done.stdout
    with MissionStore(store_file) as store:
        stored = store.mission(mission)
        assert stored.state == MissionState.PLANNED
        plan = store.plan(mission)
        assert plan is not None and plan.version == 1
        agents = {n.agent for _, n in plan.tst.walk() if n.kind == "scan-map-single"}
        assert agents == {"fw0", "rmax0"}
        assert [s.state for s in store.status(mission)] == [
            MissionState.SUBMITTED,
            MissionState.DELEGATING,
            MissionState.PLANNED,
        ]


def test_an_invalid_goal_gets_its_errors_and_nothing_is_stored(system, tmp_path):
    endpoint, store_file = system
    goal = json.loads(GOAL.read_text())
    goal["params"]["overlap"] = 5  # the error names the node (the root) and the field
    with open_session(BusConfig(mode=Mode.client, connect=[endpoint])) as bus:
        answers = bus.ask(bus.keys.submit(), encode_message(Submit(goal=goal)), SUBMITTED.decode, WAIT_S)
    assert len(answers) == 1 and answers[0].value is None
    assert (
        "invalid TST" in answers[0].error
        and "/ (goal): params.overlap: Input should be less than 1" in answers[0].error
    ), answers[0].error
    with MissionStore(store_file) as store:
        assert store.missions() == []


def test_a_malformed_submit_gets_an_error_and_the_service_keeps_working(system):
    endpoint, store_file = system
    bad = [
        Encoded(b"not json", JSON_ENCODING),
        Encoded(b'{"kind": "launch", "version": 1}', JSON_ENCODING),
        Encoded(b'{"kind": "submit", "version": 9, "goal": {}}', JSON_ENCODING),
        Encoded(b'{"kind": "submit", "version": 1, "goal": "{not json"}', JSON_ENCODING),
        Encoded(b"x" * (2 << 20), JSON_ENCODING),
    ]
    with open_session(BusConfig(mode=Mode.client, connect=[endpoint])) as bus:
        for payload in bad:
            answers = bus.ask(bus.keys.submit(), payload, SUBMITTED.decode, WAIT_S)
            assert len(answers) == 1 and answers[0].value is None and answers[0].error, answers
        with MissionStore(store_file) as store:
            assert store.missions() == []
        # the service still answers: a goal given as JSON text is taken, and the mission can be aborted
        answers = bus.ask(bus.keys.submit(), encode_message(Submit(goal=GOAL.read_text())), SUBMITTED.decode, WAIT_S)
        mission = answers[0].value.mission
        key = bus.keys.abort(mission)
        for payload in [Encoded(b"[]", JSON_ENCODING), Encoded(b'{"kind": "abort", "version": 2}', JSON_ENCODING)]:
            payload_error = bus.ask(key, payload, STATUSES.decode, WAIT_S)
            assert len(payload_error) == 1 and payload_error[0].error, payload_error
        unknown = bus.ask(bus.keys.abort("nosuch"), encode_message(Abort()), STATUSES.decode, WAIT_S)
        assert len(unknown) == 1 and "no mission 'nosuch'" in unknown[0].error, unknown
        status = bus.ask(key, encode_message(Abort(reason="test")), STATUSES.decode, WAIT_S)[0].value
        assert status.state == MissionState.ABORTED and status.message == "test"
        again = bus.ask(key, encode_message(Abort()), STATUSES.decode, WAIT_S)[0]
        assert again.value is None and "cannot go from aborted" in again.error
    with MissionStore(store_file) as store:
        assert store.mission(mission).state == MissionState.ABORTED


def test_submit_checks_the_goal_file_before_sending_it(tmp_path):
    goal = json.loads(GOAL.read_text())
    goal["params"]["overlap"] = 5
    bad = tmp_path / "goal.json"
    bad.write_text(json.dumps(goal))
    done = _skyfuse("submit", str(bad), "--timeout", "1", "-e", free_endpoint())
    assert done.returncode == 1
    assert "/ (goal): params.overlap: Input should be less than 1" in done.stderr, done.stderr


def test_a_goal_no_agent_can_take_fails_with_the_reason(serve_all):
    endpoint, store_file = serve_all
    done = _skyfuse("submit", str(GOAL), "--wait", "--timeout", str(WAIT_S), "-e", endpoint)
    assert done.returncode == 1
    assert "failed: the goal cannot be satisfied: no agent can scan map-motala" in done.stderr, done.stderr
    mission = done.stdout.splitlines()[0].removeprefix("mission ")
    with MissionStore(store_file) as store:
        assert store.mission(mission).state == MissionState.FAILED
        assert store.plan(mission) is None


def test_skyfuse_abort_aborts_a_mission_once_and_names_what_it_refuses(tmp_path):
    endpoint = free_endpoint()
    # No delegation service: the mission stays delegating for delegation_wait_s, long enough to abort it.
    serve = [sys.executable, "-m", "services.cli", "serve", "router", "operator", "--store", str(tmp_path / "m.db")]
    operator = _start([*serve, "-l", endpoint])
    try:
        _line(operator, "serving router, operator")
        submitted = _skyfuse("submit", str(GOAL), "--timeout", str(WAIT_S), "-e", endpoint)
        assert submitted.returncode == 0, submitted.stderr
        mission = submitted.stdout.split()[1]
        aborted = _skyfuse("abort", mission, "--reason", "weather", "-e", endpoint)
        assert aborted.returncode == 0, aborted.stderr
        assert aborted.stdout.strip() == f"mission {mission} aborted: weather"
        again = _skyfuse("abort", mission, "-e", endpoint)
        assert again.returncode == 1 and "the operator refused" in again.stderr, again.stderr
        unknown = _skyfuse("abort", "no-such-mission", "-e", endpoint)
        assert unknown.returncode == 1 and "no-such-mission" in unknown.stderr, unknown.stderr
    finally:
        operator.send_signal(signal.SIGTERM)
        operator.communicate(timeout=WAIT_S)
    with MissionStore(tmp_path / "m.db") as store:
        assert store.mission(mission).state == MissionState.ABORTED


def test_without_an_operator_submit_says_so_at_once():
    endpoint = free_endpoint()
    router = _start([sys.executable, "-m", "services.cli", "serve", "router", "-l", endpoint])
    try:
        _line(router, "serving router on")
        started = time.monotonic()
        done = _skyfuse("submit", str(GOAL), "--wait", "--timeout", str(WAIT_S), "-e", endpoint)
        assert done.returncode == 1 and "no operator answered" in done.stderr, done.stderr
        assert time.monotonic() - started < WAIT_S / 2  # the router answers that no queryable matches
        router.send_signal(signal.SIGINT)
        _, err = router.communicate(timeout=WAIT_S)
        assert router.returncode == 0 and "stopped router" in err, err
    finally:
        if router.poll() is None:
            router.kill()
            router.communicate(timeout=WAIT_S)


def test_a_goal_is_taken_as_json_data_or_text_and_bad_text_is_a_payload_error():
    data = json.loads(GOAL.read_text())
    from_data, from_text = goal_of(Submit(goal=data)), goal_of(Submit(goal=GOAL.read_text()))
    assert from_data.label == from_text.label == "map-motala"
    assert from_data.params == from_text.params and from_data.constraints == from_text.constraints
    with pytest.raises(PayloadError, match="goal: not JSON text"):
        goal_of(Submit(goal="{oops"))
    with pytest.raises(TSTValidationError, match="a TST is an object"):
        goal_of(Submit(goal="[1, 2]"))


def test_a_restarted_operator_offers_what_was_submitted_or_delegating_to_delegation_again(tmp_path):
    """Delegation is a service of its own now: an operator's restart cuts no delegation off, so a mission left
    delegating is offered again, as a submitted one is (here to a delegation service on the same session)."""
    from services.delegation_service import DelegationService
    from services.inputs import read_tst
    from services.operator import OperatorService

    goal = read_tst(GOAL)
    with MissionStore(tmp_path / "missions.db") as store:
        waiting = store.add_mission(goal).id
        cut_off = store.add_mission(goal).id
        store.advance(cut_off, MissionState.DELEGATING, "delegating")
        with open_session(BusConfig(mode=Mode.router, listen=[free_endpoint()])) as bus:
            with DelegationService(bus), OperatorService(bus, store):
                deadline = time.monotonic() + WAIT_S
                while {store.mission(m).state for m in (waiting, cut_off)} & {MissionState.SUBMITTED,
                                                                               MissionState.DELEGATING}:  # fmt: skip
                    assert time.monotonic() < deadline, "the missions were not delegated"
                    time.sleep(0.05)
        # no agent is on this bus, so both delegations fail, with the delegator's reason
        for mission in (waiting, cut_off):
            assert store.mission(mission).state == MissionState.FAILED
            assert "no agent can scan map-motala" in store.mission(mission).reason


def test_missions_still_queued_at_close_stay_submitted_for_the_next_run(tmp_path):
    from services.inputs import read_tst
    from services.operator import OperatorService

    with MissionStore(tmp_path / "missions.db") as store:
        with open_session(BusConfig(mode=Mode.router, listen=[free_endpoint()])) as bus:
            operator = OperatorService(bus, store)
            operator._stopping.set()  # closing: the worker takes nothing more
            operator.start()
            answers = bus.ask(
                bus.keys.submit(), encode_message(Submit(goal=GOAL.read_text())), SUBMITTED.decode, WAIT_S
            )
            operator.close()
        assert store.mission(answers[0].value.mission).state == MissionState.SUBMITTED
        assert read_tst(GOAL).label == store.mission(answers[0].value.mission).goal.label


# Following the flight: an operator in this process, its missions already planned in the store, and the agents'
# states and tokens from other sessions, as `skyfuse agent --mavlink` would send them.

REGION = {"type": "Polygon", "coordinates": [[[15.0, 58.5], [15.002, 58.5], [15.002, 58.5009], [15.0, 58.5]]]}


def _planned(store: MissionStore, agents: list[str]) -> str:
    from services.inputs import read_tst
    from tst.model import node_from_dict

    leaves = [{"kind": "scan-map-single", "agent": a, "params": {"region": REGION}} for a in agents]
    mission = store.add_mission(read_tst(GOAL)).id
    store.advance(mission, MissionState.DELEGATING, "delegating")
    store.add_plan(mission, node_from_dict({"kind": "conc", "children": leaves}))
    store.advance(mission, MissionState.PLANNED, f"planned over {', '.join(agents)}")
    return mission


class _Agents:
    """Agents' states put from a session of their own, and the missions' statuses as a client sees them."""

    def __init__(self, bus) -> None:
        from services.bus.session import wait_for_subscribers

        self.bus, self.seen, self.lock = bus, {}, threading.Lock()
        self.publishers = {a: bus.publisher(bus.keys.state(a), JSON_ENCODING) for a in ("fw0", "rmax0")}
        for publisher in self.publishers.values():
            assert wait_for_subscribers(publisher, WAIT_S), "the operator does not subscribe to agents' states"
        bus.subscribe_latest(bus.keys.every_mission("status"), STATUSES.decode, self._on_status)

    def _on_status(self, key, status) -> None:
        with self.lock:
            self.seen[status.mission] = status

    def status(self, mission: str):
        with self.lock:
            return self.seen.get(mission)

    def report(self, agent: str, mission: str, leaf_state: str, until: MissionState | None = None, **fields):
        """Put the agent's state at 10 Hz until the mission's status is `until` (once when None); that status."""
        from services.agent_state import resting_state
        from tests.test_delegation_bus import FLEET

        state = resting_state(FLEET.get(agent)).model_copy(
            update={"mission": mission, "leaf": "leaf", "leaf_state": leaf_state, **fields}
        )
        deadline = time.monotonic() + WAIT_S
        while True:
            self.publishers[agent].put(encode_message(state).payload)
            status = self.status(mission)
            if until is None or (status is not None and status.state == until):
                return status
            assert time.monotonic() < deadline, f"mission {mission} is {status}, not {until}"
            time.sleep(0.1)


@pytest.fixture
def following(tmp_path):
    from services.operator import OperatorService
    from tests.bus_peers import router_session

    with MissionStore(tmp_path / "missions.db") as store:
        missions = {name: _planned(store, agents) for name, agents in
                    [("flown", ["fw0", "rmax0"]), ("left", ["rmax0"]), ("failed", ["fw0"])]}  # fmt: skip
        with router_session() as router, OperatorService(router, store):  # it follows the planned ones it finds
            with open_session(BusConfig(mode=Mode.client, connect=[router.endpoint])) as bus:
                yield store, missions, _Agents(bus), router.endpoint


def test_a_mission_goes_flying_at_its_first_agent_and_done_when_every_leaf_agent_is(following):
    store, missions, agents, _ = following
    mission = missions["flown"]
    agents.report("rmax0", missions["left"], "idle")  # another mission's, or no leaf: nothing moves
    flying = agents.report("fw0", mission, "flying", until=MissionState.FLYING, leaf_progress=0.2)
    assert flying.message == "fw0 started its leaf"
    agents.report("rmax0", mission, "done", chunks=3, points=100)
    time.sleep(1.0)
    assert agents.status(mission).state == MissionState.FLYING  # fw0 is still flying
    done = agents.report("fw0", mission, "done", until=MissionState.DONE, chunks=2, points=50)
    assert done.message == "flown by fw0, rmax0: 5 chunks, 150 points"
    assert [s.state for s in store.status(mission)][-3:] == [MissionState.PLANNED, MissionState.FLYING,
                                                             MissionState.DONE]  # fmt: skip
    assert store.mission(missions["left"]).state == MissionState.PLANNED


def test_a_flying_mission_fails_when_its_agent_leaves_the_bus_or_reports_a_failure(following):
    store, missions, agents, endpoint = following
    with open_session(BusConfig(mode=Mode.client, connect=[endpoint])) as rmax0:
        rmax0.token(rmax0.keys.alive("rmax0"))
        agents.report("rmax0", missions["left"], "flying", until=MissionState.FLYING)
    deadline = time.monotonic() + WAIT_S
    while (status := agents.status(missions["left"])).state != MissionState.FAILED:
        assert time.monotonic() < deadline, status
        time.sleep(0.05)
    assert status.message == "agent rmax0 left the bus while flying"
    failed = agents.report("fw0", missions["failed"], "failed", until=MissionState.FAILED, message="link lost")
    assert failed.message == "agent fw0 failed: link lost"
    assert store.mission(missions["failed"]).state == MissionState.FAILED
    assert store.mission(missions["flown"]).state == MissionState.PLANNED  # fw0's failure was another mission's


@pytest.mark.parametrize("ending", ["done", "failed"])
def test_submit_wait_follows_the_flight_to_its_end_with_a_bar_per_agent(system, ending):
    """The agents' states (sent from here, as flying agents would) move the mission; submit exits with its end."""
    endpoint, store_file = system
    submit = _start([sys.executable, "-m", "services.cli", "submit", str(GOAL), "--wait", "--timeout",
                     str(2 * WAIT_S), "-e", endpoint])  # fmt: skip
    try:
        mission = _line(submit, "mission ").split()[1]
        with open_session(BusConfig(mode=Mode.client, connect=[endpoint])) as bus:
            agents = _Agents(bus)
            agents.report("rmax0", mission, "flying", until=MissionState.FLYING, leaf_progress=0.5, chunks=1)
            agents.report("rmax0", mission, "done", chunks=3, points=100, leaf_progress=1.0)
            if ending == "done":
                agents.report("fw0", mission, "done", until=MissionState.DONE, chunks=2, points=50, leaf_progress=1.0)
            else:
                agents.report("fw0", mission, "failed", until=MissionState.FAILED, message="no heartbeat")
        out, err = submit.communicate(timeout=WAIT_S)
    finally:
        if submit.poll() is None:
            submit.kill()
            submit.communicate(timeout=WAIT_S)
    assert "scan-map-single" in out and "/fw0 " in out, out  # the plan tree, once planned
    assert "planned: planned over fw0, rmax0" in err and "flying: rmax0 started its leaf" in err, err
    assert "rmax0 done" in err and "100 points" in err, err  # rmax0's bar, at its end
    if ending == "done":
        assert submit.returncode == 0, err
        assert out.strip().splitlines()[-1] == f"mission {mission} done: flown by fw0, rmax0: 5 chunks, 150 points"
    else:
        assert submit.returncode == 1, err
        assert f"error: mission {mission} failed: agent fw0 failed: no heartbeat" in err, err
    with MissionStore(store_file) as store:
        assert store.mission(mission).state == MissionState(ending)
