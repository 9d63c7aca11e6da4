"""Helpers of the live-pipeline tests and benchmarks: free ports, bodycap processes, zenoh sessions.

Everything runs for real: ``bodycap serve`` and ``bodycap node sim`` as separate processes on a
free loopback port, and test sessions that connect to them (multicast scouting off).
"""

from __future__ import annotations

import json
import os
import shlex
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import zenoh

from server.protocol.zenoh_config import build_config

REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def bodycap_command(*args: str) -> list[str]:
    """``bodycap ARGS`` through this interpreter (BODYCAP_CLI may name another launcher)."""
    base = shlex.split(os.environ["BODYCAP_CLI"]) if os.environ.get("BODYCAP_CLI") else [sys.executable, "-m", "server.cli"]
    return [*base, *args]


def spawn(*args: str, log: Path | None = None, cwd: Path | None = None) -> subprocess.Popen:
    """``bodycap ARGS`` as a child process (output to ``log``), run in ``cwd`` (default: the repo)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    if log is None:
        return subprocess.Popen(bodycap_command(*args), cwd=cwd or REPO, env=env, stdout=subprocess.DEVNULL,
                                stderr=subprocess.STDOUT)
    with open(log, "wb") as out:  # the child keeps its own descriptor
        return subprocess.Popen(bodycap_command(*args), cwd=cwd or REPO, env=env, stdout=out,
                                stderr=subprocess.STDOUT)


def stop(proc: subprocess.Popen, sig: int = signal.SIGTERM, timeout: float = 10.0) -> int:
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


def client_session(endpoint: str) -> zenoh.Session:
    return zenoh.open(build_config("client", connect=[endpoint]))


class FrameCollector:
    """Subscribes to ``bodycap/<suit>/pose`` and keeps (arrival time, parsed frame)."""

    def __init__(self, session: zenoh.Session, suit: str):
        self.frames: list[tuple[float, dict]] = []
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(f"bodycap/{suit}/pose", self._on)

    def _on(self, sample) -> None:
        t = time.time()
        doc = json.loads(sample.payload.to_bytes())
        with self._lock:
            self.frames.append((t, doc))

    def since(self, t0: float) -> list[tuple[float, dict]]:
        with self._lock:
            return [f for f in self.frames if f[0] >= t0]

    def latest(self) -> dict | None:
        with self._lock:
            return self.frames[-1][1] if self.frames else None

    def wait_for(self, predicate, timeout: float) -> tuple[float, dict] | None:
        """First frame (arriving from now on) satisfying ``predicate``, or None after ``timeout``."""
        t0 = time.time()
        seen = 0
        while time.time() - t0 < timeout:
            with self._lock:
                new = self.frames[seen:]
                seen = len(self.frames)
            for t, doc in new:
                if t >= t0 and predicate(doc):
                    return t, doc
            time.sleep(0.01)
        return None

    def close(self) -> None:
        self._sub.undeclare()


def query_status(session: zenoh.Session, key: str, timeout: float = 3.0) -> list[tuple[str, object]]:
    """``[(key, parsed JSON)]`` of ok replies and ``[("error", text)]`` of error replies."""
    out = []
    for reply in session.get(key, timeout=timeout):
        if reply.ok is not None:
            out.append((str(reply.ok.key_expr), json.loads(reply.ok.payload.to_bytes())))
        else:
            out.append(("error", reply.err.payload.to_string()))
    return out


def wait_until(predicate, timeout: float, interval: float = 0.05):
    """The first truthy ``predicate()`` within ``timeout`` s (polled every ``interval``), else its last value."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    return predicate()
