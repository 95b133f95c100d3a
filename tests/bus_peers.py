"""What the bus tests share: a free loopback endpoint, and a router session in the test process."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from services.bus.session import Bus, BusConfig, Mode, open_session

ROOT = Path(__file__).resolve().parents[1]
CLI_ENV = {**os.environ, "PYTHONPATH": str(ROOT)}  # the checkout's code, whatever the venv's install points at


def run_cli(*args: str, timeout: float) -> subprocess.CompletedProcess:
    """`skyfuse ARGS…` (as `python -m services.cli`) run to its end from the checkout's root, output captured."""
    return subprocess.run(
        [sys.executable, "-m", "services.cli", *args], capture_output=True, text=True, env=CLI_ENV, cwd=ROOT,
        timeout=timeout,
    )  # fmt: skip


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
