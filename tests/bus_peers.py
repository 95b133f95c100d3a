"""What the bus tests share: a free loopback endpoint, and a router session in the test process."""

from __future__ import annotations

import socket
import subprocess
import threading
from collections.abc import Iterator
from contextlib import contextmanager

import pytest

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


def expect_line(process: subprocess.Popen, word: str, timeout_s: float, who: str = "the process") -> None:
    """Read the process's next line, which must be `word`, within `timeout_s`; else kill it and fail with its stderr."""
    line: list[str] = []
    reader = threading.Thread(target=lambda: line.append(process.stdout.readline()), daemon=True)
    reader.start()
    reader.join(timeout_s)
    if not line or line[0].strip() != word:
        process.kill()
        _, err = process.communicate(timeout=timeout_s)
        pytest.fail(f"{who} said {line!r}, expected {word!r}; stderr:\n{err}")
