"""Recorded frames are a uniform series: one frame per suit at every ``t_0 + k / rate`` of the
server clock, interpolated from the filter outputs around it, whatever the frame thread did
(late ticks, a stall, segments that stop), statuses saying where there was no data.

A real :class:`server.live.runtime.Runtime` is fed through its ingest with simulated receive
times and ticked by hand (the frame thread's work without its thread), recording into a real
:class:`server.session.recorder.Recorder`; the last test records a short ``bodycap demo``.
"""

from __future__ import annotations

import signal

import numpy as np
import pytest

import skeleton
from estimators import quaternion as qt
from server.live.config import RuntimeConfig
from server.live.frames import DATA, HELD, NO_DATA_YET, SegmentHistory, slerp_many
from server.live.runtime import Runtime
from server.live.ticker import MAX_RECORDED_PER_TICK, RecordingGrid
from server.protocol import wire
from server.session import load, reader
from server.session.recorder import Recorder
from skeleton.simulate import simulate_suit

from pipeline_helpers import free_port, spawn, stop, wait_until

RATE = 100.0
T0 = 1_800_000_000.0  # simulated server time of the first sample


def feed(rt: Runtime, chunks, *, suit: str = "s1", stop: dict[str, float] | None = None,
         skip_ticks: range = range(0), late_ticks: set[int] = frozenset(), lag_s: float = 0.002) -> int:
    """Publish ``chunks`` one sample per segment and message into ``rt``'s ingest (received
    ``lag_s`` after being taken), fuse, and tick 1 ms after each sample period — not at the
    ticks of ``skip_ticks`` (a stalled frame thread), 7 ms late at ``late_ticks``.  Segments of
    ``stop`` send nothing from that time (s) on.  Returns the number of ticks run."""
    names = list(chunks)
    n = len(chunks[names[0]].t)
    ticks = 0
    for k in range(n):
        for i, name in enumerate(names):
            c = chunks[name]
            if stop and name in stop and c.t[k] >= stop[name]:
                continue
            t_us = np.array([int(round(c.t[k] * 1e6)) + 3_000_000 * (i + 1)], dtype=np.int64)
            payload = wire.encode_batch(10 + i, k, t_us, c.gyr[k:k + 1], c.acc[k:k + 1], c.mag[k:k + 1])
            assert rt.ingest.handle_payload(f"bodycap/{suit}/imu/{name}", payload, T0 + c.t[k] + lag_s)
        rt.process(rt.queue.drain(0))
        if k in skip_ticks:
            continue
        rt.tick(T0 + k / RATE + 0.001 + (0.007 if k in late_ticks else 0.0))
        ticks += 1
    return ticks


def recorded(tmp_path, chunks, **kwargs):
    """Record ``chunks`` fed by :func:`feed`; returns (file, runtime)."""
    with Recorder(tmp_path, min_stream_s=0, idle_timeout_s=600) as rec:
        rt = Runtime(None, RuntimeConfig(preset="lower_body", frame_rate_hz=RATE), recorder=rec)
        feed(rt, chunks, **kwargs)
    (path,) = tmp_path.glob("s1_*.mcap")
    return path, rt


def skeleton_times(path) -> np.ndarray:
    return np.array([m.log_time for _, m in reader.iter_messages(path, {"/skeleton"})], dtype=np.int64)


@pytest.fixture(scope="module")
def walk():
    return simulate_suit(skeleton.load_preset("lower_body"), "walk", 6.0, rate_hz=RATE, seed=4)


def test_history_around_interpolates_holds_and_says_which():
    h = SegmentHistory(capacity=4)
    qa, qb = qt.identity(), qt.from_axis_angle(np.array([0.0, 0.0, 1.0]), np.pi / 2)
    h.append(np.array([1.0, 1.1, 2.0]), np.stack([qa, qb, qb]), np.zeros((3, 3)))
    grid = np.array([0.5, 1.0, 1.05, 1.5, 2.0, 2.5])
    q0, q1, u, state = h.around_many(grid, 0.5)
    assert state.tolist() == [NO_DATA_YET, DATA, DATA, HELD, DATA, HELD]  # 1.1 → 2.0 is a gap over 0.5 s
    q = slerp_many(q0, q1, u)
    assert np.degrees(qt.angle_between(q[2], qa)) == pytest.approx(45.0, abs=1e-9)
    assert np.allclose(q[3], qb) and np.allclose(q[5], qb)  # held: the output before
    for j, t in enumerate(grid):  # the one-time form agrees
        a0, a1, au, ast = h.around(float(t), 0.5)
        assert ast == state[j] and np.allclose(slerp_many(a0[None], a1[None], np.array([au]))[0], q[j], equal_nan=True)
    h.append(np.array([3.0, 4.0]), np.stack([qa, qa]), np.zeros((2, 3)))  # 1.0 fell out
    assert h.around(0.5, 0.5)[3] == HELD and h.around_many(np.array([0.5]), 0.5)[3].tolist() == [HELD]


def test_recording_grid_times_are_integer_nanoseconds_of_t0_plus_k_over_rate():
    grid = RecordingGrid(100.0, 1_800_000_000_000_000_000)
    assert [grid.time_ns(k) - grid.t0_ns for k in (0, 1, 7, 360_000)] == [0, 10_000_000, 70_000_000, 3_600_000_000_000]
    assert grid.index_at(grid.t0_ns + 25_000_000) == 2 and grid.index_at(grid.t0_ns + 30_000_000) == 3
    third = RecordingGrid(60.0, 0)
    assert [third.time_ns(k) for k in (1, 3, 60)] == [16_666_666, 50_000_000, 1_000_000_000]


def test_recorded_frames_are_on_the_grid_without_gaps_or_repeats_through_a_stall_and_late_ticks(tmp_path, walk):
    stall = range(200, 260)  # the frame thread stalls 0.6 s; the next tick makes up every grid time
    path, rt = recorded(tmp_path, walk, skip_ticks=stall, late_ticks=set(range(100, 600, 7)))
    t = skeleton_times(path)
    period = int(1e9 / RATE)
    assert len(t) > 500 and (np.diff(t) == period).all(), np.unique(np.diff(t))
    assert t[0] % period == 0  # on the grid of the server clock (t_0 on a whole second)
    # from the first sample to the last one every segment has, every grid time once
    last_output = min(seg.history.last_t for seg in rt.registry.suits["s1"].segments.values())
    assert abs(len(t) - (last_output - T0) * RATE) <= 1
    frames = load.load_session(path).frames
    assert [f["seq"] for f in frames] == list(range(frames[0]["seq"], frames[0]["seq"] + len(frames)))
    assert len(frames) == len(t) and rt.ticker.recorded_late == 0
    # interpolated, not held: no row repeats the one before (the walk moves every segment)
    for a, b in zip(frames, frames[1:]):
        same = [n for n, s in b["segments"].items() if s["orientation"] == a["segments"][n]["orientation"]]
        assert all(b["segments"][n]["status"] in ("stale", "missing") for n in same), (b["seq"], same)


def test_grid_frames_show_the_pose_at_their_own_time(tmp_path, walk):
    """Each recorded orientation is the filter output interpolated at the grid time: against
    the segment history the runtime kept (same numbers, ≤ 1e-5 of the recorded precision)."""
    path, rt = recorded(tmp_path, walk, skip_ticks=range(300, 330))
    frames = load.load_session(path).frames
    suit = rt.registry.suits["s1"]
    h = suit.segments["shank_r"].history
    checked = 0
    for f in frames[-200:]:
        if f["time"] < h.times[0]:
            continue
        q = h.around(f["time"], 0.5)
        want = slerp_many(q[0][None], q[1][None], np.array([q[2]]))[0]
        got = np.array(f["segments"]["shank_r"]["orientation"])
        assert min(np.abs(got - want).max(), np.abs(got + want).max()) < 1e-5, (f["seq"], got, want)
        checked += 1
    assert checked > 100


def test_a_segment_that_stops_is_stale_in_the_recording_not_a_held_copy(tmp_path, walk):
    path, _ = recorded(tmp_path, walk, stop={"foot_l": 3.0})
    frames = load.load_session(path).frames
    times = np.array([f["time"] for f in frames])
    status = np.array([f["segments"]["foot_l"]["status"] for f in frames])
    before, after = times < T0 + 2.99, times > T0 + 3.0
    assert set(status[before]) == {"uncalibrated"} and set(status[after]) == {"stale"}
    assert set(np.array([f["segments"]["foot_r"]["status"] for f in frames])[after]) == {"uncalibrated"}
    assert "ankle_l" in frames[-1]["joints"]  # a stale segment keeps its (held) value and joints


def test_a_stall_longer_than_one_tick_can_make_up_is_made_up_over_the_next_ticks(tmp_path, walk):
    skip = range(100, 100 + MAX_RECORDED_PER_TICK + 50)
    path, _ = recorded(tmp_path, walk, skip_ticks=skip)
    t = skeleton_times(path)
    assert (np.diff(t) == int(1e9 / RATE)).all()


def test_a_short_demo_records_frames_on_the_grid(tmp_path):
    http = free_port()
    demo = spawn("demo", "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}", "--http", f"127.0.0.1:{http}",
                 "--broad", str(tmp_path / "no-such-dir"), log=tmp_path / "demo.log", cwd=tmp_path)
    try:
        def streamed():  # the recorder flushes every second: 3 s of frames in the file
            files = list((tmp_path / "sessions").glob("demo_*.mcap"))
            try:
                return files and len(skeleton_times(files[0])) >= 300
            except Exception:  # noqa: BLE001 — the file is being written (no summary yet)
                return False

        assert wait_until(streamed, 60.0, interval=0.5), (tmp_path / "demo.log").read_text(errors="replace")
    finally:
        rc = stop(demo, signal.SIGINT, 20.0)
    assert rc == 0, (tmp_path / "demo.log").read_text(errors="replace")
    (path,) = (tmp_path / "sessions").glob("demo_*.mcap")
    t = skeleton_times(path)
    assert len(t) >= 300 and (np.diff(t) == 10_000_000).all(), np.unique(np.diff(t), return_counts=True)
    frames = load.load_session(path).frames
    assert len(frames) == len(t) and {len(f["segments"]) for f in frames} == {15}
