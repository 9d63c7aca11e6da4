"""Duplicate source: a second node publishing on a segment another node holds, for N seconds.

A real ``bodycap serve`` and a ``bodycap node sim`` holding ``pelvis`` (still, so its orientation
barely moves); then a second ``node sim`` on the same suit and segment (another clock id, another
motion) for N s (3; 30 under ``make reliability``).  The held segment must show no jump between
consecutive frames (none over ``JUMP_DEG``; a reset or a fused foreign sample would move it by
far more), keep its own sample rate (not the sum of both), and its status must report the
conflict (``conflict``, ``drops['duplicate_source']``).  What it reached is printed.
"""

from __future__ import annotations

import subprocess
import time

import numpy as np
import pytest

from pipeline_helpers import wait_until
from reliability_helpers import FULL, LiveServer, frame_figures, report

SUIT = "dup"
SEGMENT = "pelvis"
SECONDS = 30 if FULL else 3
JUMP_DEG = 5.0


@pytest.fixture
def live(tmp_path):
    server = LiveServer(tmp_path, "--suits", SUIT)
    try:
        server.node("holder", "--suit", SUIT, "--segments", SEGMENT, "--motion", "still", "--seed", "1")
        yield server
    finally:
        server.close()


def _angle_deg(q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
    dot = np.abs(np.sum(q0 * q1, axis=1)) / (np.linalg.norm(q0, axis=1) * np.linalg.norm(q1, axis=1))
    return np.degrees(2 * np.arccos(np.clip(dot, -1.0, 1.0)))


def _segment(status, name=SEGMENT):
    return next(g for g in status.segments if g.name == name)


def test_a_second_source_on_a_held_segment_is_reported_and_never_fused(live):
    frames = live.frames(SUIT)
    try:
        def held():
            s = live.status(SUIT)
            return s is not None and _segment(s).sample_rate_hz > 90

        assert wait_until(held, 30.0), "the holder does not stream:\n" + live.log()
        assert frames.wait_for(lambda d: d["segments"][SEGMENT]["status"] != "missing", 10.0) is not None
        second = live.node("second", "--suit", SUIT, "--segments", SEGMENT, "--motion", "rotation-table",
                           "--seed", "2", "--n-pose-s", "0", "--duration", str(SECONDS))

        def conflict():
            s = live.status(SUIT)
            return s if s is not None and _segment(s).conflict else None

        first = wait_until(conflict, 30.0)
        assert first is not None, "the second source is not reported:\n" + live.log()
        t0 = time.time()
        rates = []
        while second.poll() is None and time.time() - t0 < SECONDS + 30:
            s = live.status(SUIT)
            if s is not None:
                rates.append(_segment(s).sample_rate_hz)
                assert _segment(s).conflict or second.poll() is not None
            try:
                second.wait(timeout=0.5)  # the second node's run, read every half second
            except subprocess.TimeoutExpired:
                pass
        t1 = time.time()
        end = frames.wait_for(lambda d: d["time"] >= t1, 10.0)
        assert end is not None, live.log()
        window = [(t, d) for t, d in frames.since(0.0) if t0 - 1.0 <= d["time"] <= end[1]["time"]]
        q = np.array([d["segments"][SEGMENT]["orientation"] for _, d in window])
        steps = _angle_deg(q[:-1], q[1:])
        after = live.status(SUIT)
        seg = _segment(after)
        fig = frame_figures(window, after.frame_rate_hz)
        report("duplicate_source", seconds=round(t1 - t0, 1), frames=len(window), frames_missing=fig["missing"],
               max_step_deg=round(float(steps.max()), 3), jumps=int((steps > JUMP_DEG).sum()),
               duplicate_source=seg.drops.get("duplicate_source", 0), max_rate_hz=max(rates, default=0.0))
        assert (steps > JUMP_DEG).sum() == 0, f"{(steps > JUMP_DEG).sum()} jumps, largest {steps.max():.1f}°"
        assert all(d["segments"][SEGMENT]["status"] in ("ok", "uncalibrated") for _, d in window)
        assert seg.drops.get("duplicate_source", 0) > 0
        assert max(rates, default=0.0) < 150, "the second source's samples were counted as the segment's"
    finally:
        frames.close()
