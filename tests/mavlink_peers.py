"""Helpers for the MAVLink tests: free loopback ports, and peer processes in their own process group.

Every peer is started with `start_new_session=True` (a process group of its own),
and stopped with SIGTERM to the group, then SIGKILL if it lingers, so a test never
leaves a MAVProxy or SITL behind, even when it fails.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")

VENV_BIN = Path(sys.executable).parent


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that nothing holds right now (bind to port 0, read it, release it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that nothing holds right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_udp_ports(n: int) -> list[int]:
    """`n` distinct free UDP ports (held together while choosing, so they differ)."""
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def executable(name: str) -> str | None:
    """A console script of this venv (e.g. mavproxy.py, skyfuse), else one on PATH, else None."""
    local = VENV_BIN / name
    if local.exists():
        return str(local)
    return shutil.which(name)


def stop_group(proc: subprocess.Popen, timeout_s: float = 5.0) -> None:
    """SIGTERM the process group of `proc`, wait, then SIGKILL it."""
    if proc.poll() is not None:
        return
    try:
        os.killpg(proc.pid, signal.SIGTERM)
    except ProcessLookupError:
        return
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=timeout_s)


@contextlib.contextmanager
def peer_process(
    args: list[str], log_path: Path, *, cwd: Path | None = None, env: dict | None = None
) -> Iterator[subprocess.Popen]:
    """Run `args` in its own process group, output to `log_path`; always stopped on exit."""
    log_path.parent.mkdir(parents=True, exist_ok=True)
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(
            args,
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            cwd=cwd,
            env={**os.environ, **(env or {})},
            start_new_session=True,
        )
        try:
            yield proc
        finally:
            stop_group(proc)


def wait_until(condition: Callable[[], bool], timeout_s: float, step_s: float = 0.05) -> bool:
    """Poll `condition` until it holds (True) or `timeout_s` passes (False)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(step_s)
    return condition()


def log_tail(path: Path, n: int = 40) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return "(no log)"


def skyfuse() -> str:
    """The installed `skyfuse` console script; the test is skipped when this venv lacks it."""
    import pytest

    exe = executable("skyfuse")
    if exe is None:
        pytest.skip("the skyfuse console script is not installed in this venv")
    return exe


def sitl_command(port: int, home: str, *options: str, speedup: float = 10) -> list[str]:
    """`skyfuse sitl` at `home` ("LAT,LON,ALT", latitude first, as --home takes it), sending to
    udpout:127.0.0.1:`port` at `speedup`, plus `options`."""
    return [skyfuse(), "sitl", "--mavlink", f"udpout:127.0.0.1:{port}", "--speedup", f"{speedup:g}", "--home", home,
            *options]  # fmt: skip
