"""Crash: ``kill -9`` of a recording ``bodycap serve`` at random moments, then ``bodycap sessions recover``.

Each round runs a real server (recording into its own folder, no HTTP) and a real ``node sim``
suit of 5 segments at 100 Hz, waits until the session file exists, lets it record a random
1.5–6 s more, sends SIGKILL, recovers the file with the CLI and reads the result with the
``mcap`` package's reader.  The seconds lost at the end are the kill's wall-clock time minus the
newest raw message's log time (the server's receive time of the newest payload: a raw pack's
log time is its last payload's) in the recovered file.  2 rounds; 20 under ``make reliability``.
It checks every recovered file reads (summary, index, every message) and each round lost at most
``MAX_LOST_S``: the recorder of ``bodycap serve`` writes its open raw packs and frames and
flushes its chunks every 0.2 s (``Recorder``'s ``flush_interval_s``), so a SIGKILL may lose up
to about that much plus the ingest's and the recorder queue's latency; the figures per round
are printed (docs/reliability.md).
"""

from __future__ import annotations

import random
import signal
import subprocess
import time

import pytest
from mcap.reader import make_reader

from pipeline_helpers import bodycap_command, free_port, spawn, stop, wait_until
from reliability_helpers import FULL, report

ROUNDS = 20 if FULL else 2
SUIT = "crash"
SEGMENTS = "pelvis,torso,head,thigh_l,thigh_r"
MAX_LOST_S = 0.5  # flush interval 0.2 s + latency, with room for a busy machine (docs/reliability.md)


def _read_all(path) -> tuple[int, int]:
    """(messages, newest /raw/ log time in ns) of an MCAP file, through the mcap reader."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes, f"{path}: no summary/index"
        n, newest = 0, 0
        for _, channel, message in reader.iter_messages():
            n += 1
            if channel.topic.startswith("/raw/"):
                newest = max(newest, message.log_time)
    return n, newest


def _one_round(tmp, k: int, rng: random.Random) -> dict:
    folder = tmp / f"round{k}"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    server = spawn("serve", "--zenoh-listen", endpoint, "--http", "off", "--suits", SUIT,
                   "--sessions", str(folder), log=tmp / f"server{k}.log")
    node = spawn("node", "sim", "--zenoh-connect", endpoint, "--suit", SUIT, "--segments", SEGMENTS,
                 "--motion", "walk", "--seed", str(k), log=tmp / f"node{k}.log")
    try:
        path = wait_until(lambda: next(folder.glob(f"{SUIT}_*.mcap"), None), 40.0)
        assert path is not None, (tmp / f"server{k}.log").read_text()
        hold = rng.uniform(1.5, 6.0)
        deadline = time.monotonic() + hold
        assert wait_until(lambda: time.monotonic() >= deadline or server.poll() is not None, hold + 1.0)
        assert server.poll() is None, (tmp / f"server{k}.log").read_text()
        killed_ns = time.time_ns()
        server.send_signal(signal.SIGKILL)
        server.wait(10)
    finally:
        stop(server)
        stop(node)
    done = subprocess.run(bodycap_command("sessions", "recover", str(path)), capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    out = path.with_name(path.stem + ".recovered.mcap")
    assert out.exists(), done.stdout
    messages, newest = _read_all(out)
    assert newest > 0, "no raw message recovered"
    return {"round": k, "recorded_s": round(hold, 2), "messages": messages,
            "lost_s": round((killed_ns - newest) / 1e9, 3)}


@pytest.mark.parametrize("rounds", [ROUNDS])
def test_kill_9_while_recording_loses_little_and_every_file_recovers(tmp_path, rounds):
    rng = random.Random(99)
    results = [_one_round(tmp_path, k, rng) for k in range(rounds)]
    lost = [r["lost_s"] for r in results]
    for r in results:
        print(f"round {r['round']}: recorded {r['recorded_s']} s, lost {r['lost_s']} s, {r['messages']} messages")
    report("crash", rounds=rounds, lost_s=lost, max_lost_s=max(lost), over_half_s=sum(x > 0.5 for x in lost),
           messages=[r["messages"] for r in results])
    assert max(lost) <= MAX_LOST_S, results
