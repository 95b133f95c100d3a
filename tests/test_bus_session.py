"""Sessions on loopback: a router in this process, clients in other OS processes, real Zenoh in between.

Every wait has a timeout, so a hang fails its test instead of the suite.
"""

import json
import logging
import os
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path
from typing import Literal

import numpy as np
import pytest
import typer
import zenoh
from pydantic import BaseModel, ValidationError
from typer.testing import CliRunner

from mapping.cloud import PointCloud
from services.bus.codec import CLOUD_ENCODING, JSON_ENCODING, Encoded, Messages, decode_cloud, encode_message
from services.bus.flags import ConnectFlag, ListenFlag, ModeFlag, ZenohConfigFlag, bus_config
from services.bus.session import Bus, BusConfig, BusError, Mode, open_session, zenoh_config
from services.common import ConfigError
from tests.bus_peers import expect_line, free_endpoint, router_session

ROOT = Path(__file__).resolve().parents[1]
WAIT_S = 15.0  # generous on two shared cores; a hang still fails


class Version(BaseModel):
    kind: Literal["version"] = "version"
    version: int = 1
    number: int


VERSIONS = Messages(Version, max_bytes=4096)

# The other process: a client of the router, doing what argv[1] says. It imports the same modules as a service.
PEER = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from mapping.cloud import PointCloud
    from services.bus.codec import CLOUD_ENCODING, JSON_ENCODING, encode_cloud, encode_message
    from services.bus.session import BusConfig, open_session, wait_for_subscribers
    from tests.test_bus_session import VERSIONS, Version, million_point_cloud

    action, endpoint = sys.argv[1], sys.argv[2]
    say = lambda word: print(word, flush=True)
    with open_session(BusConfig(mode="client", connect=[endpoint])) as bus:
        if action == "cloud":
            publisher = bus.publisher(bus.keys.cloud("m1", "uav1", 0), CLOUD_ENCODING, big=True)
            assert wait_for_subscribers(publisher, 10), "no subscriber"
            encoded = encode_cloud(million_point_cloud())
            publisher.put(encoded.payload)
            say("sent")
        elif action == "token":
            bus.token(bus.keys.alive("uav1"))
            say("ready")
            time.sleep(60)
        elif action == "latest":
            publisher = bus.latest_publisher(bus.keys.map("m1", "dem"), JSON_ENCODING)
            for number in (1, 2, 3):
                publisher.put(encode_message(Version(number=number)).payload)
            bus.session.put("skyfuse/test/sync", b"")  # behind the versions on the link: once it is in, so are they
            say("published")
            sys.stdin.readline()
            publisher.put(encode_message(Version(number=4)).payload)
            say("published")
            sys.stdin.readline()
        elif action == "garbage":
            publisher = bus.publisher(bus.keys.status("m1"), JSON_ENCODING)
            assert wait_for_subscribers(publisher, 10), "no subscriber"
            for payload in (
                b"{not json",
                b'{"kind": "nonsense", "version": 1}',
                b'{"kind": "version", "version": 9, "number": 1}',
                b'{"kind": "version", "version": 1, "number": 1, "pad": "' + b"x" * 5000 + b'"}',
            ):
                publisher.put(payload)
            publisher.put(encode_message(Version(number=1)).payload, encoding=CLOUD_ENCODING)  # the wrong form
            publisher.put(encode_message(Version(number=7)).payload)
            say("sent")
        elif action == "bidder":  # answers calls for proposals, then shows itself alive (after the queryable)
            agent = sys.argv[3]
            bus.answer(bus.keys.bid(agent), VERSIONS.decode, lambda key, v: encode_message(Version(number=v.number + len(agent))))
            bus.token(bus.keys.alive(agent))
            say("ready")
            sys.stdin.readline()
        elif action == "everything":
            bus.token(bus.keys.alive("uav1"))
            bus.subscribe(bus.keys.clouds(), lambda p, e: p, lambda k, v: None)
            bus.subscribe_latest(bus.keys.maps("m1"), lambda p, e: p, lambda k, v: None)
            bus.watch_alive(bus.keys.every_agent("alive"), lambda k, a: None)
            bus.answer(bus.keys.profile("uav1"), lambda p, e: None, lambda k, v: None)
            bus.latest_publisher(bus.keys.plan("m1"), JSON_ENCODING).put(b"{}")
            say("declared")
    say("closed")
    """
)


def million_point_cloud() -> PointCloud:
    """The cloud the peer sends; rebuilt here from the same seed to compare."""
    rng = np.random.default_rng(12)
    n = 1_000_000
    xyz = rng.normal(size=(n, 3)) * 200 + [512_000.0, 5_123_000.0, 100.0]
    return PointCloud(xyz, "EPSG:32633", attributes={"intensity": rng.random(n), "sensor": np.full(n, 1)})


@pytest.fixture
def router():
    """A router session in this process, on its own loopback port."""
    with router_session() as bus:
        yield bus


@pytest.fixture
def peer():
    """Starts the peer process; kills whatever is left at the end."""
    started: list[subprocess.Popen] = []

    def start(action: str, endpoint: str, *args: str) -> subprocess.Popen:
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        process = subprocess.Popen(
            [sys.executable, "-c", PEER, action, endpoint, *args],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
            cwd=ROOT,
        )
        started.append(process)
        return process

    yield start
    for process in started:
        if process.poll() is None:
            process.kill()
        process.communicate(timeout=WAIT_S)


def _expect(process: subprocess.Popen, word: str) -> None:
    expect_line(process, word, WAIT_S, "the peer")


def _exits_promptly(process: subprocess.Popen, within_s: float = WAIT_S) -> float:
    start = time.monotonic()
    try:
        _, err = process.communicate(timeout=within_s)
    except subprocess.TimeoutExpired:
        process.kill()
        pytest.fail(f"the peer did not exit within {within_s} s")
    assert process.returncode == 0, err
    return time.monotonic() - start


class Inbox:
    """What a handler received, with a wait that times out."""

    def __init__(self) -> None:
        self.items: list = []
        self._changed = threading.Condition()

    def __call__(self, *item) -> None:
        with self._changed:
            self.items.append(item)
            self._changed.notify_all()

    def wait_for(self, count: int, timeout_s: float = WAIT_S) -> list:
        with self._changed:
            assert self._changed.wait_for(lambda: len(self.items) >= count, timeout_s), f"got {self.items!r}"
            return list(self.items)


# Options and config


def test_flags_become_the_zenoh_config_and_turn_multicast_scouting_off():
    config = zenoh_config(BusConfig(mode=Mode.client, connect=["tcp/127.0.0.1:7447"], listen=["tcp/127.0.0.1:0"]))
    assert json.loads(config.get_json("mode")) == "client"
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(config.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False


def test_without_flags_zenoh_keeps_its_defaults():
    config = zenoh_config(BusConfig())
    assert json.loads(config.get_json("scouting/multicast/enabled")) is None  # unset: Zenoh's default applies
    assert json.loads(config.get_json("mode")) is None


def test_the_flags_override_the_zenoh_config_file(tmp_path):
    path = tmp_path / "zenoh.json5"
    path.write_text('{ mode: "router", transport: { link: { tx: { lease: 2000 } } } }')  # JSON5: bare keys
    from_file = zenoh_config(BusConfig(zenoh_config=path))
    assert json.loads(from_file.get_json("mode")) == "router"
    overridden = zenoh_config(BusConfig(zenoh_config=path, mode=Mode.peer))
    assert json.loads(overridden.get_json("mode")) == "peer"
    assert json.loads(overridden.get_json("transport/link/tx/lease")) == 2000


def test_a_missing_or_broken_zenoh_config_file_is_named(tmp_path):
    with pytest.raises(ConfigError, match="--zenoh-config .*nope.json5: no such file"):
        zenoh_config(BusConfig(zenoh_config=tmp_path / "nope.json5"))
    broken = tmp_path / "broken.json5"
    broken.write_text("{ mode: ")
    with pytest.raises(ConfigError, match="--zenoh-config .*broken.json5"):
        zenoh_config(BusConfig(zenoh_config=broken))


@pytest.mark.parametrize("endpoint", ["127.0.0.1:7447", "tcp/", "", "tcp/1.2.3.4:1 x"])
def test_an_endpoint_is_protocol_slash_address(endpoint):
    with pytest.raises(ValidationError, match="expected PROTOCOL/ADDRESS"):
        BusConfig(connect=[endpoint])
    with pytest.raises(ConfigError, match=r"--listen \(listen.0\): .* expected PROTOCOL/ADDRESS"):
        bus_config(listen=[endpoint])


def test_a_prefix_is_checked_like_the_key_space():
    with pytest.raises(ValidationError, match="prefix"):
        BusConfig(prefix="sky*")


def test_every_command_gets_the_same_flags():
    app = typer.Typer()
    seen: list[BusConfig] = []

    @app.command()
    def serve(
        mode: ModeFlag = None, connect: ConnectFlag = None, listen: ListenFlag = None, zconf: ZenohConfigFlag = None
    ) -> None:
        seen.append(bus_config(mode, connect, listen, zconf))

    runner = CliRunner()
    result = runner.invoke(app, ["-m", "router", "-l", "tcp/0.0.0.0:7447", "-e", "tcp/a:1", "-e", "tcp/b:2"])
    assert result.exit_code == 0, result.output
    assert seen[-1] == BusConfig(mode=Mode.router, listen=["tcp/0.0.0.0:7447"], connect=["tcp/a:1", "tcp/b:2"])
    result = runner.invoke(app, ["--mode", "client", "--zenoh-config", "z.json5"])
    assert seen[-1] == BusConfig(mode=Mode.client, zenoh_config=Path("z.json5"))
    assert runner.invoke(app, ["-m", "broker"]).exit_code == 2  # not a mode: typer refuses it
    assert runner.invoke(app, []).exit_code == 0 and seen[-1] == BusConfig()


def test_a_session_that_cannot_open_is_a_bus_error_naming_where():
    endpoint = free_endpoint()
    with open_session(BusConfig(mode=Mode.router, listen=[endpoint])):
        with pytest.raises(BusError, match=f"cannot open a Zenoh session .*listen {endpoint}"):
            with open_session(BusConfig(mode=Mode.router, listen=[endpoint])):
                pass  # the port is taken


# One process


def test_close_undeclares_everything_and_the_bus_refuses_new_declarations(router):
    client_config = BusConfig(mode=Mode.client, connect=[router.endpoint])
    alive = Inbox()
    router.watch_alive(router.keys.every_agent("alive"), alive)
    with open_session(client_config) as bus:
        bus.token(bus.keys.alive("uav7"))
        assert alive.wait_for(1)[0] == ("skyfuse/agents/uav7/alive", True)
    assert alive.wait_for(2)[1] == ("skyfuse/agents/uav7/alive", False)  # the close undeclared the token
    bus.close()  # again: nothing to do
    with pytest.raises(BusError, match="closed"):
        bus.token(bus.keys.alive("uav8"))


def test_the_session_closes_when_its_block_raises(router):
    alive = Inbox()
    router.watch_alive(router.keys.every_service_alive(), alive)
    with pytest.raises(RuntimeError, match="boom"):
        with open_session(BusConfig(mode=Mode.client, connect=[router.endpoint])) as bus:
            bus.token(bus.keys.service_alive("maps"))
            alive.wait_for(1)
            raise RuntimeError("boom")
    assert bus.session.is_closed()
    assert alive.wait_for(2) == [("skyfuse/services/maps/alive", True), ("skyfuse/services/maps/alive", False)]


def test_a_failing_handler_is_logged_and_the_next_sample_still_arrives(router, caplog):
    inbox = Inbox()

    def handler(key, message):
        inbox(key, message)
        if message.number == 1:
            raise RuntimeError("boom")

    key = router.keys.status("m1")
    router.subscribe(key, VERSIONS.decode, handler)
    with open_session(BusConfig(mode=Mode.client, connect=[router.endpoint])) as bus:
        publisher = bus.publisher(key, JSON_ENCODING)
        from services.bus.session import wait_for_subscribers

        assert wait_for_subscribers(publisher, WAIT_S)
        with caplog.at_level(logging.WARNING, logger="services.bus"):
            bus.put(key, encode_message(Version(number=1)))
            bus.put(key, encode_message(Version(number=2)))
            assert [m.number for _, m in inbox.wait_for(2)] == [1, 2]
    assert any("the handler for skyfuse/missions/m1/status failed" in r.message for r in caplog.records)


def test_big_payloads_and_latest_publishers_block_instead_of_dropping(router):
    from services.bus.codec import Encoded
    from services.bus.session import _congestion

    assert _congestion(Encoded(b"x" * 100, JSON_ENCODING)) == zenoh.CongestionControl.DROP
    assert _congestion(Encoded(b"x" * 70_000, CLOUD_ENCODING)) == zenoh.CongestionControl.BLOCK
    assert router.publisher("skyfuse/x", CLOUD_ENCODING, big=True).congestion_control == zenoh.CongestionControl.BLOCK
    assert router.publisher("skyfuse/y", JSON_ENCODING).congestion_control == zenoh.CongestionControl.DROP
    latest = router.latest_publisher("skyfuse/z", JSON_ENCODING)
    assert latest.congestion_control == zenoh.CongestionControl.BLOCK


# Across processes


def test_a_million_point_cloud_crosses_the_router_from_another_process(router, peer):
    inbox = Inbox()
    router.subscribe(router.keys.clouds(), decode_cloud, inbox)
    process = peer("cloud", router.endpoint)
    _expect(process, "sent")
    [(key, received)] = inbox.wait_for(1)
    assert router.keys.parse_cloud(key) == router.keys.parse_cloud("skyfuse/clouds/m1/uav1/0")
    sent = million_point_cloud()
    assert np.array_equal(received.data.xyz, sent.xyz) and received.data.crs == sent.crs
    assert np.array_equal(received.data.attributes["intensity"], sent.attributes["intensity"])
    _expect(process, "closed")
    assert _exits_promptly(process) < 5


def test_a_late_subscriber_gets_the_latest_version_at_once_then_the_next(router, peer):
    synced = Inbox()
    router.subscribe("skyfuse/test/sync", lambda payload, encoding: payload, synced)
    process = peer("latest", router.endpoint)
    _expect(process, "published")
    synced.wait_for(1)  # versions 1, 2, 3 have passed the router, before anyone subscribed to them
    inbox = Inbox()
    start = time.monotonic()
    router.subscribe_latest(router.keys.maps("m1"), VERSIONS.decode, inbox)
    [(key, first)] = inbox.wait_for(1)
    assert time.monotonic() - start < 2.0
    assert key == "skyfuse/maps/m1/dem" and first.number == 3
    process.stdin.write("more\n")
    process.stdin.flush()
    _expect(process, "published")
    assert [m.number for _, m in inbox.wait_for(2)] == [3, 4]
    process.stdin.write("done\n")
    process.stdin.flush()
    _expect(process, "closed")
    _exits_promptly(process)


def test_a_killed_token_holder_is_seen_gone(router, peer):
    alive = Inbox()
    router.watch_alive(router.keys.every_agent("alive"), alive)
    process = peer("token", router.endpoint)
    _expect(process, "ready")
    assert alive.wait_for(1) == [("skyfuse/agents/uav1/alive", True)]
    process.kill()
    killed = time.monotonic()
    assert alive.wait_for(2)[1] == ("skyfuse/agents/uav1/alive", False)
    assert time.monotonic() - killed < 5.0  # SIGKILL closes the socket: no wait for the lease


def test_malformed_payloads_are_dropped_with_a_log_line_and_the_next_valid_one_arrives(router, peer, caplog):
    inbox = Inbox()
    with caplog.at_level(logging.WARNING, logger="services.bus"):
        router.subscribe(router.keys.status("m1"), VERSIONS.decode, inbox)
        process = peer("garbage", router.endpoint)
        _expect(process, "sent")
        [(key, message)] = inbox.wait_for(1)
        assert message.number == 7
    dropped = [r.message for r in caplog.records if r.message.startswith("dropped a payload on skyfuse/missions/m1")]
    reasons = ["not JSON", "unknown kind 'nonsense'", "version 9 is not supported", "over the limit", "encoding"]
    assert len(dropped) == len(reasons), dropped
    for line, reason in zip(dropped, reasons):
        assert reason in line
    _exits_promptly(process)


def test_a_process_with_everything_declared_exits_promptly(router, peer):
    process = peer("everything", router.endpoint)
    _expect(process, "declared")
    _expect(process, "closed")
    assert _exits_promptly(process) < 5


def test_bus_needs_no_open_session_to_be_built_but_closes_the_one_it_is_given():
    session = zenoh.open(zenoh_config(BusConfig(mode=Mode.peer, listen=[free_endpoint()])))
    bus = Bus(session)
    bus.close()
    assert session.is_closed()


# Queries


def _raw(payload: bytes) -> Encoded:
    return Encoded(payload, JSON_ENCODING)


@pytest.mark.parametrize(
    ("request_", "reason"),
    [
        (_raw(b"{not json"), "not JSON"),
        (None, "not JSON"),  # a query with no payload, where one is needed
        (_raw(b'{"kind": "nonsense", "version": 1}'), "unknown kind 'nonsense'; this key accepts 'version'"),
        (_raw(b'{"kind": "version", "version": 9, "number": 1}'), "version 9 is not supported"),
        (_raw(b'{"kind": "version", "version": 1, "number": "x"}'), "version: number: Input should be a valid integer"),
        (_raw(b" " * 5000), "over the limit of 4,096"),
        (Encoded(encode_message(Version(number=1)).payload, CLOUD_ENCODING), "encoding"),
        (_raw(encode_message(Version(number=13)).payload), "the service failed (RuntimeError)"),
        (_raw(encode_message(Version(number=14)).payload), "not JSON"),  # the reply is garbage: the asker says so
    ],
)
def test_a_bad_query_gets_an_error_reply_naming_it_and_the_next_one_works(router, request_, reason, caplog):
    def respond(key, request):
        if request.number == 13:
            raise RuntimeError("unlucky")
        if request.number == 14:
            return Encoded(b"{", JSON_ENCODING)
        return encode_message(Version(number=request.number * 10))

    router.answer(router.keys.bid("uav1"), VERSIONS.decode, respond)
    with open_session(BusConfig(mode=Mode.client, connect=[router.endpoint])) as bus:
        with caplog.at_level(logging.WARNING, logger="services.bus"):
            [refused] = bus.ask(bus.keys.bid("uav1"), request_, VERSIONS.decode, timeout_s=WAIT_S)
        assert refused.value is None and reason in refused.error
        [answered] = bus.ask(bus.keys.bid("uav1"), encode_message(Version(number=2)), VERSIONS.decode, WAIT_S)
        assert answered == ("skyfuse/agents/uav1/delegation/bid", Version(number=20), None)
    assert any("skyfuse/agents/uav1/delegation/bid" in r.getMessage() for r in caplog.records)  # logged, with its key


def test_a_wildcard_queryable_replies_on_the_key_asked(router):
    router.answer(router.keys.every_mission("abort"), VERSIONS.decode, lambda key, v: encode_message(v))
    with open_session(BusConfig(mode=Mode.client, connect=[router.endpoint])) as bus:
        [answer] = bus.ask(bus.keys.abort("m7"), encode_message(Version(number=1)), VERSIONS.decode, WAIT_S)
        assert answer.key == "skyfuse/missions/m7/abort" and answer.value == Version(number=1)
        [refused] = bus.ask("skyfuse/missions/*/abort", encode_message(Version(number=1)), VERSIONS.decode, WAIT_S)
        assert "for a concrete key" in refused.error


def test_an_auction_is_one_ask_that_collects_every_agents_bid(router, peer):
    alive = Inbox()
    router.watch_alive(router.keys.every_agent("alive"), alive)
    bidders = [peer("bidder", router.endpoint, agent) for agent in ("uav1", "uav22")]
    for process in bidders:
        _expect(process, "ready")
    alive.wait_for(2)  # each token was declared after its queryable, so both queryables are known
    answers = router.ask(
        router.keys.every_agent("delegation/bid"), encode_message(Version(number=100)), VERSIONS.decode, WAIT_S
    )
    assert sorted((a.key, a.value.number) for a in answers) == [
        ("skyfuse/agents/uav1/delegation/bid", 104),
        ("skyfuse/agents/uav22/delegation/bid", 105),
    ]
    for process in bidders:
        process.stdin.write("done\n")
        process.stdin.flush()
        _expect(process, "closed")
        _exits_promptly(process)
