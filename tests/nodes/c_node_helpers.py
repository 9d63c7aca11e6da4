"""Helpers of the C node tests: a bodycap server, a zenoh router and C node processes on loopback."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

from pipeline_helpers import FrameCollector, client_session, free_port, query_status, spawn, stop, wait_until

FULL_BODY = ["pelvis", "torso", "head", "upper_arm_l", "upper_arm_r", "forearm_l", "forearm_r", "hand_l",
             "hand_r", "thigh_l", "thigh_r", "shank_l", "shank_r", "foot_l", "foot_r"]
LIVE = {"ok", "uncalibrated"}

ROUTER = """
import signal, sys, zenoh
c = zenoh.Config()
c.insert_json5("mode", '"router"')
c.insert_json5("listen/endpoints", '["%s"]')
c.insert_json5("scouting/multicast/enabled", "false")
s = zenoh.open(c)
print("ready", flush=True)
signal.sigwait({signal.SIGTERM, signal.SIGINT})
s.close()
"""


def start_c_node(c_node: Path, log: Path, *args: str) -> subprocess.Popen:
    return subprocess.Popen([str(c_node), *args], stdout=open(log, "wb"), stderr=subprocess.STDOUT)


def start_router(endpoint: str) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", ROUTER % endpoint], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "ready"
    return proc


def start_server(tmp: Path, suit: str, endpoint: str | None = None, via_router: str | None = None,
                 name: str = "server") -> subprocess.Popen:
    """``bodycap serve`` owning ``suit``: listening on ``endpoint`` (peer), or a peer connected
    to the router at ``via_router``."""
    args = ["serve", "--http", "off", "--no-record", "--suits", suit]
    if via_router:  # it still listens (on a free port nobody uses)
        args += ["--zenoh-connect", via_router, "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}"]
    else:
        args += ["--zenoh-listen", endpoint]
    return spawn(*args, log=tmp / f"{name}.log")


def segment_statuses(doc: dict) -> dict[str, str]:
    return {name: seg["status"] for name, seg in doc["segments"].items()}


def all_live(segments):
    return lambda doc: set(segments) <= set(doc["segments"]) and \
        all(doc["segments"][s]["status"] in LIVE for s in segments)


def suit_status(session, suit: str) -> dict | None:
    replies = query_status(session, f"bodycap/{suit}/status")
    return replies[0][1] if replies and replies[0][0] != "error" else None


def counters(log: Path) -> dict[str, int]:
    """The ``counters k=v ...`` line a C node prints at exit."""
    for line in reversed(log.read_text(errors="replace").splitlines()):
        if line.startswith("counters "):
            return {k: int(v) for k, v in (f.split("=") for f in line.split()[1:])}
    return {}


__all__ = ["FULL_BODY", "LIVE", "FrameCollector", "client_session", "free_port", "spawn", "stop", "wait_until",
           "start_c_node", "start_router", "start_server", "segment_statuses", "all_live", "suit_status",
           "counters", "os", "time"]


class Proxy:
    """A TCP proxy on a free loopback port to ``upstream`` (host, port) whose link can be cut
    (every connection closed, the port closed) and restored on the same port."""

    def __init__(self, upstream_port: int):
        import socket
        import threading

        self._socket, self._threading = socket, threading
        self.upstream = ("127.0.0.1", upstream_port)
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self._conns: list = []
        self._lock = threading.Lock()
        self._listener = None
        self.restore()

    def restore(self) -> None:
        s = self._socket.socket()
        s.setsockopt(self._socket.SOL_SOCKET, self._socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", self.port))
        s.listen(16)
        self._listener = s
        self._threading.Thread(target=self._accept, args=(s,), daemon=True).start()

    def cut(self) -> None:
        with self._lock:
            listener, self._listener = self._listener, None
            conns, self._conns = self._conns, []
        for c in [s for s in (listener, *conns) if s is not None]:
            try:
                c.shutdown(self._socket.SHUT_RDWR)
            except OSError:
                pass
            c.close()

    close = cut

    def _accept(self, listener) -> None:
        while True:
            try:
                down, _ = listener.accept()
            except OSError:
                return
            try:
                up = self._socket.create_connection(self.upstream, timeout=5)
            except OSError:
                down.close()
                continue
            with self._lock:
                self._conns += [down, up]
            for a, b in ((down, up), (up, down)):
                self._threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    @staticmethod
    def _pump(src, dst) -> None:
        try:
            while data := src.recv(65536):
                dst.sendall(data)
        except OSError:
            pass
        for s in (src, dst):
            try:
                s.close()
            except OSError:
                pass


_REPO = Path(__file__).resolve().parents[2]
C_DIR = _REPO / "clients" / "c"
C_NODE = C_DIR / "build" / "bodycap-c-node"


def build_c_node(env_extra: dict | None = None) -> subprocess.CompletedProcess:
    """``clients/c/build-node.sh`` (what ``make c-node`` runs) with the caller's environment."""
    env = dict(os.environ, **(env_extra or {}))
    return subprocess.run(["sh", str(C_DIR / "build-node.sh")], capture_output=True, text=True, env=env,
                          timeout=600)
