"""Payloads of 1–10 MB on a real suit's key: refused on their size, counted, and not kept.

A real ``bodycap serve`` and a real ``node sim`` suit; the test process puts N payloads of 1 to
10 MB (random bytes; N = 40, 100 under ``make reliability``) on the key of one of the suit's
segments.  Each must be counted ``too_large`` against that segment, the suit must go on being
fused, and the server's resident memory a few seconds after the last one must be within
+40 MB of what it was before.  The ingest reads a payload's length before copying it out of
zenoh, so an oversized one is never copied into the interpreter; what remains is zenoh's own:
it keeps reassembly buffers of the size of the largest messages it has received (+25 to +33 MB
in a bare zenoh subscriber fed the same payloads).  What it reached is printed
(docs/reliability.md, "Large payloads").
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from pipeline_helpers import wait_until
from reliability_helpers import FULL, LiveServer, report

SUIT = "big"
SEGMENTS = ["pelvis", "thigh_l", "thigh_r"]
N = 100 if FULL else 40
RSS_BUDGET_MB = 40.0


@pytest.fixture
def live(tmp_path):
    server = LiveServer(tmp_path)
    try:
        server.node("big", "--suit", SUIT, "--segments", ",".join(SEGMENTS), "--motion", "walk", "--batch", "5")
        yield server
    finally:
        server.close()


def _samples(status) -> dict[str, int]:
    return {g.name: g.samples for g in status.segments if g.name in SEGMENTS}


def _drops(status, segment: str) -> int:
    seg = next(g for g in status.segments if g.name == segment)
    return seg.drops.get("too_large", 0)


def test_megabyte_payloads_are_counted_and_leave_no_memory_behind(live):
    def streaming():
        s = live.status(SUIT)
        return s if s is not None and len(_samples(s)) == len(SEGMENTS) and min(_samples(s).values()) > 200 else None

    before = wait_until(streaming, 30.0)
    assert before is not None, "the suit does not stream:\n" + live.log()
    # warm: a few seconds of streaming so the server's own buffers have their size
    assert wait_until(lambda: min(_samples(live.status(SUIT)).values()) > 600, 30.0)
    rss_before = live.rss_mb()
    before = live.status(SUIT)
    rng = np.random.default_rng(3)
    sizes = rng.integers(1, 11, N) * 1_000_000
    pub = live.session.declare_publisher(f"bodycap/{SUIT}/imu/pelvis")
    try:
        for size in sizes:
            pub.put(rng.bytes(int(size)))
    finally:
        pub.undeclare()

    def counted():
        s = live.status(SUIT)
        return s if s is not None and _drops(s, "pelvis") >= _drops(before, "pelvis") + N else None

    after = wait_until(counted, 60.0)
    assert after is not None, f"not every payload was counted too_large: {live.status(SUIT)}"
    assert _drops(after, "pelvis") == _drops(before, "pelvis") + N
    # the suit goes on being fused, every segment
    def fused_further():
        now, then = _samples(live.status(SUIT)), _samples(after)
        return all(now[name] > then[name] + 100 for name in SEGMENTS)

    assert wait_until(fused_further, 30.0) is not None, "the suit stopped being fused:\n" + live.log()
    # memory: read a few seconds after the last payload (a deadline, not a pause: it polls)
    deadline = time.time() + 5.0
    rss_after = live.rss_mb()
    while time.time() < deadline:
        rss_after = min(rss_after, live.rss_mb())
        time.sleep(0.2)
    report("large payloads", payloads=N, megabytes=int(sizes.sum() / 1e6), rss_before_mb=round(rss_before, 1),
           rss_after_mb=round(rss_after, 1))
    assert live.proc.poll() is None, "the server exited:\n" + live.log()
    assert rss_after <= rss_before + RSS_BUDGET_MB, f"RSS {rss_before:.1f} → {rss_after:.1f} MB"
