"""``bodycap router``: a real router process on a free loopback port carries a put between two
client sessions connected only to it; it stops cleanly on SIGTERM, and exits 1 with a clear
message when its endpoint cannot be bound."""

from __future__ import annotations

import json
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from contextlib import ExitStack
from pathlib import Path

import zenoh

from server.commands.router import router_config

REPO = Path(__file__).resolve().parents[1]
TIMEOUT_S = 10.0


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def client(endpoint: str) -> zenoh.Config:
    config = zenoh.Config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    return config


def start_router(*args: str) -> tuple[subprocess.Popen, queue.Queue]:
    proc = subprocess.Popen([sys.executable, "-m", "server.cli", "router", *args], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=lambda: [lines.put(line) for line in proc.stdout], daemon=True).start()
    return proc, lines


def wait_for_line(lines: queue.Queue, needle: str) -> str | None:
    deadline = time.monotonic() + TIMEOUT_S
    while time.monotonic() < deadline:
        try:
            line = lines.get(timeout=0.1)
        except queue.Empty:
            continue
        if needle in line:
            return line
    return None


def stop(proc: subprocess.Popen) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(TIMEOUT_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()


def test_router_carries_a_put_between_two_clients_and_stops_on_sigterm():
    endpoint = free_endpoint()
    router, lines = start_router("--listen", endpoint)
    with ExitStack() as stack:
        stack.callback(stop, router)
        started = wait_for_line(lines, "listening on")
        assert started is not None and endpoint in started, started
        publisher = stack.enter_context(zenoh.open(client(endpoint)))
        subscriber = stack.enter_context(zenoh.open(client(endpoint)))
        got = threading.Event()
        payloads: list[bytes] = []

        def on_sample(sample):
            payloads.append(sample.payload.to_bytes())
            got.set()

        subscriber.declare_subscriber("bodycap/lab/pose", on_sample)
        deadline = time.monotonic() + TIMEOUT_S
        while not got.is_set() and time.monotonic() < deadline:
            publisher.put("bodycap/lab/pose", b"through the router")  # again until routes are declared
            got.wait(0.05)
        assert payloads and payloads[0] == b"through the router"
    assert router.returncode == 0
    assert wait_for_line(lines, "stopped") is not None


def test_router_exits_1_naming_the_endpoint_it_cannot_bind():
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        endpoint = f"tcp/127.0.0.1:{taken.getsockname()[1]}"
        router, lines = start_router("--listen", endpoint)
        try:
            code = router.wait(TIMEOUT_S)
        finally:
            stop(router)
    assert code == 1
    message = wait_for_line(lines, "cannot start")
    assert message is not None and endpoint in message and "Address already in use" in message


def test_router_config_is_in_router_mode_with_the_given_endpoints():
    config = router_config(["tcp/127.0.0.1:7999"], ["tcp/127.0.0.1:7998"], None)
    assert json.loads(config.get_json("mode")) == "router"
    assert json.loads(config.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7999"]
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7998"]
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    shipped = router_config(None, None, str(REPO / "deploy" / "zenoh" / "router.json5"))
    assert json.loads(shipped.get_json("listen/endpoints")) == ["tcp/0.0.0.0:7447"]
