"""Session analytics: what a sports scientist reads after a trial, as numbers, CSV and HTML.

**Joints** are computed on a uniform frame series (``t_k = t_0 + k / rate``).  Frames already on
the grid (files written offline, recordings of the uniform series) are used as recorded.
Irregular recorded frames (a live recording whose frame thread ran late) are rebuilt on the
grid from the raw samples when the file has those of every segment they show (the live filter
re-run on the node-clock times, with the recorded calibrations: see :func:`_series` for why),
else resampled per segment between their own times by
:func:`server.offline.export.series_from_frames` (slerp between the frames where the segment
had data, exact repeats of the previous value dropped).  A session without frames (a file cut
before the first one) is reprocessed onto the grid.  Either way a grid time in a hole of more
than ``server.offline.export.BRIDGE_S`` without new data carries ``stale``/``missing``, never a
held copy as data, and the report says how the series was made and from what: frame count,
interval p50/p99/max, rows repeating the previous one, frame gaps.  Statistics start at the
first calibrated frame and use only grid frames where both segments of the joint are ``ok``;
per named angle: range of motion, min/max, mean and peak angle, mean and peak |angular
velocity| from differences between consecutive grid frames.

**Segments**, from the raw samples: samples received vs expected from the sequence numbers
(drops), time gaps, measured rate, grid frames ``ok`` and frame gaps (runs of grid frames
without data), and magnetic disturbance (:func:`server.offline.magnetic.magnetic_disturbance`).
**Markers** (``server.offline.markers``): listed, and drawn on the time plots.

:func:`summary` gives the JSON of ``GET /api/v1/sessions/{id}/analysis`` (no plotting);
:func:`write_report` writes ``report.html`` (PNG plots embedded, matplotlib, Agg backend) plus
``joints.csv`` and ``segments.csv``.  Never modifies the session file; never imports the API.
"""

from __future__ import annotations

import csv
import html
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from server.offline.magnetic import (MAG_DIP_MAX_RATE, MAG_DIP_TOLERANCE_DEG, MAG_NORM_TOLERANCE,
                                     magnetic_disturbance, sensor_ups)
from server.offline import figures, gait_report, markers
from server.session import load
from server.session.store import FileVersionCache

GAP_FACTOR = 3.0               # an interval over 3 nominal periods is a gap
UNIFORM_TOLERANCE_S = 5e-6     # frame intervals within this of 1/rate: already a uniform grid


@dataclass
class AngleStats:
    joint: str
    angle: str
    convention: str
    min_deg: float
    max_deg: float
    range_of_motion_deg: float
    mean_deg: float
    peak_abs_deg: float
    mean_abs_velocity_dps: float
    peak_abs_velocity_dps: float


@dataclass
class SegmentQuality:
    segment: str
    samples: int
    expected: int
    dropped: int
    dropped_pct: float
    gaps: int
    longest_gap_s: float
    rate_hz: float
    bad_batches: int
    mag_present: bool
    mag_disturbed_pct: float
    mag_episodes: int
    frames_ok_pct: float | None = None
    frame_gaps: int | None = None           # runs of grid frames without data (stale) after the first data
    longest_frame_gap_s: float | None = None


@dataclass
class FrameSeries:
    """How the frame series the joints were computed on was made."""

    recorded_frames: int
    grid_frames: int
    rate_hz: float
    resampled: bool
    interval_p50_ms: float | None = None
    interval_p99_ms: float | None = None
    interval_max_ms: float | None = None
    repeated_rows: int = 0                  # recorded frames whose segments equal the previous frame's
    frame_gaps: int = 0                     # recorded frame intervals over GAP_FACTOR frame periods
    longest_frame_gap_s: float = 0.0
    first_calibrated_s: float | None = None  # time of the first calibrated grid frame from the first frame
    from_raw: bool = False                  # irregular frames: the grid rebuilt from the raw samples

    def describe(self) -> str:
        if self.recorded_frames == 0:
            return f"no recorded frames: the raw samples were reprocessed onto a uniform {self.rate_hz:g} Hz grid"
        gaps = (f"; {self.frame_gaps} frame gap(s) over {GAP_FACTOR:g} frame periods, the longest "
                f"{self.longest_frame_gap_s:.3f} s" if self.frame_gaps else "; no frame gaps")
        if not self.resampled:
            return f"{self.recorded_frames} recorded frames already on a uniform {self.rate_hz:g} Hz grid: used as recorded{gaps}"
        how = ("from the raw samples (the live filter re-run on their node-clock times: the recorded "
               "orientations, with the recorded calibrations), as the recorded frames are irregular"
               if self.from_raw else "from the recorded frames (slerp between their times), which are irregular")
        return (f"resampled onto a uniform {self.rate_hz:g} Hz grid ({self.grid_frames} frames) {how}: "
                f"{self.recorded_frames} frames, intervals p50 {self.interval_p50_ms:.2f} ms, p99 "
                f"{self.interval_p99_ms:.2f} ms, max {self.interval_max_ms:.1f} ms; {self.repeated_rows} rows "
                f"({100.0 * self.repeated_rows / max(1, self.recorded_frames):.1f} %) repeating the previous one{gaps}")


@dataclass
class Analysis:
    session: str
    suit: str
    duration_s: float
    complete_file: bool
    source: str                     # "recorded frames" | "reprocessed"
    joints: list[AngleStats]
    segments: list[SegmentQuality]
    labels: dict[str, str] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    frames: FrameSeries | None = None
    conventions: dict[str, str] = field(default_factory=dict)  # joint → its angle convention
    gait: dict[str, Any] | None = None  # server.offline.gait_report.gait_section
    body_model: str | None = None   # the recorded body model preset
    markers: list[dict[str, Any]] = field(default_factory=list)  # server.offline.markers.session_markers
    # series for the plots (not in the JSON)
    _t: np.ndarray | None = None
    _angles: dict[str, tuple[list[str], np.ndarray]] | None = None
    _mag: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] | None = None
    _gait_plot: dict[str, Any] | None = None
    _marker_t: list[float] = field(default_factory=list)  # the markers' absolute times

    def to_dict(self) -> dict[str, Any]:
        return {k: v for k, v in asdict(self).items() if not k.startswith("_")}


# ------------------------------------------------------------------------------------------
# Raw samples: drops, gaps, magnetic disturbance
# ------------------------------------------------------------------------------------------

def _runs(flags: np.ndarray) -> int:
    if not len(flags):
        return 0
    f = flags.astype(np.int8)
    return int(np.sum(np.diff(np.concatenate([[0], f])) == 1))


def segment_quality(name: str, seg: load.SegmentData, up: np.ndarray | None = None,
                    rate_hz: float | None = None) -> tuple[SegmentQuality, tuple]:
    n = len(seg.t_us)
    if n == 0:
        return SegmentQuality(name, 0, 0, 0, 0.0, 0, 0.0, 0.0, seg.bad_batches, False, 0.0, 0), (None, None, None)
    seq = np.sort(seg.seq)
    expected = int(seq[-1] - seq[0] + 1)
    unique = int(len(np.unique(seq)))
    dropped = max(0, expected - unique)
    dt = np.diff(seg.t_us) * 1e-6
    period = float(np.median(dt)) if len(dt) else 0.0
    gaps_mask = dt > GAP_FACTOR * period if period > 0 else np.zeros(0, bool)
    longest = float(dt[gaps_mask].max()) if np.any(gaps_mask) else 0.0
    span = (seg.t_us[-1] - seg.t_us[0]) * 1e-6
    rate = float((n - 1) / span) if span > 0 else 0.0
    mag_present = bool(np.isfinite(seg.mag).all(axis=1).any())
    disturbed_pct, episodes, series = 0.0, 0, (None, None, None)
    if mag_present:
        ok = np.isfinite(seg.mag).all(axis=1)
        flags, rel = magnetic_disturbance(seg.gyr, seg.acc, seg.mag, rate_hz or (1.0 / period if period > 0 else 100.0), up)
        disturbed_pct = float(100.0 * flags[ok].mean())
        episodes = _runs(flags[ok])
        series = (seg.time_s[ok], rel[ok], flags[ok])
    q = SegmentQuality(name, n, expected, dropped, 100.0 * dropped / expected if expected else 0.0,
                       int(gaps_mask.sum()), longest, rate, seg.bad_batches, mag_present,
                       disturbed_pct, episodes)
    return q, series


# ------------------------------------------------------------------------------------------
# Frames: the uniform series and the joint statistics on it
# ------------------------------------------------------------------------------------------

def frame_irregularity(frames: list[dict], rate_hz: float) -> FrameSeries:
    """What the recorded frames are as a time series: intervals, repeats, gaps, and whether they
    already sit on the ``rate_hz`` grid (then they need no resampling)."""
    t = np.array([f["time"] for f in frames], dtype=float)
    n = len(t)
    info = FrameSeries(recorded_frames=n, grid_frames=n, rate_hz=rate_hz, resampled=False)
    if n < 2:
        return info
    dt = np.diff(t)
    info.interval_p50_ms, info.interval_p99_ms, info.interval_max_ms = (
        float(v) * 1e3 for v in np.percentile(dt, [50, 99, 100]))
    info.repeated_rows = sum(1 for k in range(1, n) if frames[k].get("segments") == frames[k - 1].get("segments")
                             and _claims_data(frames[k]))
    gaps = dt > GAP_FACTOR / rate_hz
    info.frame_gaps = int(gaps.sum())
    info.longest_frame_gap_s = float(dt[gaps].max()) if gaps.any() else 0.0
    info.resampled = bool(np.any(np.abs(dt - 1.0 / rate_hz) > UNIFORM_TOLERANCE_S) or info.repeated_rows)
    return info


def _claims_data(frame: dict) -> bool:
    """A frame in which some segment's status says it shows data (a repeat of such a frame is
    not explained by a status)."""
    return any(sp.get("status", "ok") in ("ok", "uncalibrated") for sp in (frame.get("segments") or {}).values())


def _stale_runs(t: np.ndarray, status: np.ndarray) -> tuple[int, float]:
    """Runs of grid frames without data after the segment's first data: (count, longest s)."""
    data = np.isin(status, ("ok", "uncalibrated"))
    if not data.any():
        return 0, 0.0
    first, last = np.flatnonzero(data)[[0, -1]]
    hole = ~data[first:last + 1]
    if not hole.any():
        return 0, 0.0
    edges = np.diff(np.concatenate([[0], hole.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    period = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    return len(starts), float((ends - starts).max()) * period


def _joint_angles(series, notes: list[str]) -> tuple[dict, dict[str, str], int]:
    """Joint angles on the grid where both segments are ``ok`` (or, in a session never
    calibrated, where both have data, with a note); returns (angles, conventions, first row)."""
    import skeleton
    from skeleton.kinematics import model_joints

    status = series.status
    calibrated = any(np.any(st == "ok") for st in status.values())
    good = ("ok",) if calibrated else ("ok", "uncalibrated")
    if not calibrated:
        notes.append("the suit was never calibrated in this session: joint angles are relative "
                     "sensor orientations, not anatomical angles")
    ok_any = np.zeros(len(series.t), dtype=bool)
    for st in status.values():
        ok_any |= np.isin(st, good)
    first = int(np.flatnonzero(ok_any)[0]) if ok_any.any() else len(series.t)
    angles = skeleton.joint_angles(series.model, series.q)
    joints = {j.name: j for j in model_joints(series.model)}
    out, conventions = {}, {}
    for name, a in angles.items():
        j = joints.get(name)
        deg = np.array(a.degrees, dtype=float)
        if j is not None and j.parent in status and j.child in status:
            both = np.isin(status[j.parent], good) & np.isin(status[j.child], good)
            deg[~both] = np.nan
        out[name] = (list(a.names), deg[first:])
        conventions[name] = a.convention
    return out, conventions, first


def _angle_stats(rate_hz: float, joint: str, convention: str, names: list[str], deg: np.ndarray) -> list[AngleStats]:
    out = []
    for k, name in enumerate(names):
        v = deg[:, k]
        good = np.isfinite(v)
        if good.sum() < 2:
            continue
        vv = v[good]
        step = np.diff(v)  # consecutive grid frames: NaN where either is not ok
        vel = np.abs(step[np.isfinite(step)]) * rate_hz
        out.append(AngleStats(joint, name, convention, float(vv.min()), float(vv.max()),
                              float(vv.max() - vv.min()), float(vv.mean()), float(np.abs(vv).max()),
                              float(vel.mean()) if len(vel) else 0.0, float(vel.max()) if len(vel) else 0.0))
    return out


def analysis_series(data, notes: list[str], body: str | None = None):
    """``(series, source, FrameSeries)`` of the session (series None when it has no usable frames).

    Frames on the grid are used as recorded.  Irregular frames of a file with raw samples (a
    live recording made before frames were recorded on a grid) are rebuilt from the raw samples
    instead: a live frame shows the newest filter output, whose sample time the frame does not
    carry, so slerping between the frames' own times leaves their timing jitter in every
    velocity (on a loaded machine twice to three times the true peaks); the live filter re-run
    on the node-clock times gives the recorded orientations themselves, with the recorded
    calibrations.  Irregular frames without raw samples of every segment they show are resampled
    between their own times.  The rate is the recorded ``frame_rate_hz``, else the median frame
    interval's (``server.offline.export.sensible_rate``).
    """
    from server.offline import export

    rate = float(data.config.get("frame_rate_hz") or 100.0)
    if data.frames:
        if not data.config.get("frame_rate_hz") and len(data.frames) > 1:
            rate = export.sensible_rate(float(np.median(np.diff([f["time"] for f in data.frames]))))
        info = frame_irregularity(data.frames, rate)
        shown = {s for f in data.frames for s in (f.get("segments") or {})}
        if info.resampled and data.segments and shown <= set(data.segments):
            series = _raw_series(data, notes, recorded_calibration=True, body=body)
            info.grid_frames = len(series.t)
            info.from_raw = True
            return series, "reprocessed", info
        try:
            series = export.series_from_frames(data, body)
        except export.ExportError as err:
            notes.append(f"no joint statistics: {err}")
            return None, "recorded frames", info
        if not info.resampled:  # already the grid: the recorded values themselves
            series = _as_recorded(data.frames, series)
        else:
            for s in series.status:
                series.status[s] = _mark_holes(series.t, _new_data_times(data.frames, s), series.status[s],
                                               series.rate_hz)
        info.grid_frames = len(series.t)
        return series, "recorded frames", info
    if data.segments:
        notes.append("no recorded frames: joint angles computed by reprocessing the raw samples "
                     "(two-stage-ekf, calibration from the recorded events)")
        try:
            series = _raw_series(data, notes, recorded_calibration=False, body=body)
        except ValueError as err:
            notes.append(f"no joint statistics: {err}")
            return None, "reprocessed", FrameSeries(0, 0, rate, True)
        return series, "reprocessed", FrameSeries(0, len(series.t), series.rate_hz, True)
    notes.append("the session holds no raw samples and no frames")
    return None, "recorded frames", FrameSeries(0, 0, rate, False)


@dataclass
class _Series:
    t: np.ndarray
    q: dict[str, np.ndarray]
    status: dict[str, np.ndarray]
    model: Any
    rate_hz: float


def _raw_series(data, notes: list[str], *, recorded_calibration: bool, body: str | None = None) -> _Series:
    """The raw samples through the live filter onto the grid; calibrations: the recorded
    documents (``recorded_calibration``, when the session has them), else recomputed from the
    recorded events' windows (``server.offline.reprocess.calibrate``)."""
    from server.offline import reprocess
    from server.session.body import session_model

    rate = float(data.config.get("frame_rate_hz") or 100.0)
    est = reprocess.estimate(data)
    model = session_model(data.config, est.segments, body)
    steps: list = []
    if recorded_calibration:
        steps, cal_notes = reprocess.calibrate(data, est, model, mode="recorded")
    if not steps:
        steps, cal_notes = reprocess.calibrate(data, est, model)
    notes += cal_notes
    fs = reprocess.frames(est, model, steps, rate)
    q = {s: v for s, v in fs.q_segment.items() if s in model}
    status = {s: _mark_holes(fs.t, est.t[s], np.asarray(fs.status[s], dtype=object), rate) for s in q}
    return _Series(fs.t, q, status, model, rate)


def _mark_holes(grid: np.ndarray, data_t: np.ndarray, status: np.ndarray, rate_hz: float) -> np.ndarray:
    """``status`` with ``stale`` at the grid times inside a hole of more than
    ``server.offline.export.BRIDGE_S`` between the times ``data_t`` at which the segment had new
    data (not within half a frame of either side): a value there would be a copy or an
    interpolation over the hole, not data."""
    from server.offline.export import BRIDGE_S

    st = status.copy()
    if len(data_t) == 0:
        return st
    i = np.searchsorted(data_t, grid, side="right")
    prev = np.where(i > 0, data_t[np.maximum(i - 1, 0)], -np.inf)
    nxt = np.where(i < len(data_t), data_t[np.minimum(i, len(data_t) - 1)], np.inf)
    near = np.minimum(grid - prev, nxt - grid) <= 0.5 / rate_hz + 1e-9
    st[((nxt - prev) > BRIDGE_S) & ~near & (grid > data_t[0]) & (grid < data_t[-1])] = "stale"
    return st


def _new_data_times(frames: list[dict], segment: str) -> np.ndarray:
    """Times of the frames in which ``segment`` showed a new value with a data status (exact
    repeats of the previous value held an old filter output)."""
    out, last = [], None
    for f in frames:
        sp = (f.get("segments") or {}).get(segment)
        if sp is None or sp.get("status", "ok") not in ("ok", "uncalibrated"):
            continue
        q = sp.get("orientation")
        if q != last:
            out.append(f["time"])
            last = q
    return np.array(sorted(out), dtype=float)


def _as_recorded(frames: list[dict], series):
    """``series`` with the recorded orientations and statuses of frames already on its grid."""
    n = len(frames)
    if n != len(series.t):
        return series
    for s in series.q:
        q = np.full((n, 4), np.nan)
        st = np.full(n, "missing", dtype=object)
        for k, f in enumerate(frames):
            sp = f.get("segments", {}).get(s)
            if sp is not None:
                q[k] = sp["orientation"]
                st[k] = sp.get("status", "ok")
        series.q[s], series.status[s] = q, st
    return series


def analyze(path: Path, body: str | None = None) -> Analysis:
    """Compute the analysis of a session file (complete or truncated); ``body``: a preset or an
    anthropometry file over the recorded body model (``server.session.body.session_model``)."""
    path = Path(path)
    data = load.load_session(path, frames=True, orientations=False)
    notes: list[str] = []
    if not data.complete:
        notes.append("the file has no summary (interrupted recording): analysed up to its last complete "
                     "chunk; `bodycap sessions recover` makes it a valid file")
    series, source, info = analysis_series(data, notes, body)
    joints: list[AngleStats] = []
    angles: dict = {}
    conventions: dict[str, str] = {}
    t = np.zeros(0)
    if series is not None and len(series.t):
        angles, conventions, first = _joint_angles(series, notes)
        t = series.t[first:]
        if first < len(series.t):
            info.first_calibrated_s = float(series.t[first] - series.t[0])
        for j, (names, deg) in angles.items():
            joints += _angle_stats(series.rate_hz, j, conventions.get(j, ""), names, deg)
    notes.insert(0, "frames: " + info.describe())
    ups, rate = sensor_ups(data.segments)
    order = list(getattr(series.model, "anatomical_order", ())) if series is not None else []
    names = [s for s in order if s in data.segments] + sorted(s for s in data.segments if s not in order)
    segs, mag_series = [], {}
    for name in names:
        q, series_m = segment_quality(name, data.segments[name], ups.get(name), rate)
        if series is not None and name in series.status and len(series.t):
            st = series.status[name]
            q.frames_ok_pct = 100.0 * float(np.mean(st == "ok"))
            q.frame_gaps, q.longest_frame_gap_s = _stale_runs(series.t, st)
        elif series is not None and len(series.t):
            q.frames_ok_pct = 0.0
        segs.append(q)
        if series_m[0] is not None:
            mag_series[name] = series_m
    all_t = [s.time_s for s in data.segments.values() if len(s.time_s)]
    duration = float(max(x[-1] for x in all_t) - min(x[0] for x in all_t)) if all_t else 0.0
    labels = {k: v for k, v in data.metadata.get("bodycap.labels", {}).items() if v}
    gait, gait_plot = gait_report.gait_section(data, series, angles, t)
    first_t = float(series.t[0]) if series is not None and len(series.t) else min((x[0] for x in all_t), default=None)
    marks, marker_t, marker_notes = markers.session_markers(data.events, first_t)
    return Analysis(path.stem, data.suit, duration, data.complete, source, joints, segs, labels, notes + marker_notes,
                    info, conventions, gait, str(data.config.get("body_model") or "") or None, marks,
                    _t=t, _angles=angles, _mag=mag_series, _gait_plot=gait_plot, _marker_t=marker_t)


_summary_cache = FileVersionCache()


def summary(path: Path) -> dict[str, Any]:
    """The analysis as JSON-able dict, cached per file version (size, mtime)."""
    return _summary_cache.get(path, lambda p, _size: analyze(p).to_dict())


# ------------------------------------------------------------------------------------------
# Report
# ------------------------------------------------------------------------------------------

def write_csv(analysis: Analysis, out_dir: Path) -> tuple[Path, Path]:
    out_dir = Path(out_dir)
    joints_csv, segments_csv = out_dir / "joints.csv", out_dir / "segments.csv"
    for target, rows, cls in ((joints_csv, analysis.joints, AngleStats), (segments_csv, analysis.segments, SegmentQuality)):
        with open(target, "w", newline="", encoding="utf-8") as f:
            w = csv.writer(f)
            names = list(cls.__dataclass_fields__)
            w.writerow(names)
            for r in rows:
                w.writerow([_cell(getattr(r, n)) for n in names])
    return joints_csv, segments_csv


def _cell(v):
    if isinstance(v, float):
        return f"{v:.4g}"
    return v


def _plots(a: Analysis) -> list[tuple[str, str]]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plots = []
    if a._angles:
        joints = sorted(a._angles)
        cols = 2
        rows = (len(joints) + 1) // cols
        fig, axes = plt.subplots(rows, cols, figsize=(12, 2.4 * rows), sharex=True, squeeze=False)
        t = a._t - a._t[0] if len(a._t) else a._t
        for ax, j in zip(axes.flat, joints):
            names, deg = a._angles[j]
            for k, n in enumerate(names):
                ax.plot(t, deg[:, k], lw=0.8, label=n)
            markers.draw(ax, a._marker_t, a.markers, float(a._t[0]) if len(a._t) else 0.0)
            ax.set_title(j, fontsize=9)
            ax.set_ylabel("deg", fontsize=8)
            ax.legend(fontsize=7, loc="upper right")
        for ax in list(axes.flat)[len(joints):]:
            ax.axis("off")
        for ax in axes[-1]:
            ax.set_xlabel("time (s)")
        plots.append(("Joint angles" + (" (dashed: markers)" if a.markers else ""), figures.png(fig)))
        rom = [(f"{s.joint} {s.angle}", s.range_of_motion_deg) for s in a.joints]
        if rom:
            fig, ax = plt.subplots(figsize=(12, max(3, 0.22 * len(rom))))
            ax.barh([r[0] for r in rom], [r[1] for r in rom], color="#4a7ab5")
            ax.set_xlabel("range of motion (deg)")
            ax.invert_yaxis()
            ax.tick_params(axis="y", labelsize=7)
            plots.append(("Range of motion", figures.png(fig)))
    if a._mag:
        fig, ax = plt.subplots(figsize=(12, 3.5))
        t0 = min(v[0][0] for v in a._mag.values())
        for name, (t, rel, flags) in sorted(a._mag.items()):
            line, = ax.plot(t - t0, rel, lw=0.6, label=name)
            if flags.any():
                ax.plot((t - t0)[flags], rel[flags], ".", ms=2, color=line.get_color())
        ax.axhspan(1 - MAG_NORM_TOLERANCE, 1 + MAG_NORM_TOLERANCE, color="0.9", zorder=0)
        markers.draw(ax, a._marker_t, a.markers, t0)
        ax.set_xlabel("time (s)")
        ax.set_ylabel("|mag| / median")
        ax.legend(fontsize=6, ncol=5)
        plots.append((f"Magnetic field magnitude (dots: disturbance flags; band: ±{MAG_NORM_TOLERANCE:.0%})", figures.png(fig)))
    if a.segments:
        fig, ax = plt.subplots(figsize=(12, 3))
        names = [s.segment for s in a.segments]
        ax.bar(names, [s.dropped_pct for s in a.segments], color="#c0504d", label="dropped %")
        ax.bar(names, [s.mag_disturbed_pct for s in a.segments], bottom=[s.dropped_pct for s in a.segments],
               color="#f0ad4e", label="mag disturbed %")
        ax.set_ylabel("% of samples")
        ax.legend(fontsize=8)
        ax.tick_params(axis="x", rotation=45, labelsize=8)
        plots.append(("Data quality per segment", figures.png(fig)))
    return plots


def _table(rows, cls, skip: tuple[str, ...] = ()) -> str:
    names = [n for n in cls.__dataclass_fields__ if n not in skip]
    head = "".join(f"<th>{html.escape(n)}</th>" for n in names)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(_cell(getattr(r, n))))}</td>" for n in names) + "</tr>"
                   for r in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def write_report(path: Path, out_dir: Path | None = None, body: str | None = None) -> dict[str, Path]:
    """``report.html``, ``joints.csv``, ``segments.csv`` in ``out_dir`` (default ``<stem>_analysis``)."""
    path = Path(path)
    out_dir = Path(out_dir) if out_dir else path.with_name(f"{path.stem}_analysis")
    out_dir.mkdir(parents=True, exist_ok=True)
    a = analyze(path, body)
    joints_csv, segments_csv = write_csv(a, out_dir)
    gait_csv, gait_html = gait_report.write_csv(a.gait or {}, out_dir), gait_report.html_section(a.gait or {}, gait_report.plots(a))
    plots = _plots(a)
    labels = ", ".join(f"{k}: {html.escape(v)}" for k, v in a.labels.items()) or "—"
    notes = "".join(f"<li>{html.escape(n)}</li>" for n in a.notes if not n.startswith("frames: "))
    first_cal = (f" ({a.frames.first_calibrated_s:.2f} s after the first frame)"
                 if a.frames is not None and a.frames.first_calibrated_s else "")
    by_convention: dict[str, list[str]] = {}
    for joint, convention in a.conventions.items():
        by_convention.setdefault(convention, []).append(joint)
    conventions = "<ul>" + "".join(f"<li>{html.escape(c or 'unnamed')}: {html.escape(', '.join(js))}</li>"
                                   for c, js in by_convention.items()) + "</ul>"
    figures = "".join(f"<h3>{html.escape(title)}</h3><img alt='{html.escape(title)}' src='data:image/png;base64,{png}'>"
                      for title, png in plots)
    page = f"""<!doctype html><html lang="en"><head><meta charset="utf-8">
<title>bodycap analysis — {html.escape(a.session)}</title>
<style>body{{font-family:sans-serif;margin:2em;max-width:1300px}}table{{border-collapse:collapse;font-size:12px}}
td,th{{border:1px solid #ccc;padding:2px 6px;text-align:right}}th{{background:#eee}}img{{max-width:100%}}</style>
</head><body>
<h1>Session {html.escape(a.session)}</h1>
<p>Suit <b>{html.escape(a.suit)}</b> · duration {a.duration_s:.1f} s · labels {labels} ·
angles from {html.escape(a.source)} · file {'complete' if a.complete_file else 'truncated'}</p>
<ul>{notes}</ul>
<h2>Frames</h2><p>{html.escape(a.frames.describe() if a.frames else "no frames")}.
Joint statistics start at the first calibrated frame{first_cal} and use only frames where both segments of
the joint are ok; angular velocity from consecutive frames of the uniform series.</p>
<h2>Joints</h2>{_table(a.joints, AngleStats, skip=("convention",))}
<h3>Angle conventions</h3>{conventions}
<h2>Segments: data quality</h2>{_table(a.segments, SegmentQuality)}
<p>Drops: samples missing from the sequence numbers. Gaps: intervals over {GAP_FACTOR:g} sample periods.
Frame gaps: runs of frames of the uniform series in which the segment had no data.
Magnetic disturbance: |field| off the session median by more than {MAG_NORM_TOLERANCE:.0%}, or, while the sensor
turns slower than {MAG_DIP_MAX_RATE:g} rad/s, the dip angle (field vs the horizontal plane of the filter's
gyroscope + accelerometer inclination) off its median by more than {MAG_DIP_TOLERANCE_DEG:g}°.</p>
<h2>Markers</h2>{markers.html_table(a.markers, "Times in seconds from the first frame. ")}
{gait_html}
<h2>Plots</h2>{figures}
</body></html>"""
    report = out_dir / "report.html"
    report.write_text(page, encoding="utf-8")
    return {"html": report, "joints_csv": joints_csv, "segments_csv": segments_csv} | {p.stem + "_csv": p for p in gait_csv}
