"""Shared parts of the reliability tests: the size switch, a live server process, its memory.

``FULL`` is true under ``BODYCAP_RELIABILITY=full`` (``make reliability``): the tests then use
their full sizes.  :class:`LiveServer` runs ``bodycap serve`` (real process, real zenoh on a free
loopback port) with a test session connected to it; :func:`rss_mb` reads a process's resident
memory from ``/proc/<pid>/statm``.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from pipeline_helpers import FrameCollector, client_session, free_port, query_status, spawn, stop
from server.schemas import SuitStatus

FULL = os.environ.get("BODYCAP_RELIABILITY", "").lower() == "full"
PAGE = os.sysconf("SC_PAGE_SIZE")


def rss_mb(pid: int) -> float:
    """Resident memory of process ``pid`` in MB (``/proc/<pid>/statm``, second field × page size)."""
    with open(f"/proc/{pid}/statm") as f:
        return int(f.read().split()[1]) * PAGE / 1e6


def report(name: str, **figures) -> None:
    """Print what a test reached (shown with ``pytest -s``, and in the captured output on failure)."""
    print(f"[reliability] {name}: " + ", ".join(f"{k}={v}" for k, v in figures.items()), flush=True)


class LiveServer:
    """``bodycap serve`` on a free loopback port (no HTTP, no recording) and a client session."""

    def __init__(self, tmp: Path, *args: str):
        self.tmp = tmp
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.proc = spawn("serve", "--zenoh-listen", self.endpoint, "--http", "off", "--no-record", *args,
                          log=tmp / "server.log")
        self.nodes = []
        self.session = client_session(self.endpoint)

    def node(self, name: str, *args: str):
        proc = spawn("node", "sim", "--zenoh-connect", self.endpoint, *args,
                     log=self.tmp / f"node-{name}-{time.time():.0f}.log")
        self.nodes.append(proc)
        return proc

    def frames(self, suit: str) -> FrameCollector:
        return FrameCollector(self.session, suit)

    def status(self, suit: str) -> SuitStatus | None:
        replies = query_status(self.session, f"bodycap/{suit}/status")
        return SuitStatus.model_validate(replies[0][1]) if replies and replies[0][0] != "error" else None

    def rss_mb(self) -> float:
        return rss_mb(self.proc.pid)

    def log(self) -> str:
        return "\n".join(p.read_text(errors="replace")[-3000:] for p in sorted(self.tmp.glob("*.log")))

    def close(self) -> None:
        for proc in self.nodes:
            stop(proc)
        self.session.close()
        stop(self.proc)


def frame_figures(frames: list[tuple[float, dict]], rate_hz: float) -> dict:
    """Of frames ``[(arrival, doc)]`` of one suit: the seq range, frames received, missing seqs, and
    the frames expected from the span of their own times at ``rate_hz``."""
    seqs = np.array([doc["seq"] for _, doc in frames])
    times = np.array([doc["time"] for _, doc in frames])
    made = int(seqs.max() - seqs.min() + 1)
    expected = int(round((times.max() - times.min()) * rate_hz)) + 1
    return {"made": made, "received": len(set(seqs.tolist())), "missing": made - len(set(seqs.tolist())),
            "expected": expected}
