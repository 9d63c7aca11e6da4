"""Soak (``make soak``, not in CI): 20 recording suits, API readers and 50 stream clients for a long time.

Runs only when ``BODYCAP_SOAK_S`` is set (the duration in seconds; ``make soak`` sets 1800, e.g.
``make soak SOAK_S=120`` for two minutes).  A real ``bodycap serve`` (HTTP API with a read token,
recording) receives, from one publisher thread of the test process over real zenoh, 20 suits of
3 segments at 100 Hz in batches of 10 (still, gravity along z); 50 WebSocket clients
(``/api/v1/suits/<suit>/stream``, spread over the suits) read frames the whole time and an API
thread reads the session and suit lists once a second.  Then the publisher stops, the server is
stopped (SIGTERM: its sessions end) and every session file is read.

It checks: every raw sample sent is in the recordings (per suit and segment, the recorded
sequence numbers are exactly those sent from the first one recorded on — samples put before the
server's subscription reached the publisher are counted apart); every stream client received frames until the end;
the server's resident memory at the end is within +30 MB of what it was after the first 30 s
(start and end printed).
"""

from __future__ import annotations

import asyncio
import json
import os
import threading
import time
import urllib.request

import numpy as np
import pytest

from pipeline_helpers import client_session, free_port, spawn, stop, wait_until
from reliability_helpers import report, rss_mb
from server.protocol import keys, wire
from server.session import reader as session_reader

SOAK_S = float(os.environ.get("BODYCAP_SOAK_S", "0"))
pytestmark = pytest.mark.skipif(SOAK_S <= 0, reason="soak test: run `make soak` (sets BODYCAP_SOAK_S)")

SUITS = [f"soak{k:02d}" for k in range(20)]
SEGMENTS = ["pelvis", "torso", "head"]
CLIENTS = 50
READ = "soak-read-token"
BATCH = 10
WARMUP_S = 30.0
RSS_BUDGET_MB = 30.0


def _publisher(session, stop_at: threading.Event, sent: dict) -> None:
    """20 suits × 3 segments, 100 Hz in batches of 10, paced on the monotonic clock."""
    rng = np.random.default_rng(1)
    clocks = {(s, g): int(rng.integers(1, 2**32)) for s in SUITS for g in SEGMENTS}
    puts = {(s, g): keys.imu(s, g) for s in SUITS for g in SEGMENTS}
    t0 = time.monotonic()
    k = 0
    while not stop_at.is_set():
        t_us = 1_000_000 + 10_000 * (k * BATCH + np.arange(BATCH, dtype=np.int64))
        for (s, g), key in puts.items():
            gyr = rng.normal(0.0, 0.01, (BATCH, 3))
            acc = np.array([0.0, 0.0, 9.81]) + rng.normal(0.0, 0.05, (BATCH, 3))
            session.put(key, wire.encode_batch(clocks[(s, g)], k * BATCH, t_us, gyr, acc))
            sent[(s, g)] = (k + 1) * BATCH
        k += 1
        time.sleep(max(0.0, t0 + k * BATCH / 100.0 - time.monotonic()))  # pacing: 100 Hz


async def _clients(port: int, stop_at: threading.Event, counts: list[int], last: list[float]) -> None:
    import websockets

    async def one(i: int) -> None:
        url = f"ws://127.0.0.1:{port}/api/v1/suits/{SUITS[i % len(SUITS)]}/stream?token={READ}"
        while not stop_at.is_set():
            try:
                async with websockets.connect(url, max_size=None) as ws:
                    while not stop_at.is_set():
                        try:
                            await asyncio.wait_for(ws.recv(), 1.0)
                        except asyncio.TimeoutError:
                            continue
                        counts[i] += 1
                        last[i] = time.time()
            except (OSError, websockets.WebSocketException):
                await asyncio.sleep(0.5)  # reconnect pacing

    await asyncio.gather(*(one(i) for i in range(CLIENTS)))


def _api_reader(api: str, stop_at: threading.Event, answers: dict) -> None:
    while not stop_at.wait(1.0):
        for path in ("/sessions", "/suits"):
            req = urllib.request.Request(api + path, headers={"Authorization": f"Bearer {READ}"})
            try:
                with urllib.request.urlopen(req, timeout=30) as r:
                    r.read()
                    answers[r.status] = answers.get(r.status, 0) + 1
            except OSError as err:
                answers[type(err).__name__] = answers.get(type(err).__name__, 0) + 1


def _recorded(folder) -> dict:
    out: dict = {}
    for path in sorted(folder.glob("*.mcap")):
        for topic, msg in session_reader.iter_messages(path, prefixes=("/raw/",)):
            b = wire.decode_batch(msg.data)
            out.setdefault((path.name.split("_")[0], topic[5:]), []).extend(range(b.seq, b.seq + len(b)))
    return out


def test_soak_20_suits_recording_api_and_50_stream_clients(tmp_path, monkeypatch):
    monkeypatch.setenv("BODYCAP_READ_TOKEN", READ)
    monkeypatch.setenv("BODYCAP_ADMIN_TOKEN", "soak-admin-token")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    port = free_port()
    folder = tmp_path / "sessions"
    server = spawn("serve", "--zenoh-listen", endpoint, "--http", f"127.0.0.1:{port}", "--suits", "soak$*",
                   "--sessions", str(folder),
                   "--idle-timeout", "30", log=tmp_path / "server.log")
    session = client_session(endpoint)
    stop_at = threading.Event()
    sent: dict = {}
    counts = [0] * CLIENTS
    last = [0.0] * CLIENTS
    answers: dict = {}
    threads = [threading.Thread(target=_publisher, args=(session, stop_at, sent), daemon=True),
               threading.Thread(target=lambda: asyncio.run(_clients(port, stop_at, counts, last)), daemon=True),
               threading.Thread(target=_api_reader, args=(f"http://127.0.0.1:{port}/api/v1", stop_at, answers),
                                daemon=True)]
    try:
        def up():
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/v1/health", timeout=5) as r:
                    return r.status == 200
            except OSError:
                return server.poll() is not None

        assert wait_until(up, 60.0, interval=0.2) and server.poll() is None, (tmp_path / "server.log").read_text()
        for th in threads:
            th.start()
        t0 = time.monotonic()
        assert wait_until(lambda: time.monotonic() - t0 >= WARMUP_S or server.poll() is not None, WARMUP_S + 5,
                          interval=1.0)
        assert server.poll() is None, (tmp_path / "server.log").read_text()[-3000:]
        rss0 = rss_mb(server.pid)
        rss_series = [rss0]
        while time.monotonic() - t0 < SOAK_S and server.poll() is None:
            rss_series.append(rss_mb(server.pid))
            stop_at.wait(min(10.0, max(0.0, SOAK_S - (time.monotonic() - t0))))  # sampling every 10 s
        t_end = time.time()
        rss1 = rss_mb(server.pid)
        stop_at.set()
        for th in threads:
            th.join(30)

        def recorded_all():  # the recorder has every sample sent (its session list counts them)
            req = urllib.request.Request(f"http://127.0.0.1:{port}/api/v1/sessions",
                                         headers={"Authorization": f"Bearer {READ}"})
            with urllib.request.urlopen(req, timeout=30) as r:
                return sum(x["raw_samples"] for x in json.loads(r.read())) >= sum(sent.values())

        wait_until(recorded_all, 30.0, interval=0.5)
    finally:
        stop_at.set()
        session.close()
        stop(server, timeout=60)
    recorded = _recorded(folder)
    # lost: a sample sent after the first one recorded of its segment that is not in the recordings
    # (samples sent before the server's subscription reached the publisher are counted apart)
    first = {k: min(v) for k, v in recorded.items()}
    lost = {f"{s}/{g}": n - first.get((s, g), 0) - len(set(recorded.get((s, g), []))) for (s, g), n in sent.items()}
    before = sum(first.values())
    late_clients = sum(1 for t in last if t < t_end - 5.0)
    report("soak", seconds=round(SOAK_S), suits=len(SUITS), raw_sent=sum(sent.values()),
           raw_recorded=sum(len(set(v)) for v in recorded.values()), raw_lost=sum(lost.values()), sent_before_first_recorded=before,
           files=len(list(folder.glob("*.mcap"))), stream_clients=CLIENTS, frames_to_clients=sum(counts),
           clients_silent_at_end=late_clients, api_answers=answers, rss_start_mb=round(rss0, 1),
           rss_end_mb=round(rss1, 1), rss_max_mb=round(max(rss_series), 1))
    assert set(recorded) == set(sent), "a segment was never recorded"
    assert sum(lost.values()) == 0, {k: v for k, v in lost.items() if v}
    assert late_clients == 0, last
    assert rss1 - rss0 <= RSS_BUDGET_MB, (rss0, rss1)
