"""Offline reprocessing of a recorded session: estimation, calibration and kinematics again.

From the raw samples of a session file (the exact wire bytes), with any estimator method and
parameters: per segment sensor orientations (``estimators``), a calibration (recomputed from the
recorded calibration events' windows, or the recorded calibration, or none), then segment
orientations, joint positions and joint angles on a regular frame grid (``skeleton``).  The
recorded magnetometer calibrations (the configuration's ``magcal``: segment → ``{"clock_id",
"calibration"}``, as the live server kept them at the end of the recording) are applied to each
segment's magnetometer samples before estimation — to the whole recording of the segment: the
clock id is not checked offline (samples before the live installation are corrected too), with
the hard-iron offset tracked as live (``server.offline.magcal``; the report compares the final
tracked offset with the last one recorded live).  The
result is a new session file in the offline layout (docs/sessions.md, "Files written offline":
raw channels copied verbatim, no ``/pose``, ``/status`` on changes, fixed-point numbers), so
replay, analyze and export work on it.

Speed: the causal ``two-stage-ekf`` runs in one ``estimators.FilterBank`` holding every segment,
stepped sample after sample with the node-clock ``dt`` as the live server steps it (the same
parameters give the live orientations again, see tests/sessions); other methods run per segment through
``estimators.estimate``.  The input is read once (``server.session.load.load_session(keep_raw=True)``: decoded
samples and the ``/raw`` messages to copy), and the output is written a block of frames at a time through
the session writer's batch encoder.  Frames are computed on stacked (frames, segments) arrays; the
garbage collector is paused while :func:`run` works (docs/sessions.md, "Performance").

This module reads files and writes a new one; it never modifies its input, never talks to zenoh
and never imports the API.
"""

from __future__ import annotations

import gc
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from estimators import quaternion as quat
from server.offline.magcal import mag_calibrated, magcal_notes
from server.session import layout
from server.session.body import session_model
from server.session.load import SegmentData, SessionData, load_session
from server.session.reader import iter_messages
from server.session.writer import SessionWriter

STALE_AFTER_S = 0.5


# ------------------------------------------------------------------------------------------
# Parameters
# ------------------------------------------------------------------------------------------

def parse_params(items: list[str] | None) -> dict[str, Any]:
    """``["k=v", ...]`` → dict; values parsed as JSON (numbers, true/false, lists) else kept as text."""
    out: dict[str, Any] = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ValueError(f"--param {item!r}: expected KEY=VALUE, e.g. --param acc_adapt=0.5")
        out[key] = layout.json_or_text(value)
    return out


# ------------------------------------------------------------------------------------------
# Clock: node time → server time, one offline fit per segment
# ------------------------------------------------------------------------------------------

def server_times(seg: SegmentData, bucket_s: float = 1.0) -> np.ndarray:
    """Server time of each sample: lower envelope of (arrival − node time) per ``bucket_s`` of node
    time (the least-delayed arrivals), then a least-squares line through it (offset and drift)."""
    if len(seg.t_us) == 0:
        return np.zeros(0)
    node_s = (seg.t_us - seg.t_us[0]) * 1e-6
    delay = seg.time_s - node_s  # server time − node time, ≥ true offset
    bucket = np.floor(node_s / bucket_s).astype(np.int64)
    uniq, start = np.unique(bucket, return_index=True)
    mins = np.minimum.reduceat(delay, start)
    if len(uniq) >= 3:
        x = (uniq + 0.5) * bucket_s
        slope, intercept = np.polyfit(x, mins, 1)
        return node_s + intercept + slope * node_s
    base = float(np.min(delay))
    return node_s + base


# ------------------------------------------------------------------------------------------
# Estimation
# ------------------------------------------------------------------------------------------

@dataclass
class Estimates:
    segments: list[str]
    t: dict[str, np.ndarray]          # server time of each sample, s
    q: dict[str, np.ndarray]          # (n,4) sensor-to-earth
    gyr: dict[str, np.ndarray]
    rate_hz: float
    skipped: dict[str, int] = field(default_factory=dict)
    magcal_tracked: dict[str, dict] = field(default_factory=dict)  # segment → tracked offset at its end


def _dt(t_us: np.ndarray, rate_hz: float) -> np.ndarray:
    dt = np.empty(len(t_us))
    if len(t_us):
        dt[0] = 1.0 / rate_hz
        dt[1:] = np.diff(t_us) * 1e-6
    return dt


def _median(v: np.ndarray) -> float:
    """Median of a non-empty array without NaN (``np.median`` imports ``numpy.ma`` on first use:
    14 ms of a reprocessing's 0.3 s)."""
    v = np.asarray(v, dtype=np.float64).ravel()
    h = len(v) // 2
    part = np.partition(v, [h - 1, h] if len(v) % 2 == 0 else [h])
    return float(part[h]) if len(v) % 2 else 0.5 * (float(part[h - 1]) + float(part[h]))


def nominal_rate(segs: dict[str, SegmentData]) -> float:
    diffs = [_median(np.diff(s.t_us)) for s in segs.values() if len(s.t_us) > 2]
    if not diffs:
        return 100.0
    return float(1e6 / _median(np.array(diffs)))


def estimate(data: SessionData, method: str = "two-stage-ekf", params: dict | None = None, *,
             progress: Callable[[float], None] | None = None) -> Estimates:
    """Sensor orientations of every segment of the session."""
    import estimators

    params = dict(params or {})
    if method not in estimators.METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {', '.join(estimators.METHODS)}")
    segs = {k: v for k, v in sorted(data.segments.items()) if len(v.t_us)}
    rate = nominal_rate(segs)
    tracked: dict[str, dict] = {}
    segs = mag_calibrated(segs, data.config.get("magcal"), rate, tracked)
    names = list(segs)
    times = {k: server_times(v) for k, v in segs.items()}
    out = {}
    if method == "two-stage-ekf":
        out, skipped = _bank_estimate(segs, rate, params, progress)
    else:
        skipped = {}
        for i, (name, seg) in enumerate(segs.items()):
            mag = None if np.all(np.isnan(seg.mag)) else seg.mag
            out[name] = estimators.estimate(seg.gyr, seg.acc, mag, rate, method=method, **params)
            if progress:
                progress((i + 1) / len(segs))
    return Estimates(names, times, out, {k: v.gyr for k, v in segs.items()}, rate, skipped, tracked)


def _bank_estimate(segs, rate, params, progress):
    """Every segment as one instance of one FilterBank, stepped sample after sample as live.

    (Cutting recordings into warmed-up pieces run side by side was tried to widen the bank:
    the filter started mid-motion did not converge to the sequential estimate — up to 40° off
    after 20 s — so it is not offered.)
    """
    import estimators

    names = list(segs)
    lengths = np.array([len(segs[k].t_us) for k in names])
    order = np.argsort(-lengths, kind="stable")  # longest first: the active set is a prefix
    steps = int(lengths.max()) if len(lengths) else 0
    # (step, instance, 3) stacks in that order, so each step reads contiguous views
    ordered = [segs[names[i]] for i in order]
    if (lengths == steps).all():  # the usual case: no padding needed
        G, A, M = (np.stack([getattr(seg, f) for seg in ordered], axis=1) for f in ("gyr", "acc", "mag"))
        D = np.stack([_dt(seg.t_us, rate) for seg in ordered], axis=1)
    else:
        G = np.zeros((steps, len(names), 3))
        A = np.zeros((steps, len(names), 3))
        M = np.full((steps, len(names), 3), np.nan)
        D = np.full((steps, len(names)), 1.0 / rate)
        for col, (seg, n) in enumerate(zip(ordered, lengths[order])):
            G[:n, col], A[:n, col], M[:n, col], D[:n, col] = seg.gyr, seg.acc, seg.mag, _dt(seg.t_us, rate)
    bank = estimators.FilterBank(rate, len(names), **params)
    Q = np.empty((steps, len(names), 4))
    inst = order.astype(np.intp)
    len_o = lengths[order]
    # rows [j0, j1) where the same prefix of instances is active, in pieces of at most 1000 rows
    # (progress); FilterBank.step_series steps each row as step() does
    j0 = 0
    while j0 < steps:
        n_active = int(np.count_nonzero(len_o > j0))
        j1 = min(steps, j0 + 1000, int(len_o[n_active - 1]))
        Q[j0:j1, :n_active] = bank.step_series(inst[:n_active], G[j0:j1, :n_active], A[j0:j1, :n_active],
                                               M[j0:j1, :n_active], D[j0:j1, :n_active])
        j0 = j1
        if progress:
            progress(j1 / steps)
    out = {names[i]: Q[:lengths[i], col].copy() for col, i in enumerate(order)}
    skipped = {k: int(bank.skipped[i]) for i, k in enumerate(names)}
    return out, skipped


# ------------------------------------------------------------------------------------------
# Resampling
# ------------------------------------------------------------------------------------------

def resample_quats(t: np.ndarray, q: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Slerp of the series ``(t, q)`` at ``grid`` (held at the ends)."""
    if len(t) == 1:
        return np.repeat(q[:1], len(grid), axis=0)
    i = np.clip(np.searchsorted(t, grid), 1, len(t) - 1)
    t0, t1 = t[i - 1], t[i]
    frac = np.clip((grid - t0) / np.where(t1 > t0, t1 - t0, 1.0), 0.0, 1.0)
    return quat.slerp(q[i - 1], q[i], frac)


def resample_linear(t: np.ndarray, v: np.ndarray, grid: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(grid, t, v[:, k]) for k in range(v.shape[1])], axis=1)


# ------------------------------------------------------------------------------------------
# Calibration
# ------------------------------------------------------------------------------------------

@dataclass
class CalibrationStep:
    time_s: float          # applies from this server time on
    calibration: Any       # skeleton.Calibration
    source: str            # "event window" | "recorded"


def calibration_events(data: SessionData) -> list[dict]:
    return [e for e in data.events if e.get("kind") == "calibration"]


def calibrate(data: SessionData, est: Estimates, model, mode: str = "auto",
              window_s: float | None = None) -> tuple[list[CalibrationStep], list[str]]:
    """Calibrations to apply, in time order, and notes on what was done.

    ``mode``: ``events`` — recompute from each recorded calibration event's window (the
    ``window_s`` before the event, default the recorded ``calibration_window_s`` or 2 s) with
    the new orientations; ``recorded`` — use the calibration documents the session holds;
    ``none``; ``auto`` (default) — events, falling back to recorded for an event whose window
    does not calibrate.
    """
    import skeleton

    notes: list[str] = []
    if mode == "none":
        return [], ["calibration: none (segments are the sensor orientations)"]
    if mode not in ("auto", "events", "recorded"):
        raise ValueError(f"unknown calibration mode {mode!r}: use auto, events, recorded or none")
    config = data.config
    w = float(window_s or config.get("calibration_window_s") or 2.0)
    steps: list[CalibrationStep] = []
    previous = None
    for ev in calibration_events(data):
        t_ev = ev["log_time_ns"] / 1e9
        pose = (ev.get("data") or {}).get("pose", "n-pose")
        doc = (ev.get("data") or {}).get("calibration")
        cal = None
        if mode in ("auto", "events"):
            try:
                grid = np.linspace(t_ev - w, t_ev, int(round(w * 100)) + 1)
                live = [s for s in est.segments if s in model and est.t[s][0] <= grid[0] and est.t[s][-1] >= grid[-1] - 0.1]
                quats = {s: resample_quats(est.t[s], est.q[s], grid) for s in live}
                gyrs = {s: resample_linear(est.t[s], est.gyr[s], grid) for s in live}
                if pose == "heading-reset":
                    if previous is None:
                        raise skeleton.CalibrationError("heading reset before any calibration")
                    cal = previous.heading_reset(quats)
                else:
                    cal = skeleton.calibrate(model, pose, quats, gyrs)
                steps.append(CalibrationStep(t_ev, cal, "event window"))
                notes.append(f"calibration at {t_ev:.3f}: {pose} recomputed from its {w:g} s window")
            except Exception as err:  # noqa: BLE001 — CalibrationError and friends: try the document
                notes.append(f"calibration at {t_ev:.3f}: {pose} window did not calibrate ({err})")
                cal = None
        if cal is None and mode in ("auto", "recorded") and isinstance(doc, dict):
            try:
                cal = skeleton.Calibration.from_dict(doc)
                steps.append(CalibrationStep(t_ev, cal, "recorded"))
                notes.append(f"calibration at {t_ev:.3f}: recorded document used")
            except Exception as err:  # noqa: BLE001
                notes.append(f"calibration at {t_ev:.3f}: recorded document unusable ({err})")
        if cal is not None:
            previous = cal
    if not steps and mode in ("auto", "recorded"):
        doc = config.get("calibration")
        if isinstance(doc, dict):
            try:
                steps.append(CalibrationStep(-np.inf, skeleton.Calibration.from_dict(doc), "recorded"))
                notes.append("calibration: the session's recorded calibration, from the start")
            except Exception as err:  # noqa: BLE001
                notes.append(f"recorded calibration unusable ({err})")
    if not steps:
        notes.append("no calibration: segments are the sensor orientations (status uncalibrated)")
    return steps, notes


# ------------------------------------------------------------------------------------------
# Frames
# ------------------------------------------------------------------------------------------

@dataclass
class FrameSeries:
    t: np.ndarray                                  # (T,) server time, s
    q_sensor: dict[str, np.ndarray]                # (T,4)
    q_segment: dict[str, np.ndarray]               # (T,4)
    positions: dict[str, np.ndarray]               # (T,3)
    status: dict[str, np.ndarray]                  # (T,) str: ok | uncalibrated | stale | missing
    joints: dict[str, Any]                         # name → skeleton.JointAngleSeries (T,k)
    rate_hz: float
    model: Any


STATUS_NAMES = np.array(["ok", "uncalibrated", "stale", "missing"])
_OK, _UNCALIBRATED, _STALE, _MISSING = range(4)


def frames(est: Estimates, model, steps: list[CalibrationStep], rate_hz: float = 100.0) -> FrameSeries:
    """Frames on a regular grid at ``rate_hz``: every segment's sensor orientation slerped to the
    grid (one call for all segments), the calibration in force applied, status, then positions
    and joint angles of the segments in ``model`` (``skeleton.positions_and_angles``)."""
    import skeleton

    if not est.segments:
        raise ValueError("the session holds no raw samples to reprocess")
    t0 = min(float(est.t[s][0]) for s in est.segments)
    t1 = max(float(est.t[s][-1]) for s in est.segments)
    n = int(np.floor((t1 - t0) * rate_hz)) + 1
    grid = t0 + np.arange(n) / rate_hz
    names = list(est.segments)
    S = len(names)
    # every segment's samples in one (S, longest) table, padded with its last one
    size = np.array([len(est.t[s]) for s in names])
    ts_all, qs_all = np.empty((S, size.max())), np.empty((S, size.max(), 4))
    for k, s in enumerate(names):
        ts_all[k, :size[k]], qs_all[k, :size[k]] = est.t[s], est.q[s]
        ts_all[k, size[k]:], qs_all[k, size[k]:] = est.t[s][-1], est.q[s][-1]
    after = np.stack([np.searchsorted(est.t[s], grid) for s in names], axis=1)   # (n, S)
    seg = np.arange(S)
    last = size - 1
    # the samples around each frame time, as resample_quats takes them (held at the ends)
    i1 = np.clip(after, 1, np.maximum(last, 1))
    i0 = np.where(size > 1, i1 - 1, 0)
    i1 = np.where(size > 1, i1, 0)
    ta, tb = ts_all[seg, i0], ts_all[seg, i1]
    g = grid[:, None]
    u = np.clip((g - ta) / np.where(tb > ta, tb - ta, 1.0), 0.0, 1.0)
    u[:, size == 1] = 0.0
    q_sensor_all = quat.slerp(qs_all[seg, i0], qs_all[seg, i1], u)
    # freshness: nearest sample within STALE_AFTER_S, none yet → missing
    i = np.minimum(after, last)
    gap = np.minimum(np.abs(ts_all[seg, i] - g), np.abs(g - ts_all[seg, np.clip(i - 1, 0, None)]))
    code = np.full((n, S), _UNCALIBRATED, dtype=np.intp)
    code[gap > STALE_AFTER_S] = _STALE
    code[g < ts_all[:, 0] - STALE_AFTER_S] = _MISSING
    q_segment_all = q_sensor_all.copy()
    for k_step, step in enumerate(steps):
        until = steps[k_step + 1].time_s if k_step + 1 < len(steps) else np.inf
        rows = slice(int(np.searchsorted(grid, step.time_s)), int(np.searchsorted(grid, until)))  # grid ascends
        cols = [k for k, s in enumerate(names) if s in step.calibration.segments]
        if rows.start >= rows.stop or not cols:
            continue
        cols = slice(None) if len(cols) == S else np.asarray(cols)
        q_segment_all[rows, cols] = step.calibration.apply_stacked(
            [names[k] for k in np.arange(S)[cols]], q_sensor_all[rows, cols])
        part = code[rows, cols]
        part[part == _UNCALIBRATED] = _OK
        code[rows, cols] = part
    q_sensor = {s: q_sensor_all[:, k] for k, s in enumerate(names)}
    q_segment = {s: q_segment_all[:, k] for k, s in enumerate(names)}
    status = {s: STATUS_NAMES[code[:, k]] for k, s in enumerate(names)}
    in_model = {s: q for s, q in q_segment.items() if s in model}
    positions, joints = skeleton.positions_and_angles(model, in_model)
    return FrameSeries(grid, q_sensor, q_segment, {s: positions[s] for s in in_model}, status, joints,
                       rate_hz, model)


# ------------------------------------------------------------------------------------------
# Output
# ------------------------------------------------------------------------------------------

FRAMES_PER_BLOCK = 1000  # frames encoded per call of the batch writer (about 10 MB of text)
OUTPUT_ZSTD_LEVEL = 1    # level 3 (the recorder's) costs ~2x the time for ~5 % fewer bytes here
# zstd's fast strategy with a 1 MB window, a 2**10 hash table, 7-byte minimum matches and
# acceleration 2 (target_length; zstd then stores literals without Huffman coding): on these
# fixed-width JSON rows 0.045 s instead of 0.068 s a minute for 13.8 instead of 9.8 MB of frame
# chunks — still far smaller than before the fixed-point format (docs/sessions.md, "Performance");
# without target_length the same parameters give the smaller file
OUTPUT_ZSTD_PARAMS = {"window_log": 20, "hash_log": 10, "min_match": 7, "target_length": 2}
COMPRESS_IN_THREAD = True  # output chunks compressed by a worker thread while the next block is formatted


def write_session(out: Path, data: SessionData, series: FrameSeries, extra_config: dict, *,
                  copy_raw: bool = True, copy_imu: bool = False, raw_messages: list | None = None,
                  progress: Callable[[float], None] | None = None) -> None:
    """A new session file in the offline layout: ``/raw`` copied verbatim (and ``/imu`` with
    ``copy_imu``), new orientations, transforms, joint angles and statuses, encoded a block of
    frames at a time (``SessionWriter.write_orientation_series`` / ``write_frame_series``).

    ``raw_messages``: the ``(topic, message)`` to copy (``/raw``, and ``/imu`` with ``copy_imu``),
    as ``load_session(..., keep_raw=True[, keep_imu=True])`` keeps them; without it they
    are read from ``data.path`` again."""
    meta = data.metadata.get(layout.META_SESSION, {})
    start_ns = int(meta.get("start_time_ns", int(series.t[0] * 1e9)))
    labels = data.metadata.get(layout.META_LABELS, {})
    config = {**layout.decode_meta(data.metadata.get(layout.META_CONFIG, {})), **extra_config}
    writer = SessionWriter(out, suit=data.suit, session_id=out.stem, start_ns=start_ns, labels=labels,
                               config=config, chunk_size=1024 * 1024,
                               zstd_level=OUTPUT_ZSTD_LEVEL, compress_in_thread=COMPRESS_IN_THREAD,
                               zstd_params=OUTPUT_ZSTD_PARAMS)
    try:
        if copy_raw:
            wanted = ("/raw/", "/imu/") if copy_imu else ("/raw/",)
            writer.copy_messages(iter_messages(data.path, prefixes=wanted) if raw_messages is None
                                 else raw_messages)
        for ev in data.events:
            if ev.get("kind") not in ("session_start", "session_stop"):
                writer.write_event(ev["kind"], ev.get("data") or {}, ev["log_time_ns"])
        names = list(series.q_segment)
        T = len(series.t)
        t_ns = np.rint(np.asarray(series.t, dtype=np.float64) * 1e9).astype(np.int64)
        zero = np.zeros((T, 3))
        joints = [(j, series.joints[j].convention, list(series.joints[j].names),
                   np.asarray(series.joints[j].degrees, dtype=np.float64).reshape(T, -1)) for j in series.joints]
        seq = np.arange(T, dtype=np.int64)
        for a in range(0, T, FRAMES_PER_BLOCK):
            b = min(T, a + FRAMES_PER_BLOCK)
            writer.write_orientation_series(t_ns[a:b], {s: series.q_sensor[s][a:b] for s in names})
            segs = {s: (series.q_segment[s][a:b], series.positions[s][a:b] if s in series.positions else zero[a:b],
                        series.status[s][a:b]) for s in names}
            writer.write_frame_series(series.t[a:b], seq[a:b], segs, [(j, c, n, d[a:b]) for j, c, n, d in joints])
            if progress:
                progress(b / T)
        writer.close()
    except BaseException:
        writer.abort()
        raise


@dataclass
class Report:
    output: str
    method: str
    params: dict
    segments: int
    samples: int
    duration_s: float
    frames: int
    seconds: dict[str, float]
    notes: list[str]

    @property
    def realtime_factor(self) -> float:
        total = sum(self.seconds.values())
        return self.duration_s / total if total > 0 else float("inf")

    def text(self) -> str:
        parts = ", ".join(f"{k} {v:.2f} s" for k, v in self.seconds.items())
        lines = [f"reprocessed {self.segments} segments, {self.samples} samples, {self.duration_s:.1f} s of "
                 f"recording with {self.method} {self.params or ''} → {self.output}",
                 f"  {self.frames} frames; {parts}; {self.realtime_factor:.0f}× real time"]
        lines += [f"  {n}" for n in self.notes]
        return "\n".join(lines)


def run(src: Path, out: Path, *, method: str = "two-stage-ekf", params: dict | None = None,
        calibration: str = "auto", frame_rate_hz: float | None = None,
        body: str | None = None, height_m: float | None = None, copy_raw: bool = True,
        copy_imu: bool = False, progress_factory: Callable[[str], Callable[[float], None]] | None = None) -> Report:
    """Reprocess ``src`` into a new session file ``out`` (must not exist).

    The garbage collector is paused meanwhile: what is made here (the read messages, above all)
    lives until the end, so its ~50 collections a minute of recording found nothing to free and
    cost ~3 % of the time.
    """
    src, out = Path(src), Path(out)
    if out.exists():
        raise FileExistsError(f"{out} exists: choose another output with -o or remove it")
    if out.resolve() == src.resolve():
        raise ValueError("the output must be a new file, not the input")
    collecting = gc.isenabled()
    gc.disable()
    try:
        return _run(src, out, method, params, calibration, frame_rate_hz, body, height_m, copy_raw, copy_imu,
                    progress_factory)
    finally:
        if collecting:
            gc.enable()


def _run(src, out, method, params, calibration, frame_rate_hz, body, height_m, copy_raw, copy_imu,
         progress_factory) -> Report:
    bar = progress_factory or (lambda label: None)
    seconds = {}
    t = time.perf_counter()
    data = load_session(src, frames=False, orientations=False, keep_raw=copy_raw, keep_imu=copy_imu)
    raw_messages = data.raw_messages
    seconds["read"] = time.perf_counter() - t
    if not data.segments:
        raise ValueError(f"{src} holds no raw samples to reprocess")
    t = time.perf_counter()
    est = estimate(data, method, params, progress=bar("estimate"))
    seconds["estimate"] = time.perf_counter() - t
    t = time.perf_counter()
    model = session_model(data.config, est.segments, body, height_m)
    steps, notes = calibrate(data, est, model, calibration)
    notes += magcal_notes(data, est)
    rate = float(frame_rate_hz or data.config.get("frame_rate_hz") or 100.0)
    series = frames(est, model, steps, rate)
    seconds["calibrate+kinematics"] = time.perf_counter() - t
    t = time.perf_counter()
    extra = {"reprocessed_from": src.name,
             "estimator": {"method": method, "params": dict(params or {})},
             "frame_rate_hz": rate, "body_model": model.name, "body": model.to_dict(),
             "calibration_mode": calibration}
    if steps:
        extra["calibration"] = steps[-1].calibration.to_dict()
    write_session(out, data, series, extra, copy_raw=copy_raw, copy_imu=copy_imu, raw_messages=raw_messages,
                  progress=bar("write"))
    seconds["write"] = time.perf_counter() - t
    samples = sum(len(v.t_us) for v in data.segments.values())
    duration = float(series.t[-1] - series.t[0]) if len(series.t) > 1 else 0.0
    return Report(str(out), method, dict(params or {}), len(est.segments), samples, duration, len(series.t),
                  seconds, notes)


# ------------------------------------------------------------------------------------------
# Segment series of a session: recorded frames, else reprocessed (export, analyze)
# ------------------------------------------------------------------------------------------

def segment_series(data: SessionData, preset: str | None = None):
    """``(t (T,), {segment: (T,4)}, model, source)`` of a session's segment orientations.

    From its recorded frames when it has some (``/pose``, or rebuilt from ``/skeleton`` in files
    written offline: ``server.session.load.load_session``), else by reprocessing its raw samples.
    """
    segments = sorted({s for f in data.frames for s in f.get("segments", {})}) or sorted(data.segments)
    model = session_model(data.config, segments, preset)
    if data.frames:
        t = np.array([f["time"] for f in data.frames], dtype=float)
        q = {s: np.tile([1.0, 0.0, 0.0, 0.0], (len(t), 1)) for s in segments if s in model}
        present = {s: np.zeros(len(t), dtype=bool) for s in q}
        for i, f in enumerate(data.frames):
            for s, sp in f.get("segments", {}).items():
                if s in q:
                    q[s][i] = sp["orientation"]
                    present[s][i] = True
        # a segment absent from some frames holds its last known value, and before its first
        # appearance its first known value
        for s, rows in q.items():
            have = present[s]
            if not have.all():
                last = np.maximum.accumulate(np.where(have, np.arange(len(t)), -1))
                last[last < 0] = int(np.flatnonzero(have)[0])
                q[s] = rows[last]
        return t, q, model, "recorded frames"
    if not data.segments:
        raise ValueError(f"{data.path} holds neither skeleton frames nor raw samples")
    est = estimate(data)
    steps, _ = calibrate(data, est, model)
    series = frames(est, model, steps, float(data.config.get("frame_rate_hz") or 100.0))
    return series.t, {s: q for s, q in series.q_segment.items() if s in model}, model, "reprocessed"
