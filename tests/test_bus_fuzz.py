"""Every queryable and every subscribed key of the running services, fuzzed (issue 12).

The services run as separate OS processes on loopback: `skyfuse serve all`
(the router, the operator with delegation, registration, maps) and a
`skyfuse agent`. Each key gets four bad payloads: a malformed one, an
unknown `kind`, a wrong `version`, and one a byte over the key's size limit.
A queryable must answer each with the service's own error reply (never a
timeout, never "the service failed") and log the refusal; a subscriber must
drop it with a log line on its process's stderr. After each, the process is
still running and a valid message on the same key works: a queryable's
answer, or a subscriber's effect on the bus (a chunk on clouds/… comes out
on registered/…, a flying agent's state makes its mission fly) or in its
log. No traceback may reach any stderr.

A key is one line of QUERIED or SUBSCRIBED: the key, a valid message, what
the valid answer or effect must show, and the key's size limit. The harness
does the rest. A key whose `serve` role or service code is not in this
checkout yet is skipped with the reason, and runs once it is there."""

from __future__ import annotations

import itertools
import json
import os
import re
import signal
import struct
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pytest
import zenoh
from test_delegation_bus import FLEET_FILE, GOAL, _call_for_proposals, _delegate_request

from mapping.cloud import PointCloud
from services.agent_host import ProfileMessage
from services.bus.chunks import ChunkMeta, decode_chunk, encode_chunk
from services.bus.codec import (
    JSON_ENCODING,
    MAX_CONTROL_BYTES,
    Encoded,
    Messages,
    decode_cloud,
    decode_raster,
    encode_message,
)
from services.bus.session import Bus, BusConfig, Mode, open_session
from services.delegation_host import BIDS, MAX_DELEGATION_BYTES, REPLIES
from services.operator import STATUSES, SUBMITTED, Abort, OperatorService, Status, Submit
from services.serve_cli import Role
from services.store import MissionState
from tests.bus_peers import free_endpoint

ROOT = Path(__file__).resolve().parents[1]
WAIT_S = 30.0  # generous on two shared cores; a hang still fails
AGENT = "rmax0"
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
FUZZES = ("malformed", "unknown kind", "wrong version", "oversized")
BIG_PROBE_BYTES = 64 << 20  # an oversized probe past this (a bulk key's 1 GiB) runs only with the slow tests
ZENOH_MAX_MESSAGE_BYTES = 1 << 30  # Zenoh's default largest message: a put of 1 GiB + 1 byte never arrives
MAX_CHUNK_BYTES = 4 << 20  # the registration's limit in this test (its config), so an oversized chunk is quick
# What the refusal must say for each fuzz: the codec's words for JSON and for bulk (cloud, grid) payloads.
REASONS = {
    "malformed": r"is not JSON|truncated",
    "unknown kind": r"unknown kind|got kind",
    "wrong version": r"version 999 is not supported",
    "oversized": r"over the limit",
}


# --- the running system ---------------------------------------------------------------------------


@dataclass
class Service:
    """A service process whose stdout and stderr go to files, so the test can read its log while it runs."""

    name: str
    process: subprocess.Popen
    stdout: Path
    stderr: Path

    def log(self) -> str:
        return self.stderr.read_text(errors="replace")

    def check_running(self) -> None:
        if self.process.poll() is not None:
            pytest.fail(f"{self.name} exited with {self.process.returncode}; stderr:\n{self.log()[-4000:]}")

    def wait_for(self, pattern: str, stream: str = "stderr", after: int = 0, timeout_s: float = WAIT_S) -> str:
        """The first line of the stream, from character `after` on, matching `pattern`; fails after the timeout."""
        path = self.stderr if stream == "stderr" else self.stdout
        deadline = time.monotonic() + timeout_s
        while True:
            for line in path.read_text(errors="replace")[after:].splitlines():
                if re.search(pattern, line):
                    return line
            self.check_running()
            if time.monotonic() > deadline:
                pytest.fail(f"{self.name} wrote no line matching {pattern!r}; stderr:\n{self.log()[-4000:]}")
            time.sleep(0.05)


@dataclass
class System:
    """The running services and a client session of their router."""

    endpoint: str
    bus: Bus
    services: dict[str, Service]
    seqs: Iterator[int] = field(default_factory=itertools.count)  # one chunk seq (or mission number) after another
    mapped: str | None = None  # a mission maps has a version of, for the map queries

    def submit(self) -> str:
        """A new mission of a small goal: an abort ends its mission, so each abort gets its own."""
        answers = self.bus.ask(*_submit(self), SUBMITTED.decode, WAIT_S)
        assert len(answers) == 1 and answers[0].value is not None, answers
        return answers[0].value.mission

    def planned(self) -> str:
        """A new mission, once the operator has planned it (over the agent, the only one on the bus)."""
        mission = self.submit()
        statuses: list[Any] = []
        subscriber = self.bus.subscribe_latest(
            self.bus.keys.status(mission), STATUSES.decode, lambda _, s: statuses.append(s)
        )
        try:
            deadline = time.monotonic() + 2 * WAIT_S  # behind the missions the other cases submitted
            while not any(
                status.state != MissionState.SUBMITTED and status.state != MissionState.DELEGATING
                for status in statuses
            ):
                assert time.monotonic() < deadline, f"mission {mission} was not planned: {statuses}"
                time.sleep(0.1)
        finally:
            subscriber.undeclare()
        assert statuses[-1].state == MissionState.PLANNED, statuses[-1]
        return mission


def _start(name: str, args: list[str], folder: Path) -> Service:
    stdout, stderr = folder / f"{name}.out", folder / f"{name}.err"
    with stdout.open("w") as out, stderr.open("w") as err:
        process = subprocess.Popen(
            [sys.executable, "-m", "services.cli", *args],
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=err,
            env=ENV,
            cwd=ROOT,
        )
    return Service(name, process, stdout, stderr)


@pytest.fixture(scope="module")
def system(tmp_path_factory):
    """`skyfuse serve all` and `skyfuse agent` as processes; at the end both must stop cleanly on SIGTERM."""
    folder = tmp_path_factory.mktemp("fuzz")
    endpoint = free_endpoint()
    registration = folder / "registration.json"
    registration.write_text(json.dumps({"max_chunk_bytes": MAX_CHUNK_BYTES}))
    maps = folder / "maps.json"
    maps.write_text(json.dumps({"max_chunk_bytes": MAX_CHUNK_BYTES}))
    services: dict[str, Service] = {}
    try:
        serve = services["serve"] = _start(
            "serve",
            [
                "serve",
                "all",
                "--store",
                str(folder / "m.db"),
                "--registration-config",
                str(registration),
                "--maps-config",
                str(maps),
                "-l",
                endpoint,
            ],
            folder,
        )
        serve.wait_for(r"^serving ", stream="stdout")
        agent = services["agent"] = _start(
            "agent", ["agent", "--fleet", str(FLEET_FILE), "--id", AGENT, "-m", "client", "-e", endpoint], folder
        )
        agent.wait_for(rf"^agent {AGENT} ready", stream="stdout")
        with open_session(BusConfig(mode=Mode.client, connect=[endpoint])) as bus:
            _wait_for_token(bus, bus.keys.alive(AGENT))
            yield System(endpoint, bus, services)
        for service in services.values():
            service.check_running()
            service.process.send_signal(signal.SIGTERM)
            service.process.wait(WAIT_S)
            assert service.process.returncode == 0, f"{service.name} exited with {service.process.returncode}"
            assert "Traceback" not in service.log(), f"{service.name}'s stderr:\n{service.log()[-4000:]}"
    finally:
        for service in services.values():
            if service.process.poll() is None:
                service.process.kill()
                service.process.wait(WAIT_S)


def _wait_for_token(bus: Bus, key: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while not list(bus.session.liveliness().get(key, timeout=WAIT_S)):
        assert time.monotonic() < deadline, f"no liveliness token on {key}"
        time.sleep(0.1)


# --- the fuzzed payloads --------------------------------------------------------------------------


def fuzzed(valid: Encoded | None, fuzz: str, limit: int) -> Encoded:
    """`valid` spoiled one way: cut short, another kind, version 999, or padded a byte past `limit`."""
    if valid is None or not valid.payload:  # a query that takes no payload: any of these is one too many
        encoding = JSON_ENCODING
        payload = b'{"kind": "profile", "version": 1}'
    else:
        encoding, payload = valid.encoding, valid.payload
    if fuzz == "malformed":
        return Encoded(payload[: len(payload) // 2], encoding)
    if fuzz == "oversized":
        return _padded(payload, encoding, limit + 1)
    changes = {"kind": "no-such-kind"} if fuzz == "unknown kind" else {"version": 999}
    return Encoded(_with_header(payload, encoding, changes), encoding)


def _with_header(payload: bytes, encoding: zenoh.Encoding, changes: dict[str, Any]) -> bytes:
    """`payload` with `changes` made to its JSON: the whole message, or a bulk payload's header (codec's layout)."""
    if str(encoding) == str(JSON_ENCODING):
        return json.dumps({**json.loads(payload), **changes}).encode()
    (length,) = struct.unpack_from("<I", payload, 4)
    header = json.dumps({**json.loads(payload[8 : 8 + length]), **changes}).encode()
    body = payload[_aligned(8 + length) :]
    return (
        b"SKYB" + struct.pack("<I", len(header)) + header + b"\0" * (_aligned(8 + len(header)) - 8 - len(header)) + body
    )


def _padded(payload: bytes, encoding: zenoh.Encoding, size: int) -> Encoded:
    """`payload` grown to `size` bytes: JSON with trailing spaces (still valid JSON), bulk with trailing zeros."""
    fill = b" " if str(encoding) == str(JSON_ENCODING) else b"\0"
    return Encoded(payload + fill * (size - len(payload)), encoding)


def _aligned(offset: int) -> int:
    return -(-offset // 8) * 8


# --- the keys -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Queried:
    """A queryable: the process answering it; `request` gives the key to ask and a valid request (None: no
    payload); `answer` decodes the valid answer and `check` says whether it is right.

    `limit`: the key's size limit in bytes. `role`: the `serve` role the key needs, where `serve all` runs it.
    """

    name: str
    service: str
    request: Callable[[System], tuple[str, Encoded | None]]
    answer: Callable
    check: Callable[[Any], bool]
    limit: int = MAX_CONTROL_BYTES
    role: str | None = None
    needs: Callable[[], str | None] = lambda: None  # why the key is not in this checkout yet, or None
    reasons: dict[str, str] = field(default_factory=lambda: REASONS)


class OnBus(NamedTuple):
    """A valid sample's effect: a sample on this key (a chunk on clouds/… comes out on registered/…)."""

    key: str


class InLog(NamedTuple):
    """A valid sample's effect where none shows on the bus: a line of the service's stderr matching this."""

    pattern: str


@dataclass(frozen=True)
class Subscribed:
    """A subscribed key: the process subscribing; `sample` gives the key to put on, a valid sample, and where
    its effect shows; on the bus, `effect` decodes it and `check` says whether it is right. `limit`, `role` and
    `reasons` as for Queried."""

    name: str
    service: str
    sample: Callable[[System], tuple[str, Encoded, OnBus | InLog]]
    effect: Callable | None = None
    check: Callable[[Any], bool] = bool
    limit: int = MAX_CONTROL_BYTES
    role: str | None = None
    needs: Callable[[], str | None] = lambda: None  # why the key is not in this checkout yet, or None
    reasons: dict[str, str] = field(default_factory=lambda: REASONS)


def _small_goal() -> dict:
    """The Motala goal on a 5 ha corner by the agent's start, which it can map alone, and fast to plan."""
    goal = json.loads(GOAL.read_text())
    corner = [[15.0, 58.53], [15.004, 58.53], [15.004, 58.532], [15.0, 58.532], [15.0, 58.53]]
    goal["params"].update(region={"type": "Polygon", "coordinates": [corner]}, no_fly=[])
    return goal


def _submit(system: System) -> tuple[str, Encoded]:
    return system.bus.keys.submit(), encode_message(Submit(goal=_small_goal()))


def _abort(system: System) -> tuple[str, Encoded]:
    return system.bus.keys.abort(system.submit()), encode_message(Abort(reason="fuzz"))


QUERIED = [
    Queried("missions/submit", "serve", _submit, SUBMITTED.decode, lambda submitted: submitted.mission),
    Queried("missions/<mid>/abort", "serve", _abort, STATUSES.decode, lambda status: status.state == "aborted"),
    Queried(
        "agents/<id>/profile",
        "agent",
        lambda s: (s.bus.keys.profile(AGENT), None),
        Messages(ProfileMessage).decode,
        lambda message: message.profile.id == AGENT,
        reasons=dict.fromkeys(FUZZES, "takes no payload"),
    ),
    Queried(
        "agents/<id>/delegation/bid",
        "agent",
        lambda s: (s.bus.keys.bid(AGENT), encode_message(_call_for_proposals())),
        BIDS.decode,
        lambda bid: bid.agent == AGENT and (bid.ok or bid.reasons),  # rmax0 alone cannot take Motala: it says why
    ),
    Queried(
        "agents/<id>/delegation/delegate",
        "agent",
        lambda s: (s.bus.keys.delegate(AGENT), encode_message(_delegate_request(AGENT), MAX_DELEGATION_BYTES)),
        REPLIES.decode,
        lambda reply: reply.agent == AGENT,
        limit=MAX_DELEGATION_BYTES,
    ),
]


def _chunk(mission: str, seq: int, side_m: float, points: int) -> tuple[PointCloud, ChunkMeta]:
    """A chunk of an RTK agent over a `side_m` square of gentle ground in UTM 33N."""
    rng = np.random.default_rng(seq)
    xy = rng.uniform(0, side_m, (points, 2))
    z = 95.0 + 0.5 * np.sin(xy[:, 0] / 7.0) + rng.normal(0.0, 0.05, points)
    xyz = np.column_stack([xy + [500_000.0, 6_487_700.0], z])
    return PointCloud(xyz, "EPSG:32633"), ChunkMeta(mission=mission, agent="rtk0", seq=seq, anchor=True)


def _cloud_chunk(system: System) -> tuple[str, Encoded, OnBus]:
    """A small RTK chunk, which registration passes on as it is, on registered/… with the same seq."""
    mission, seq = "fuzz", next(system.seqs)
    cloud, meta = _chunk(mission, seq, 50.0, 500)
    keys = system.bus.keys
    return keys.cloud(mission, "rtk0", seq), encode_chunk(cloud, meta), OnBus(keys.registered(mission, "rtk0", seq))


def _registered_chunk(system: System) -> tuple[str, Encoded, OnBus]:
    """A registered chunk of a mission of its own, which maps builds a first version of."""
    mission, seq = f"fuzz-map-{next(system.seqs)}", 0
    cloud, meta = _chunk(mission, seq, 40.0, 20_000)
    keys = system.bus.keys
    return keys.registered(mission, "rtk0", seq), encode_chunk(cloud, meta), OnBus(keys.map(mission, "cloud"))


def _aborted_status(system: System) -> tuple[str, Encoded, InLog]:
    """An aborted status of a mission of its own: maps logs that the mission's map stays as it is."""
    mission = f"fuzz-status-{next(system.seqs)}"
    status = Status(mission=mission, state=MissionState.ABORTED, message="fuzz")
    return system.bus.keys.status(mission), encode_message(status), InLog(rf"mission {mission} aborted: its map")


def _flying_state(system: System) -> tuple[str, Encoded, OnBus]:
    """The agent's state flying the leaf of a mission just planned over it: the operator says the mission flies."""
    from services.agent_state import AgentState, StatePosition

    mission = system.planned()
    state = AgentState(
        agent=AGENT,
        time=datetime.now(UTC),
        position=StatePosition(lon=15.001, lat=58.531),
        source="mavlink",
        mission=mission,
        leaf_state="flying",
        leaf_progress=0.1,
    )
    return system.bus.keys.state(AGENT), encode_message(state), OnBus(system.bus.keys.status(mission))


def _operator_follows_states() -> str | None:
    """Why the operator cannot follow agents' states in this checkout (flow step 4), or None when it can."""
    if not hasattr(OperatorService, "_on_agent_state"):
        return "the operator of this checkout does not follow agents/*/state yet"
    return None


def _map_query(layer: str) -> Callable[[System], tuple[str, Encoded]]:
    """A query for the latest version of a mission's map layer cropped to a box, once the mission has one."""

    def request(system: System) -> tuple[str, Encoded]:
        from services.map_versions import MapQuery  # the maps role's, where serve runs it

        if system.mapped is None:  # the first time: a registered chunk, then wait until its version answers
            key, chunk, _ = _registered_chunk(system)
            mission = system.bus.keys.parse(key).mission
            system.bus.put(key, chunk)
            deadline = time.monotonic() + WAIT_S
            while system.bus.ask(system.bus.keys.map(mission, "dem"), None, decode_raster, WAIT_S)[0].value is None:
                assert time.monotonic() < deadline, f"maps built no version of {mission}"
                time.sleep(0.5)
            system.mapped = mission
        box = MapQuery(bbox=(500_005.0, 6_487_705.0, 500_035.0, 6_487_735.0))
        return system.bus.keys.map(system.mapped, layer), encode_message(box)

    return request


# The keys the services subscribe to, one line each. Not here: the agent's missions/*/plan and
# missions/*/status (only with --mavlink, around a vehicle) and maps' missions/*/plan (no effect to see).
SUBSCRIBED = [
    Subscribed(
        "clouds/<mid>/<agent>/<seq>",
        "serve",
        _cloud_chunk,
        decode_chunk,
        lambda chunk: chunk.meta.agent == "rtk0" and len(chunk.cloud) == 500,
        limit=MAX_CHUNK_BYTES,
        role="registration",
    ),
    Subscribed(
        "registered/<mid>/<agent>/<seq>",
        "serve",
        _registered_chunk,
        decode_cloud,
        lambda version: version.meta["map_version"] >= 1 and version.meta["points"] > 0,
        limit=MAX_CHUNK_BYTES,
        role="maps",
    ),
    Subscribed("missions/<mid>/status", "serve", _aborted_status, role="maps"),
    Subscribed(
        "agents/<id>/state",
        "serve",
        _flying_state,
        STATUSES.decode,
        lambda status: status.state == MissionState.FLYING,
        needs=_operator_follows_states,
    ),
]
QUERIED += [
    Queried(
        f"maps/<mid>/{layer}",
        "serve",
        _map_query(layer),
        decoder,
        lambda version: version.meta["map_version"] >= 1,
        role="maps",
    )
    for layer, decoder in (("cloud", decode_cloud), ("dem", decode_raster))
]


def _cases(cases: list) -> list:
    """Each case with each fuzz. An oversized payload past BIG_PROBE_BYTES is a slow one; one past Zenoh's own
    largest message never reaches the service, so no log line can come: an expected failure, naming the fix."""
    params = []
    for case in cases:
        for fuzz in FUZZES:
            marks = []
            if fuzz == "oversized" and case.limit >= ZENOH_MAX_MESSAGE_BYTES:
                reason = (
                    f"a limit of {case.limit:,} bytes is past Zenoh's largest message, {ZENOH_MAX_MESSAGE_BYTES:,}: "
                    "Zenoh drops such a payload unseen, so the service needs a smaller limit of its own"
                )
                marks = [pytest.mark.slow, pytest.mark.xfail(strict=True, reason=reason)]
            elif fuzz == "oversized" and case.limit > BIG_PROBE_BYTES:
                marks = [pytest.mark.slow]
            params.append(pytest.param(case, fuzz, id=f"{case.name}: {fuzz}", marks=marks))
    return params


def _needs(case: Queried | Subscribed) -> None:
    if case.role is not None and case.role not in Role.__members__:
        pytest.skip(f"`skyfuse serve all` runs no {case.role} role in this checkout yet")
    if (missing := case.needs()) is not None:
        pytest.skip(missing)


# --- the harness ----------------------------------------------------------------------------------


@pytest.mark.parametrize(("case", "fuzz"), _cases(QUERIED))
def test_a_queryable_refuses_a_bad_payload_with_an_error_and_then_answers_a_valid_one(system, case, fuzz):
    _needs(case)
    service = system.services[case.service]
    key, valid = case.request(system)
    logged_from = len(service.log())
    answers = system.bus.ask(key, fuzzed(valid, fuzz, case.limit), case.answer, WAIT_S)
    assert len(answers) == 1, f"{fuzz} on {key}: {answers}"
    [refusal] = answers
    assert refusal.value is None and refusal.error, f"{fuzz} on {key} was taken: {refusal}"
    assert re.search(case.reasons[fuzz], refusal.error), f"{fuzz} on {key}: {refusal.error}"
    assert "the service failed" not in refusal.error, refusal.error
    service.wait_for(rf"refused a query on {re.escape(key)}: ", after=logged_from)
    service.check_running()

    key, valid = case.request(system)
    answers = system.bus.ask(key, valid, case.answer, WAIT_S)
    assert len(answers) == 1 and answers[0].value is not None, f"valid after {fuzz} on {key}: {answers}"
    assert case.check(answers[0].value), answers[0].value


@pytest.mark.parametrize(("case", "fuzz"), _cases(SUBSCRIBED))
def test_a_subscriber_drops_a_bad_payload_with_a_log_line_and_then_takes_a_valid_one(system, case, fuzz):
    _needs(case)
    service = system.services[case.service]
    key, valid, _ = case.sample(system)
    logged_from = len(service.log())
    system.bus.put(key, fuzzed(valid, fuzz, case.limit))
    line = service.wait_for(rf"dropped a payload on {re.escape(key)}: ", after=logged_from)
    assert re.search(case.reasons[fuzz], line), f"{fuzz} on {key}: {line}"
    service.check_running()

    key, valid, effect = case.sample(system)
    if isinstance(effect, InLog):
        logged_from = len(service.log())
        system.bus.put(key, valid)
        service.wait_for(effect.pattern, after=logged_from)
        return
    effects: list[Any] = []
    subscriber = system.bus.subscribe(effect.key, case.effect, lambda _, value: effects.append(value))
    try:
        time.sleep(0.5)  # the subscription reaches the router before the effect can
        system.bus.put(key, valid)
        deadline = time.monotonic() + WAIT_S
        while not effects:
            assert time.monotonic() < deadline, f"a valid sample on {key} after {fuzz} showed nothing on {effect.key}"
            service.check_running()
            time.sleep(0.05)
        assert case.check(effects[0]), effects[0]
    finally:
        subscriber.undeclare()
