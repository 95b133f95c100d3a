"""A session on the bus: its options, the zenoh.Config they make, and all declared on it undeclared at close.

A Python process that still holds live subscribers when the interpreter
exits can hang in Zenoh's threads (DESIGN.md, Sessions; PEERS.md: undeclare
an advanced subscriber before closing). So every declaration goes through
`Bus`, which remembers it, and `open_session` undeclares all of them in
reverse order and closes the session however the block ends.
"""

from __future__ import annotations

import json
import logging
import re
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any, Generic, NamedTuple, TypeVar

import zenoh
import zenoh.ext
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, field_validator

from services.bus.codec import (
    CLOUD_ENCODING,
    ERROR_REPLIES,
    GRID_ENCODING,
    Encoded,
    ErrorReply,
    Payload,
    PayloadError,
    encode_message,
)
from services.bus.keys import DEFAULT_PREFIX, KeyNameError, Keys, check_prefix
from services.bus.mode import Mode
from services.common import ConfigError

log = logging.getLogger("services.bus")

T = TypeVar("T")
E = TypeVar("E")
K = TypeVar("K")
Decoder = Callable[[Payload, "zenoh.Encoding | None"], T]  # codec.Messages(...).decode, codec.decode_cloud, ...
Handler = Callable[[str, T], None]  # (the sample's key, the decoded value)
Responder = Callable[[str, T], "Encoded | None"]  # (the query's key, its decoded payload) -> the reply, or none

# Zenoh fragments a payload this big; losing one fragment loses it all, so the sender waits instead of dropping.
BIG_PAYLOAD_BYTES = 64 * 1024
_ENDPOINT = re.compile(r"[a-z][a-z0-9-]*/\S+")


class BusError(RuntimeError):
    """A session that cannot be opened (a refused login, a port in use, a TLS file missing), or is closed."""


def _endpoint(endpoint: str) -> str:
    if not _ENDPOINT.fullmatch(endpoint):
        raise ValueError(f"{endpoint!r} is not an endpoint; expected PROTOCOL/ADDRESS, e.g. tcp/127.0.0.1:7447")
    return endpoint


Endpoint = Annotated[str, AfterValidator(_endpoint)]


class BusConfig(BaseModel):
    """How a process joins the bus; the defaults are Zenoh's own (a peer that scouts its network)."""

    model_config = ConfigDict(extra="forbid")

    mode: Mode | None = Field(None, description="peer, client or router; None: the zenoh config file's, else peer")
    connect: list[Endpoint] = Field([], description="endpoints to connect to, e.g. tcp/10.0.0.1:7447")
    listen: list[Endpoint] = Field([], description="endpoints to listen on, e.g. tcp/0.0.0.0:7447")
    zenoh_config: Path | None = Field(None, description="a Zenoh JSON5 config file: user/password, TLS, access control")
    prefix: str = Field(DEFAULT_PREFIX, description="the key space's prefix, e.g. skyfuse or site-3/skyfuse")

    @field_validator("prefix")
    @classmethod
    def _prefix(cls, prefix: str) -> str:
        return check_prefix(prefix)


def zenoh_config(bus: BusConfig) -> zenoh.Config:
    """The zenoh.Config of `bus`: its file, then the mode and endpoints given, which override the file's.

    Given endpoints turn multicast scouting off: the process was told where
    its peers are, and scouting would also join it to any other skyfuse
    session on the network (PEERS.md: off in tests).
    """
    path = bus.zenoh_config
    if path is None:
        config = zenoh.Config()
    else:
        if not path.is_file():
            raise ConfigError(f"--zenoh-config {path}: no such file")
        try:
            config = zenoh.Config.from_file(str(path))
        except zenoh.ZError as exc:
            raise ConfigError(f"--zenoh-config {path}: {exc}") from None
    settings: list[tuple[str, str, Any]] = []
    if bus.mode is not None:
        settings.append(("--mode", "mode", bus.mode.value))
    if bus.connect:
        settings.append(("--connect", "connect/endpoints", bus.connect))
    if bus.listen:
        settings.append(("--listen", "listen/endpoints", bus.listen))
    if bus.connect or bus.listen:
        settings.append(("--connect/--listen", "scouting/multicast/enabled", False))
    for flag, key, value in settings:
        try:
            config.insert_json5(key, json.dumps(value))
        except zenoh.ZError as exc:
            raise ConfigError(f"{flag} {value!r}: {exc}") from None
    return config


@contextmanager
def open_session(config: BusConfig) -> Iterator[Bus]:
    """An open `Bus`; at the end of the block everything declared on it is undeclared and the session closed."""
    zconf = zenoh_config(config)
    try:
        session = zenoh.open(zconf)
    except zenoh.ZError as exc:
        raise BusError(f"cannot open a Zenoh session ({_where(config)}): {exc}") from None
    bus = Bus(session, Keys(config.prefix))
    try:
        yield bus
    finally:
        bus.close()


class Bus:
    """An open session and what was declared on it; `close` undeclares it all, newest first, then closes."""

    def __init__(self, session: zenoh.Session, keys: Keys | None = None) -> None:
        self.session = session
        self.keys = keys or Keys()
        self._declared: list[Any] = []
        self._lock = threading.Lock()
        self._closed = False

    # presence

    def token(self, key: str) -> zenoh.LivelinessToken:
        """A liveliness token on `key` (e.g. `keys.alive(id)`): it vanishes when this process dies or closes."""
        return self._declare(self.session.liveliness().declare_token, key)

    def watch_alive(self, key: str, on_change: Callable[[str, bool], None]) -> zenoh.Subscriber:
        """Calls `on_change(key, alive)` for the tokens under `key`: those alive now, then each appearance or loss."""

        def changed(sample: zenoh.Sample) -> None:
            _call(on_change, str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

        return self._declare(self.session.liveliness().declare_subscriber, key, changed, history=True)

    # publishing

    def put(self, key: str, encoded: Encoded) -> None:
        """One sample; bulk data or a big one blocks when the network is congested instead of being dropped."""
        self.session.put(key, encoded.payload, encoding=encoded.encoding, congestion_control=_congestion(encoded))

    def publisher(self, key: str, encoding: zenoh.Encoding, big: bool = False) -> zenoh.Publisher:
        """A publisher for many samples on one key; `big` ones (clouds) block instead of being dropped."""
        congestion = zenoh.CongestionControl.BLOCK if big else zenoh.CongestionControl.DROP
        return self._declare(self.session.declare_publisher, key, encoding=encoding, congestion_control=congestion)

    def latest_publisher(self, key: str, encoding: zenoh.Encoding) -> zenoh.ext.AdvancedPublisher:
        """A publisher that keeps its last sample, so a subscriber that joins late gets it at once (maps, plans).

        It blocks under congestion: a map version or a plan must arrive whole.
        It announces itself, so subscribers already there query it too. It
        numbers its samples: without numbers the cache needs timestamps, which
        Zenoh gives only to routers unless `timestamping` is configured.
        """
        return self._declare(
            zenoh.ext.declare_advanced_publisher,
            self.session,
            key,
            encoding=encoding,
            congestion_control=zenoh.CongestionControl.BLOCK,
            cache=zenoh.ext.CacheConfig(max_samples=1),
            publisher_detection=True,
            sample_miss_detection=zenoh.ext.MissDetectionConfig(),
        )

    # subscribing

    def subscribe(self, key: str, decode: Decoder[T], on_message: Handler[T]) -> zenoh.Subscriber:
        """Calls `on_message(key, value)` for each sample under `key` that decodes; the rest are logged and dropped."""
        return self._declare(self.session.declare_subscriber, key, _delivery(decode, on_message))

    def subscribe_latest(self, key: str, decode: Decoder[T], on_message: Handler[T]) -> zenoh.ext.AdvancedSubscriber:
        """As `subscribe`, first delivering the latest sample each `latest_publisher` on `key` keeps.

        A sample still in flight when it subscribes may come as well, before
        or after the cached one: number versions so they only increase, and
        skip one that is not newer than the last.
        """
        return self._declare(
            zenoh.ext.declare_advanced_subscriber,
            self.session,
            key,
            _delivery(decode, on_message),
            history=zenoh.ext.HistoryConfig(detect_late_publishers=True, max_samples=1),
        )

    # queries

    def answer(self, key: str, decode: Decoder[T], respond: Responder[T]) -> zenoh.Queryable:
        """A queryable on `key` replying what `respond(key, request)` returns (nothing for None).

        A request that does not decode, or a PayloadError from `respond`, gets
        an ErrorReply naming the problem; any other failure is logged and
        answered as one, so the asker learns at once instead of timing out.
        """

        def on_query(query: zenoh.Query) -> None:
            # Leaving the block finalises the query, which ends the asker's wait; a reference kept anywhere
            # (a traceback in a kept log record) would otherwise hold it open until the asker's timeout.
            with query:
                _respond(query)

        def _respond(query: zenoh.Query) -> None:
            asked = str(query.key_expr)
            reply_key = asked if "*" in key else key  # a reply goes on a concrete key; `*` is in every wildcard
            try:
                if "*" in reply_key:
                    raise PayloadError(f"ask {key} for a concrete key, not {asked}")
                payload = query.payload if query.payload is not None else b""
                reply = respond(asked, decode(payload, query.encoding))
            except PayloadError as exc:
                log.warning("refused a query on %s: %s", asked, str(exc))
                _refuse(query, str(exc))
                return
            except Exception as exc:
                log.exception("the responder for %s failed", asked)
                _refuse(query, f"{key}: the service failed ({type(exc).__name__})")
                return
            if reply is not None:
                query.reply(reply_key, reply.payload, encoding=reply.encoding)

        return self._declare(self.session.declare_queryable, key, on_query)

    def ask(self, key: str, request: Encoded | None, decode: Decoder[T], timeout_s: float = 5.0) -> list[Answer[T]]:
        """Every queryable's answer on `key` (a wildcard asks them all: an auction) within `timeout_s`.

        A reply that does not decode is an Answer with the error, logged, not
        an exception: one bad bidder must not spoil an auction.
        """
        options: dict[str, Any] = {}
        if request is not None:
            options.update(payload=request.payload, encoding=request.encoding)
        replies = self.session.get(
            key,
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=timeout_s,
            **options,
        )
        answers: list[Answer[T]] = []
        for reply in replies:
            sample = reply.ok
            if sample is None:
                answers.append(Answer(None, None, _error_text(reply.err)))
                continue
            try:
                answers.append(Answer(str(sample.key_expr), decode(sample.payload, sample.encoding), None))
            except PayloadError as exc:
                log.warning("dropped a reply on %s: %s", sample.key_expr, str(exc))
                answers.append(Answer(str(sample.key_expr), None, str(exc)))
        return answers

    # lifetime

    def close(self) -> None:
        """Undeclare everything declared here, newest first, then close the session; calling it again does nothing."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            declared, self._declared = self._declared, []
        for entity in reversed(declared):
            try:
                entity.undeclare()
            except zenoh.ZError as exc:  # already gone with its session: nothing left to release
                log.debug("undeclaring %r: %s", entity, exc)
        self.session.close()

    def _declare(self, declare: Callable[..., E], *args: Any, **kwargs: Any) -> E:
        # Under the lock, so that a close on another thread cannot miss what is being declared.
        with self._lock:
            if self._closed:
                raise BusError("the session is closed")
            entity = declare(*args, **kwargs)
            self._declared.append(entity)
        return entity


def asked_key(keys: Keys, key: str, kind: type[K] | tuple[type, ...], what: str) -> K:
    """The parsed key a query or sample came on, if it is a `kind` key; a PayloadError for the asker otherwise."""
    try:
        return keys.parse_as(key, kind, what)
    except KeyNameError as exc:
        raise PayloadError(str(exc)) from None


class Answer(NamedTuple, Generic[T]):
    """One reply to `Bus.ask`: the replier's key and its decoded value, or the error it sent or caused."""

    key: str | None
    value: T | None
    error: str | None


def undeclare_all(entities: list[Any]) -> None:
    """Undeclare what a service declared, newest first, so it stops receiving before its session closes.

    One already gone with its session is skipped: there is nothing left to release.
    """
    for entity in reversed(entities):
        try:
            entity.undeclare()
        except Exception as exc:
            log.debug("undeclaring %r: %s", entity, exc)


def wait_for_subscribers(publisher: zenoh.Publisher, timeout_s: float = 5.0) -> bool:
    """Whether a subscriber matched `publisher` within `timeout_s`: a first sample put before would reach no one."""
    deadline = time.monotonic() + timeout_s
    while not publisher.matching_status:
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.01)
    return True


def _delivery(decode: Decoder[T], on_message: Handler[T]) -> Callable[[zenoh.Sample], None]:
    def deliver(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if sample.kind != zenoh.SampleKind.PUT:
            return  # a DELETE carries no value to decode
        try:
            value = decode(sample.payload, sample.encoding)
        except PayloadError as exc:
            log.warning("dropped a payload on %s: %s", key, str(exc))  # a string: a kept record holds no frames
            return
        _call(on_message, key, value)

    return deliver


def _call(handler: Callable[..., None], *args: Any) -> None:
    # Zenoh's thread would print and lose the exception; the service logs it and keeps receiving.
    try:
        handler(*args)
    except Exception:
        log.exception("the handler for %s failed", args[0])


def _refuse(query: zenoh.Query, message: str) -> None:
    reply = encode_message(ErrorReply(message=message[:4000]))
    query.reply_err(reply.payload, encoding=reply.encoding)


def _error_text(error: zenoh.ReplyError | None) -> str:
    if error is None:
        return "an empty error reply"
    try:
        return ERROR_REPLIES.decode(error.payload, error.encoding).message
    except PayloadError as exc:  # not one of ours: Zenoh's own (a timeout, an unknown key) or a foreign service's
        text = error.payload.to_bytes()[:200].decode("utf-8", "replace")
        return f"{text} ({exc})" if text else str(exc)


def _congestion(encoded: Encoded) -> zenoh.CongestionControl:
    # Bulk data (a cloud chunk, a grid) blocks whatever its size: a dropped chunk is a hole in the map.
    bulk = encoded.encoding in (CLOUD_ENCODING, GRID_ENCODING)
    big = bulk or len(encoded.payload) >= BIG_PAYLOAD_BYTES
    return zenoh.CongestionControl.BLOCK if big else zenoh.CongestionControl.DROP


def _where(config: BusConfig) -> str:
    parts = [f"mode {config.mode.value}" if config.mode else "mode from the config file, else peer"]
    if config.connect:
        parts.append("connect " + ", ".join(config.connect))
    if config.listen:
        parts.append("listen " + ", ".join(config.listen))
    if config.zenoh_config:
        parts.append(f"config {config.zenoh_config}")
    return "; ".join(parts)
