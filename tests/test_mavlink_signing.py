"""MAVLink 2 signing on the bridge's link: two pymavlink endpoints on loopback UDP.

The receiver is a `MavlinkLink` (signing through pymavlink's `setup_signing`). The
senders are plain pymavlink connections, one per behaviour, each with its own
component id so the receiver's log says who got through: unsigned, signed with a
wrong key, and signed with the right key.
"""

from __future__ import annotations

import hashlib
import os

os.environ["MAVLINK20"] = "1"

import pytest
from mavlink_peers import free_udp_port, wait_until
from pymavlink import mavutil

from agents.mavlink import MavlinkLink, SigningConfig

KEY = hashlib.sha256(b"skyfuse test key").digest()
WRONG_KEY = hashlib.sha256(b"not the key").digest()
N = 12
UNSIGNED, WRONG, RIGHT = 10, 11, 12  # component ids of the three senders


def _sender(port: int, component: int, key: bytes | None):
    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=component)
    if key is not None:
        conn.setup_signing(key, sign_outgoing=True)
    return conn


def _send_all(senders) -> None:
    for i in range(N):
        for conn in senders:
            conn.mav.system_time_send(0, i)


@pytest.fixture()
def senders_to():
    made = []

    def make(port: int):
        made.extend([_sender(port, UNSIGNED, None), _sender(port, WRONG, WRONG_KEY), _sender(port, RIGHT, KEY)])
        return made

    yield make
    for conn in made:
        conn.close()


def _receive(mode: str, senders_to) -> tuple[MavlinkLink, list[int]]:
    port = free_udp_port()
    link = MavlinkLink(
        f"udpin:127.0.0.1:{port}", target_system=1, signing=SigningConfig(mode=mode, key=KEY), heartbeat_hz=0
    )
    got: list[int] = []
    link.subscribe(lambda m: got.append(m.get_srcComponent()), types=["SYSTEM_TIME"])
    link.open()
    try:
        _send_all(senders_to(port))
        c = lambda: link.counters
        wait_until(lambda: c().received + c().rejected_unsigned + c().rejected_bad_signature >= 3 * N, 5.0)
    finally:
        link.close()
    return link, got


def test_required_signing_rejects_unsigned_and_wrong_key_and_counts_each(senders_to):
    link, got = _receive("required", senders_to)
    assert got.count(RIGHT) == N  # right key: all through
    assert UNSIGNED not in got and WRONG not in got
    counters = link.counters
    assert counters.rejected_unsigned == N
    assert counters.rejected_bad_signature == N
    assert counters.accepted_unsigned == 0


def test_optional_signing_accepts_unsigned_but_not_a_wrong_signature(senders_to):
    link, got = _receive("optional", senders_to)
    assert got.count(RIGHT) == N and got.count(UNSIGNED) == N
    assert WRONG not in got
    counters = link.counters
    assert counters.accepted_unsigned == N
    assert counters.rejected_unsigned == 0
    assert counters.rejected_bad_signature == N


@pytest.mark.parametrize("mode", ["optional", "required"])
def test_outgoing_messages_are_signed_with_the_key(mode):
    port = free_udp_port()
    listener = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1, source_component=1)
    listener.setup_signing(KEY, sign_outgoing=False, allow_unsigned_callback=lambda mav, msg_id: False)
    try:
        with MavlinkLink(
            f"udpout:127.0.0.1:{port}", target_system=1, signing=SigningConfig(mode=mode, key=KEY), heartbeat_hz=5
        ):
            hb = listener.recv_match(type="HEARTBEAT", blocking=True, timeout=5)
    finally:
        listener.close()
    assert hb is not None and hb.get_signed()  # verified with KEY by the listener, which refuses anything else


def test_off_mode_neither_signs_nor_checks(senders_to):
    link, got = _receive("off", senders_to)
    assert sorted(set(got)) == [UNSIGNED, WRONG, RIGHT]
    assert link.counters.rejected_unsigned == link.counters.rejected_bad_signature == 0


def test_signing_config_names_what_is_wrong():
    with pytest.raises(ValueError, match="needs a 32-byte key"):
        SigningConfig(mode="required")
    with pytest.raises(ValueError, match="must be 32 bytes"):
        SigningConfig(mode="optional", key=b"short")
    with pytest.raises(ValueError, match="64 hex digits"):
        SigningConfig(mode="optional", key="not hex")
    assert SigningConfig(mode="required", key=KEY.hex()).key == KEY
    assert SigningConfig.from_passphrase("required", "skyfuse test key").key == KEY
