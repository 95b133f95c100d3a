"""The demo's child processes: each `skyfuse` command in its own OS process and process group, logged to a file.

A deployment runs every service, vehicle and agent as its own process; so
does the demo, on loopback. `ProcessGroup` starts them, waits for each one's
"ready" line, notices one that died, and stops them all on every way out
(SIGTERM to each group, then SIGKILL), newest first, so agents leave the bus
before the router does.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path


class ProcessError(RuntimeError):
    """A child process that exited, or did not come up, with the tail of its log."""


def skyfuse_command(*args: str) -> list[str]:
    """`skyfuse ARGS…` run by this interpreter, so the demo needs no console script on PATH."""
    return [sys.executable, "-m", "services.cli", *args]


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A loopback port nobody holds now (TCP, or UDP with `socket.SOCK_DGRAM`)."""
    with socket.socket(socket.AF_INET, kind) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def log_tail(path: Path, lines: int = 15) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return "(no log)"


@dataclass
class Child:
    name: str
    process: subprocess.Popen
    log: Path


class ProcessGroup:
    """Children started with `start`, stopped together by `close` (a context manager)."""

    def __init__(self, log_dir: Path, env: dict[str, str] | None = None, stop_timeout_s: float = 10.0):
        self.log_dir = Path(log_dir)
        self.env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        self.stop_timeout_s = stop_timeout_s
        self.children: list[Child] = []

    def __enter__(self) -> ProcessGroup:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start(self, name: str, args: list[str]) -> Child:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        log = self.log_dir / f"{name}.log"
        with open(log, "wb") as out:
            process = subprocess.Popen(
                args, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=self.env,
                start_new_session=True,
            )  # fmt: skip
        child = Child(name, process, log)
        self.children.append(child)
        return child

    def wait_for(self, child: Child, text: str, timeout_s: float) -> None:
        """Wait until `text` is in the child's log; ProcessError if it exits or `timeout_s` passes first."""
        deadline = time.monotonic() + timeout_s
        while True:
            with contextlib.suppress(OSError):
                if text in child.log.read_text(errors="replace"):
                    return
            if child.process.poll() is not None:
                raise ProcessError(self.describe_exit(child))
            if time.monotonic() > deadline:
                raise ProcessError(
                    f"{child.name} did not say {text!r} within {timeout_s:g} s; its log {child.log} ends:\n"
                    f"{log_tail(child.log)}"
                )
            time.sleep(0.1)

    def check_alive(self, names: list[str] | None = None) -> None:
        """ProcessError naming the first child (of `names`, else any) that has exited."""
        for child in self.children:
            if (names is None or child.name in names) and child.process.poll() is not None:
                raise ProcessError(self.describe_exit(child))

    def describe_exit(self, child: Child) -> str:
        return f"{child.name} exited with {child.process.returncode}; its log {child.log} ends:\n{log_tail(child.log)}"

    def stop(self, child: Child) -> int | None:
        """Stop one child (as `close` does); its exit code."""
        self._signal([child], signal.SIGTERM)
        self._reap([child])
        return child.process.returncode

    def close(self) -> None:
        """SIGTERM every child's process group, newest first; SIGKILL those still up after `stop_timeout_s`."""
        running = [c for c in reversed(self.children) if c.process.poll() is None]
        self._signal(running, signal.SIGTERM)
        self._reap(running)

    def _signal(self, children: list[Child], signum: int) -> None:
        for child in children:
            if child.process.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(child.process.pid, signum)

    def _reap(self, children: list[Child]) -> None:
        deadline = time.monotonic() + self.stop_timeout_s
        for child in children:
            try:
                child.process.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                self._signal([child], signal.SIGKILL)
                child.process.wait()
