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
from tests.bus_peers import free_endpoint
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
    return subprocess.run(
        [sys.executable, "-m", "services.cli", *args],
        capture_output=True,
        text=True,
        env=ENV,
        cwd=ROOT,
        timeout=2 * WAIT_S,
    )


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
    done = _skyfuse("submit", str(GOAL), "--wait", "--timeout", str(WAIT_S), "-e", endpoint)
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


def test_a_restarted_operator_delegates_what_was_submitted_and_fails_what_was_cut_off(tmp_path):
    from services.inputs import read_tst
    from services.operator import OperatorService

    goal = read_tst(GOAL)
    with MissionStore(tmp_path / "missions.db") as store:
        waiting = store.add_mission(goal).id
        cut_off = store.add_mission(goal).id
        store.advance(cut_off, MissionState.DELEGATING, "delegating")
        with open_session(BusConfig(mode=Mode.router, listen=[free_endpoint()])) as bus, OperatorService(bus, store):
            deadline = time.monotonic() + WAIT_S
            while store.mission(waiting).state in (MissionState.SUBMITTED, MissionState.DELEGATING):
                assert time.monotonic() < deadline, "the submitted mission was not delegated"
                time.sleep(0.05)
        assert store.mission(cut_off).state == MissionState.FAILED
        assert "stopped while delegating" in store.mission(cut_off).reason
        # no agent is on this bus, so the delegation it resumed fails, with the delegator's reason
        assert store.mission(waiting).state == MissionState.FAILED
        assert "no agent can scan map-motala" in store.mission(waiting).reason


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
