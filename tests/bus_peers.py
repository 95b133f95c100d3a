"""What the bus tests share: a free loopback endpoint, and a router session in the test process."""

from __future__ import annotations

import socket
from collections.abc import Iterator
from contextlib import contextmanager

from services.bus.session import Bus, BusConfig, Mode, open_session


def free_endpoint() -> str:
    """A TCP endpoint on loopback that nothing listens on yet."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{probe.getsockname()[1]}"


@contextmanager
def router_session() -> Iterator[Bus]:
    """A router session on its own loopback port; `bus.endpoint` is where clients connect."""
    endpoint = free_endpoint()
    with open_session(BusConfig(mode=Mode.router, listen=[endpoint])) as bus:
        bus.endpoint = endpoint
        yield bus
