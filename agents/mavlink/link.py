"""One MAVLink 2 link: connection strings, a reader thread, liveness, reconnection, signing, filtering.

A `MavlinkLink` owns one pymavlink connection and one reader thread. Every
message that passes the filters is handed to the subscribers and inboxes that
asked for its type; nothing else in the bridge touches the socket for reading.

- **Connection strings** (`parse_connection`): `udpin:HOST:PORT` (listen; pymavlink
  replies to every peer it has heard from), `udpout:HOST:PORT` (send to a listener),
  `tcp:HOST:PORT` (connect), `tcpin:HOST:PORT` (listen), and serial devices as
  `serial:/dev/ttyUSB0[:BAUD]`, `/dev/ttyUSB0[:BAUD]` or `/dev/ttyUSB0,BAUD`. A bad
  string raises `LinkError` naming what is wrong, before any socket is opened.
- **Liveness.** Any accepted message from the vehicle counts as alive (not only
  HEARTBEAT). After `link_timeout_s` of silence the link is *lost*: the
  `on_link_lost` callbacks run once, and, with `reconnect`, the connection is
  reopened every `reconnect_interval_s` until a message arrives (`on_link_regained`).
- **Filtering.** A `udpin:` link hears every system that sends to its port (a
  MAVProxy router, other vehicles), and pymavlink sends to all of them. So the link
  keeps only messages whose source is `target_system` (given, or locked onto the
  first vehicle HEARTBEAT: one whose autopilot is not MAV_AUTOPILOT_INVALID), and
  drops messages addressed (`target_system` field) to another system.
- **Signing** (MAVLink 2 message signing, via pymavlink's `setup_signing`): `off`,
  `optional` (sign outgoing, accept unsigned) or `required` (sign outgoing, reject
  unsigned). In both signing modes a message that carries a signature which does not
  verify (wrong key, or a replayed timestamp) is rejected. Rejections are counted
  separately: `rejected_unsigned` and `rejected_bad_signature`.
"""

from __future__ import annotations

import hashlib
import ipaddress
import logging
import os
import re
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, Literal

os.environ.setdefault("MAVLINK20", "1")  # MAVLink 2 framing (signing needs it); before pymavlink is imported

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator
from pymavlink import mavutil

log = logging.getLogger(__name__)

mavlink = mavutil.mavlink

#: Our own identity on the link: a ground station (MAV_COMP_ID_MISSIONPLANNER).
DEFAULT_SOURCE_SYSTEM = 245
DEFAULT_SOURCE_COMPONENT = mavlink.MAV_COMP_ID_MISSIONPLANNER


class LinkError(ValueError):
    """A connection string, signing key or link that cannot be used as asked."""


# ---------------------------------------------------------------------------
# Connection strings

_NET_SCHEMES = ("udpin", "udpout", "tcp", "tcpin")
_HOSTNAME = re.compile(
    r"^(?=.{1,253}$)([A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*$"
)
_EXAMPLE = "e.g. udpin:127.0.0.1:14550, udpout:127.0.0.1:14550, tcp:127.0.0.1:5760 or serial:/dev/ttyUSB0:57600"


@dataclass(frozen=True)
class Endpoint:
    """A parsed connection string."""

    scheme: Literal["udpin", "udpout", "tcp", "tcpin", "serial"]
    host: str | None = None
    port: int | None = None
    device: str | None = None
    baud: int = 57600

    @property
    def pymavlink_device(self) -> str:
        """The device string pymavlink's `mavlink_connection` expects."""
        return self.device if self.scheme == "serial" else f"{self.scheme}:{self.host}:{self.port}"

    def __str__(self) -> str:
        return f"serial:{self.device}:{self.baud}" if self.scheme == "serial" else self.pymavlink_device


def _port(text: str, connection: str) -> int:
    if not text:
        raise LinkError(f"connection string {connection!r} has no port ({_EXAMPLE})")
    if not text.isdigit():
        raise LinkError(f"connection string {connection!r}: port {text!r} is not an integer")
    port = int(text)
    if not 1 <= port <= 65535:
        raise LinkError(f"connection string {connection!r}: port {port} is outside 1–65535")
    return port


def _host(text: str, connection: str) -> str:
    if not text:
        raise LinkError(f"connection string {connection!r} has no host ({_EXAMPLE})")
    if re.fullmatch(r"[0-9.]+", text):
        try:
            ipaddress.IPv4Address(text)
        except ValueError:
            raise LinkError(f"connection string {connection!r}: {text!r} is not a valid IPv4 address") from None
    elif not _HOSTNAME.match(text):
        raise LinkError(f"connection string {connection!r}: {text!r} is not a valid host name or IPv4 address")
    return text


def _serial(device: str, baud_text: str | None, connection: str) -> Endpoint:
    if not device or device in ("/dev", "/dev/"):
        raise LinkError(f"connection string {connection!r} names no serial device ({_EXAMPLE})")
    if baud_text is None:
        return Endpoint("serial", device=device)
    if not baud_text.isdigit() or int(baud_text) <= 0:
        raise LinkError(f"connection string {connection!r}: baud rate {baud_text!r} is not a positive integer")
    return Endpoint("serial", device=device, baud=int(baud_text))


def parse_connection(connection: str) -> Endpoint:
    """Validate a connection string; `LinkError` names the problem (no socket is opened)."""
    if not isinstance(connection, str) or not connection.strip():
        raise LinkError(f"empty connection string ({_EXAMPLE})")
    text = connection.strip()
    serial = text[len("serial:") :] if text.startswith("serial:") else None
    if serial is None and (text.startswith("/dev/") or re.match(r"COM\d", text)):
        serial = text
    if serial is not None:
        parts = re.fullmatch(r"(?P<device>[^:,]*)(?:[:,](?P<baud>.*))?", serial)
        return _serial(parts["device"], parts["baud"], connection)
    scheme, sep, rest = text.partition(":")
    if not sep:
        raise LinkError(f"connection string {connection!r} has no scheme ({_EXAMPLE})")
    if scheme not in _NET_SCHEMES:
        raise LinkError(
            f"connection string {connection!r}: unknown scheme {scheme!r} "
            f"(expected one of {', '.join(_NET_SCHEMES)}, serial, or a /dev/ path)"
        )
    host, sep, port = rest.rpartition(":")
    if not sep:
        raise LinkError(f"connection string {connection!r} has no port ({_EXAMPLE})")
    return Endpoint(scheme, host=_host(host, connection), port=_port(port, connection))  # type: ignore[arg-type]


# ---------------------------------------------------------------------------
# Signing


class SigningConfig(BaseModel):
    """MAVLink 2 message signing for one link (the MAVLink signing specification)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    mode: Literal["off", "optional", "required"] = Field(
        "off",
        description="off: no signing; optional: sign outgoing, accept unsigned; required: sign outgoing, reject unsigned.",
    )
    key: bytes | None = Field(
        None, description="The 32-byte secret key (bytes or 64 hex digits). Required unless mode is off."
    )
    link_id: int | None = Field(
        None, ge=0, le=255, description="Link id in outgoing signatures (None: pymavlink picks)."
    )

    @field_validator("key", mode="before")
    @classmethod
    def _hex_key(cls, value: Any) -> Any:
        if isinstance(value, str):
            try:
                return bytes.fromhex(value)
            except ValueError:
                raise ValueError("a signing key given as text must be 64 hex digits") from None
        return value

    @model_validator(mode="after")
    def _key_fits_mode(self) -> SigningConfig:
        if self.mode != "off" and self.key is None:
            raise ValueError(f"signing mode {self.mode!r} needs a 32-byte key")
        if self.key is not None and len(self.key) != 32:
            raise ValueError(f"a signing key must be 32 bytes, got {len(self.key)}")
        return self

    @classmethod
    def from_passphrase(cls, mode: Literal["optional", "required"], passphrase: str) -> SigningConfig:
        """The key as SHA-256 of a passphrase (MAVProxy's `signing setup PASSPHRASE` convention)."""
        return cls(mode=mode, key=hashlib.sha256(passphrase.encode("utf-8")).digest())


@dataclass
class LinkCounters:
    """What the link has seen. Rejected and filtered messages do not count as received."""

    received: int = 0  # accepted messages from the target system
    accepted_unsigned: int = 0  # unsigned messages let through in "optional" mode
    rejected_unsigned: int = 0  # unsigned messages refused in "required" mode
    rejected_bad_signature: int = 0  # signed, but the signature does not verify (wrong key, replay)
    bad_data: int = 0  # framing/CRC errors
    other_system: int = 0  # from another system, or addressed to one
    links_lost: int = 0
    reconnects: int = 0

    def snapshot(self) -> LinkCounters:
        return LinkCounters(**vars(self))


# ---------------------------------------------------------------------------
# Subscriptions


class Inbox:
    """Messages of some types queued for one consumer; register it *before* sending the request it waits on."""

    def __init__(self, link: MavlinkLink, types: Iterable[str] | None, maxlen: int = 2048) -> None:
        self._link = link
        self.types = frozenset(types) if types is not None else None
        self._queue: deque = deque(maxlen=maxlen)
        self._cond = threading.Condition()

    def put(self, msg) -> None:
        """Queue a message (the link's reader thread: the inbox's one producer)."""
        with self._cond:
            self._queue.append(msg)
            self._cond.notify_all()

    def get(self, timeout_s: float, match: Callable[[Any], bool] | None = None):
        """The oldest queued message that satisfies `match` (removed), or None after `timeout_s`."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                for i, msg in enumerate(self._queue):
                    if match is None or match(msg):
                        del self._queue[i]
                        return msg
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self._cond.wait(remaining)

    def clear(self) -> None:
        with self._cond:
            self._queue.clear()

    def close(self) -> None:
        self._link._remove_inbox(self)

    def __enter__(self) -> Inbox:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ---------------------------------------------------------------------------
# The link


@dataclass
class _Subscriber:
    callback: Callable[[Any], None]
    types: frozenset[str] | None


@dataclass
class _State:
    last_message: float | None = None  # monotonic time of the last accepted message
    lost: bool = False
    last_reopen: float = 0.0
    seen_badsig: int = 0
    callbacks_lost: list = field(default_factory=list)
    callbacks_regained: list = field(default_factory=list)


class MavlinkLink:
    """A MAVLink 2 connection with its reader thread. Use as a context manager, or `open()` / `close()`.

    Callbacks (`subscribe`, `on_link_lost`, `on_link_regained`) run on the reader
    thread: keep them short and never block in them.
    """

    def __init__(
        self,
        connection: str,
        *,
        target_system: int | None = None,
        source_system: int = DEFAULT_SOURCE_SYSTEM,
        source_component: int = DEFAULT_SOURCE_COMPONENT,
        signing: SigningConfig | None = None,
        link_timeout_s: float = 3.0,
        reconnect: bool = True,
        reconnect_interval_s: float = 1.0,
        heartbeat_hz: float = 1.0,
    ) -> None:
        self.endpoint = parse_connection(connection)
        if target_system is not None and not 1 <= target_system <= 255:
            raise LinkError(f"target_system must be 1–255, got {target_system}")
        if not 1 <= source_system <= 255:
            raise LinkError(f"source_system must be 1–255, got {source_system}")
        if link_timeout_s <= 0:
            raise LinkError(f"link_timeout_s must be positive, got {link_timeout_s}")
        self.target_system = target_system
        self.source_system = source_system
        self.source_component = source_component
        self.signing = signing or SigningConfig()
        self.link_timeout_s = link_timeout_s
        self.reconnect = reconnect
        self.reconnect_interval_s = reconnect_interval_s
        self.heartbeat_hz = heartbeat_hz
        self._counters = LinkCounters()
        self._state = _State()
        self._subscribers: list[_Subscriber] = []
        self._inboxes: list[Inbox] = []
        self._lock = threading.RLock()  # guards the connection object, sends, subscriber lists
        self._conn = None
        self._stop = threading.Event()
        self._reader: threading.Thread | None = None
        self._heartbeat: threading.Thread | None = None

    # -- lifecycle ---------------------------------------------------------

    def open(self) -> MavlinkLink:
        if self._reader is not None:
            return self
        self._conn = self._connect()
        self._stop.clear()
        self._reader = threading.Thread(target=self._read_loop, name=f"mavlink-read {self.endpoint}", daemon=True)
        self._reader.start()
        if self.heartbeat_hz > 0:
            self._heartbeat = threading.Thread(target=self._heartbeat_loop, name="mavlink-heartbeat", daemon=True)
            self._heartbeat.start()
        return self

    def close(self) -> None:
        self._stop.set()
        for thread in (self._reader, self._heartbeat):
            if thread is not None and thread is not threading.current_thread():
                thread.join(timeout=2.0)
        self._reader = self._heartbeat = None
        with self._lock:
            if self._conn is not None:
                try:
                    self._conn.close()
                except OSError:
                    pass
                self._conn = None

    def __enter__(self) -> MavlinkLink:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    def _connect(self):
        ep = self.endpoint
        if ep.scheme == "serial" and not os.path.exists(ep.device):
            raise LinkError(f"serial device {ep.device!r} does not exist")
        try:
            kwargs: dict[str, Any] = {"source_system": self.source_system, "source_component": self.source_component}
            if ep.scheme == "serial":
                kwargs["baud"] = ep.baud
            if ep.scheme == "tcp":
                kwargs["retries"] = 0  # fail at once; the reconnect loop retries
            conn = mavutil.mavlink_connection(ep.pymavlink_device, **kwargs)
        except OSError as exc:
            raise LinkError(f"cannot open {ep}: {exc}") from None
        if self.signing.mode != "off":
            conn.setup_signing(
                self.signing.key,
                sign_outgoing=True,
                allow_unsigned_callback=self._allow_unsigned,
                link_id=self.signing.link_id,
            )
            self._state.seen_badsig = conn.mav.signing.badsig_count
        return conn

    # -- signing -----------------------------------------------------------

    def _allow_unsigned(self, mav, msg_id: int) -> bool:
        """pymavlink's veto for a message whose signature is missing *or* does not verify.

        pymavlink calls this in both cases; a failed verification has just bumped
        `badsig_count`, which tells the two apart so each is counted on its own.
        """
        bad = mav.signing.badsig_count != self._state.seen_badsig
        self._state.seen_badsig = mav.signing.badsig_count
        if bad:
            self._counters.rejected_bad_signature += 1
            return False
        if self.signing.mode == "optional":
            self._counters.accepted_unsigned += 1
            return True
        self._counters.rejected_unsigned += 1
        return False

    # -- reading -----------------------------------------------------------

    def _read_loop(self) -> None:
        while not self._stop.is_set():
            conn = self._conn
            msg = None
            if conn is not None:
                try:
                    msg = conn.recv_msg()
                except (OSError, ValueError) as exc:  # a closed socket or a device that went away
                    log.debug("read failed on %s: %s", self.endpoint, exc)
                    msg = None
                    self._stop.wait(0.05)
            if msg is None:
                self._check_liveness()
                if conn is not None:
                    try:
                        conn.select(0.02)
                    except (OSError, ValueError):
                        self._stop.wait(0.02)
                else:
                    self._stop.wait(0.05)
                continue
            self._dispatch(msg)

    def _accepts(self, msg) -> bool:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self._counters.bad_data += 1
            return False
        src = msg.get_srcSystem()
        if self.target_system is None and kind == "HEARTBEAT" and msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID:
            self.target_system = src  # lock onto the first vehicle heard
        if self.target_system is not None and src != self.target_system:
            self._counters.other_system += 1
            return False
        addressed = getattr(msg, "target_system", 0)
        if addressed not in (0, self.source_system):
            self._counters.other_system += 1
            return False
        return self.target_system is not None

    def _dispatch(self, msg) -> None:
        if not self._accepts(msg):
            return
        self._counters.received += 1
        now = time.monotonic()
        regained = self._state.lost
        self._state.last_message = now
        if regained:
            self._state.lost = False
            for cb in list(self._state.callbacks_regained):
                self._safe(cb)
        kind = msg.get_type()
        with self._lock:
            subscribers = list(self._subscribers)
            inboxes = list(self._inboxes)
        for sub in subscribers:
            if sub.types is None or kind in sub.types:
                self._safe(sub.callback, msg)
        for box in inboxes:
            if box.types is None or kind in box.types:
                box.put(msg)

    @staticmethod
    def _safe(callback, *args) -> None:
        try:
            callback(*args)
        except Exception:  # a subscriber's bug must not kill the reader thread
            log.exception("MAVLink subscriber %r failed", callback)

    def _check_liveness(self) -> None:
        now = time.monotonic()
        last = self._state.last_message
        if last is None or self._state.lost or now - last <= self.link_timeout_s:
            if self._state.lost and self.reconnect and now - self._state.last_reopen >= self.reconnect_interval_s:
                self._reopen()
            return
        self._state.lost = True
        self._state.last_reopen = now
        self._counters.links_lost += 1
        log.warning("MAVLink link %s lost: nothing for %.1f s", self.endpoint, now - last)
        for cb in list(self._state.callbacks_lost):
            self._safe(cb)

    def _reopen(self) -> None:
        self._state.last_reopen = time.monotonic()
        with self._lock:
            old, self._conn = self._conn, None
            if old is not None:
                try:
                    old.close()
                except OSError:
                    pass
            try:
                self._conn = self._connect()
                self._counters.reconnects += 1
            except LinkError as exc:
                log.debug("reconnect to %s failed: %s", self.endpoint, exc)

    def _heartbeat_loop(self) -> None:
        period = 1.0 / self.heartbeat_hz
        while not self._stop.wait(period):
            try:
                self.send(
                    lambda mav: mav.heartbeat_send(
                        mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE
                    )
                )
            except (OSError, LinkError):
                pass

    # -- public ------------------------------------------------------------

    def send(self, build: Callable[[Any], None]) -> None:
        """Send through the pymavlink `mav` object under the link's lock: `link.send(lambda mav: mav.x_send(...))`."""
        with self._lock:
            if self._conn is None:
                raise LinkError(f"link {self.endpoint} is not open")
            try:
                build(self._conn.mav)
            except OSError as exc:  # e.g. udpout before the peer listens: ICMP refused
                log.debug("send on %s failed: %s", self.endpoint, exc)

    def subscribe(self, callback: Callable[[Any], None], types: Iterable[str] | None = None) -> Callable[[], None]:
        """Call `callback(msg)` on the reader thread for each accepted message of `types`; returns an unsubscribe."""
        sub = _Subscriber(callback, frozenset(types) if types is not None else None)
        with self._lock:
            self._subscribers.append(sub)

        def unsubscribe() -> None:
            with self._lock:
                if sub in self._subscribers:
                    self._subscribers.remove(sub)

        return unsubscribe

    def inbox(self, types: Iterable[str] | None = None) -> Inbox:
        box = Inbox(self, types)
        with self._lock:
            self._inboxes.append(box)
        return box

    def _remove_inbox(self, box: Inbox) -> None:
        with self._lock:
            if box in self._inboxes:
                self._inboxes.remove(box)

    def wait_for(self, types: Iterable[str], timeout_s: float, match: Callable[[Any], bool] | None = None):
        """The next accepted message of `types` (that satisfies `match`) within `timeout_s`, else None."""
        with self.inbox(types) as box:
            return box.get(timeout_s, match)

    def on_link_lost(self, callback: Callable[[], None]) -> None:
        self._state.callbacks_lost.append(callback)

    def on_link_regained(self, callback: Callable[[], None]) -> None:
        self._state.callbacks_regained.append(callback)

    @property
    def alive(self) -> bool:
        """True if a message arrived within `link_timeout_s`."""
        last = self._state.last_message
        return last is not None and time.monotonic() - last <= self.link_timeout_s

    @property
    def counters(self) -> LinkCounters:
        return self._counters.snapshot()
