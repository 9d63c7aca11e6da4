"""Session analytics: what a sports scientist reads after a trial, as numbers, CSV and HTML.

Per joint (from the recorded skeleton frames, or — when a session has none, e.g. a file cut
short before the first frame — from an offline reprocessing of its raw samples): range of
motion, min/max, mean and peak angles, mean and peak angular velocity, for every named angle.
Per segment, from the raw samples: samples received vs expected from the sequence numbers
(drops), time gaps, measured rate, and magnetic disturbance flags (field magnitude off the
session's median by more than 15 %, or the dip angle — between gravity and the field — off by
more than 10° while the sensor is near static).

:func:`summary` gives the JSON of ``GET /api/v1/sessions/{id}/analysis`` (no plotting);
:func:`write_report` writes ``report.html`` (PNG plots embedded, matplotlib, Agg backend) plus
``joints.csv`` and ``segments.csv``.  Never modifies the session file; never imports the API.
"""

from __future__ import annotations

import base64
import csv
import html
import io
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from estimators.frames import GRAVITY
from server.session import load
from server.session.store import FileVersionCache

MAG_NORM_TOLERANCE = 0.15
MAG_DIP_TOLERANCE_DEG = 10.0
STATIC_ACC_TOLERANCE = 0.05  # |‖a‖ − g| / g under which the dip check applies
GAP_FACTOR = 3.0             # an interval over 3 nominal periods is a gap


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
    # series for the plots (not in the JSON)
    _t: np.ndarray | None = None
    _angles: dict[str, tuple[list[str], np.ndarray]] | None = None
    _mag: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] | None = None

    def to_dict(self) -> dict[str, Any]:
        d = {k: v for k, v in asdict(self).items() if not k.startswith("_")}
        return d


# ------------------------------------------------------------------------------------------
# Computation
# ------------------------------------------------------------------------------------------

def _runs(flags: np.ndarray) -> int:
    if not len(flags):
        return 0
    f = flags.astype(np.int8)
    return int(np.sum(np.diff(np.concatenate([[0], f])) == 1))


def segment_quality(name: str, seg: load.SegmentData) -> tuple[SegmentQuality, tuple]:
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
        m = seg.mag[ok]
        a = seg.acc[ok]
        norm = np.linalg.norm(m, axis=1)
        ref = float(np.median(norm))
        rel = np.abs(norm - ref) / ref if ref > 0 else np.zeros(len(norm))
        an = np.linalg.norm(a, axis=1)
        cosdip = np.sum(a * m, axis=1) / np.maximum(an * norm, 1e-12)
        dip = np.degrees(np.arccos(np.clip(cosdip, -1, 1)))
        static = np.abs(an - GRAVITY) / GRAVITY < STATIC_ACC_TOLERANCE
        dip_ref = float(np.median(dip[static])) if np.any(static) else float(np.median(dip))
        flags = (rel > MAG_NORM_TOLERANCE) | (static & (np.abs(dip - dip_ref) > MAG_DIP_TOLERANCE_DEG))
        disturbed_pct = float(100.0 * flags.mean())
        episodes = _runs(flags)
        series = (seg.time_s[ok], norm / ref if ref > 0 else norm, flags)
    q = SegmentQuality(name, n, expected, dropped, 100.0 * dropped / expected if expected else 0.0,
                       int(gaps_mask.sum()), longest, rate, seg.bad_batches, mag_present,
                       disturbed_pct, episodes)
    return q, series


def _angles_from_frames(frames: list[dict]) -> tuple[np.ndarray, dict, dict, dict]:
    t = np.array([f["time"] for f in frames], dtype=float)
    names: dict[str, list[str]] = {}
    conventions: dict[str, str] = {}
    for f in frames:
        for j, ja in (f.get("joints") or {}).items():
            if j not in names:
                names[j], conventions[j] = list(ja["names"]), ja.get("convention", "")
    angles = {j: np.full((len(frames), len(n)), np.nan) for j, n in names.items()}
    ok: dict[str, np.ndarray] = {}
    for i, f in enumerate(frames):
        for j, ja in (f.get("joints") or {}).items():
            deg = ja["degrees"]
            if len(deg) == angles[j].shape[1]:
                angles[j][i] = deg
        for s, sp in (f.get("segments") or {}).items():
            if sp.get("status") == "ok":
                ok.setdefault(s, np.zeros(len(frames), bool))[i] = True
    return t, {j: (names[j], angles[j]) for j in names}, conventions, ok


def _only_calibrated(angles: dict, ok: dict[str, np.ndarray], notes: list[str]) -> dict:
    """Keep a joint's angles only on frames where both its segments are ``ok`` (calibrated and
    fresh): before calibration a "joint angle" is meaningless.  A session never calibrated keeps
    everything, with a note."""
    from skeleton import JOINTS

    if not any(v.any() for v in ok.values()):
        notes.append("the suit was never calibrated in this session: joint angles are relative "
                     "sensor orientations, not anatomical angles")
        return angles
    out = {}
    for j, (names, deg) in angles.items():
        joint = JOINTS.get(j)
        if joint is None:
            out[j] = (names, deg)
            continue
        n = len(deg)
        both = ok.get(joint.parent, np.zeros(n, bool)) & ok.get(joint.child, np.zeros(n, bool))
        out[j] = (names, np.where(both[:, None], deg, np.nan))
    return out


def _angle_stats(t: np.ndarray, joint: str, convention: str, names: list[str], deg: np.ndarray) -> list[AngleStats]:
    out = []
    for k, name in enumerate(names):
        v = deg[:, k]
        good = np.isfinite(v)
        if good.sum() < 2:
            continue
        tv, vv = t[good], v[good]
        dt = np.diff(tv)
        vel = np.abs(np.diff(vv)[dt > 0] / dt[dt > 0])
        out.append(AngleStats(joint, name, convention, float(vv.min()), float(vv.max()),
                              float(vv.max() - vv.min()), float(vv.mean()), float(np.abs(vv).max()),
                              float(vel.mean()) if len(vel) else 0.0, float(vel.max()) if len(vel) else 0.0))
    return out


def analyze(path: Path) -> Analysis:
    """Compute the analysis of a session file (complete or truncated)."""
    path = Path(path)
    data = load.load_session(path, frames=True, orientations=False)
    notes: list[str] = []
    if not data.complete:
        notes.append("the file has no summary (interrupted recording): analysed up to its last complete "
                     "chunk; `bodycap sessions recover` makes it a valid file")
    source = "recorded frames"
    frames = [f for f in data.frames if f.get("joints")]
    if frames:
        t, angles, conventions, ok = _angles_from_frames(data.frames)
        n_frames = len(data.frames)
    elif data.segments:
        from server.offline import reprocess
        from server.session.body import session_model

        source = "reprocessed"
        notes.append("no recorded joint angles: computed by reprocessing the raw samples "
                     "(two-stage-ekf, calibration from the recorded events)")
        est = reprocess.estimate(data)
        model = session_model(data.config, est.segments)
        steps, cal_notes = reprocess.calibrate(data, est, model)
        notes += cal_notes
        series = reprocess.frames(est, model, steps, float(data.config.get("frame_rate_hz") or 100.0))
        t = series.t
        angles = {j: (list(a.names), np.asarray(a.degrees)) for j, a in series.joints.items()}
        conventions = {j: a.convention for j, a in series.joints.items()}
        ok = {s: st == "ok" for s, st in series.status.items()}
        n_frames = len(t)
    else:
        t, angles, conventions, ok, n_frames = np.zeros(0), {}, {}, {}, 0
        notes.append("the session holds no raw samples and no frames")
    angles = _only_calibrated(angles, ok, notes)
    ok_counts = {s: int(v.sum()) for s, v in ok.items()}
    joints = []
    for j, (names, deg) in angles.items():
        joints += _angle_stats(t, j, conventions.get(j, ""), names, deg)
    segs, mag_series = [], {}
    for name, seg in sorted(data.segments.items()):
        q, series_m = segment_quality(name, seg)
        if n_frames:
            q.frames_ok_pct = 100.0 * ok_counts.get(name, 0) / n_frames
        segs.append(q)
        if series_m[0] is not None:
            mag_series[name] = series_m
    all_t = [s.time_s for s in data.segments.values() if len(s.time_s)]
    duration = float(max(x[-1] for x in all_t) - min(x[0] for x in all_t)) if all_t else 0.0
    labels = {k: v for k, v in data.metadata.get("bodycap.labels", {}).items() if v}
    return Analysis(path.stem, data.suit, duration, data.complete, source, joints, segs, labels, notes,
                    _t=t, _angles=angles, _mag=mag_series)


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


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode()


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
            ax.set_title(j, fontsize=9)
            ax.set_ylabel("deg", fontsize=8)
            ax.legend(fontsize=7, loc="upper right")
        for ax in list(axes.flat)[len(joints):]:
            ax.axis("off")
        for ax in axes[-1]:
            ax.set_xlabel("time (s)")
        plots.append(("Joint angles", _png(fig)))
        rom = [(f"{s.joint} {s.angle}", s.range_of_motion_deg) for s in a.joints]
        if rom:
            fig, ax = plt.subplots(figsize=(12, max(3, 0.22 * len(rom))))
            ax.barh([r[0] for r in rom], [r[1] for r in rom], color="#4a7ab5")
            ax.set_xlabel("range of motion (deg)")
            ax.invert_yaxis()
            ax.tick_params(axis="y", labelsize=7)
            plots.append(("Range of motion", _png(fig)))
    if a._mag:
        fig, ax = plt.subplots(figsize=(12, 3.5))
        t0 = min(v[0][0] for v in a._mag.values())
        for name, (t, rel, flags) in sorted(a._mag.items()):
            line, = ax.plot(t - t0, rel, lw=0.6, label=name)
            if flags.any():
                ax.plot((t - t0)[flags], rel[flags], ".", ms=2, color=line.get_color())
        ax.axhspan(1 - MAG_NORM_TOLERANCE, 1 + MAG_NORM_TOLERANCE, color="0.9", zorder=0)
        ax.set_xlabel("time (s)")
        ax.set_ylabel("|mag| / median")
        ax.legend(fontsize=6, ncol=5)
        plots.append(("Magnetic field magnitude (dots: disturbance flags; band: ±15 %)", _png(fig)))
    if a.segments:
        fig, ax = plt.subplots(figsize=(12, 3))
        names = [s.segment for s in a.segments]
        ax.bar(names, [s.dropped_pct for s in a.segments], color="#c0504d", label="dropped %")
        ax.bar(names, [s.mag_disturbed_pct for s in a.segments], bottom=[s.dropped_pct for s in a.segments],
               color="#f0ad4e", label="mag disturbed %")
        ax.set_ylabel("% of samples")
        ax.legend(fontsize=8)
        ax.tick_params(axis="x", rotation=45, labelsize=8)
        plots.append(("Data quality per segment", _png(fig)))
    return plots


def _table(rows, cls) -> str:
    names = list(cls.__dataclass_fields__)
    head = "".join(f"<th>{html.escape(n)}</th>" for n in names)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(_cell(getattr(r, n))))}</td>" for n in names) + "</tr>"
                   for r in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def write_report(path: Path, out_dir: Path | None = None) -> dict[str, Path]:
    """``report.html``, ``joints.csv``, ``segments.csv`` in ``out_dir`` (default ``<stem>_analysis``)."""
    path = Path(path)
    out_dir = Path(out_dir) if out_dir else path.with_name(f"{path.stem}_analysis")
    out_dir.mkdir(parents=True, exist_ok=True)
    a = analyze(path)
    joints_csv, segments_csv = write_csv(a, out_dir)
    plots = _plots(a)
    labels = ", ".join(f"{k}: {html.escape(v)}" for k, v in a.labels.items()) or "—"
    notes = "".join(f"<li>{html.escape(n)}</li>" for n in a.notes)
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
<h2>Joints</h2>{_table(a.joints, AngleStats)}
<h2>Segments: data quality</h2>{_table(a.segments, SegmentQuality)}
<p>Drops: samples missing from the sequence numbers. Gaps: intervals over {GAP_FACTOR:g} sample periods.
Magnetic disturbance: |field| off the median by more than {MAG_NORM_TOLERANCE:.0%}, or dip angle off by more
than {MAG_DIP_TOLERANCE_DEG:g}° while near static.</p>
<h2>Plots</h2>{figures}
</body></html>"""
    report = out_dir / "report.html"
    report.write_text(page, encoding="utf-8")
    return {"html": report, "joints_csv": joints_csv, "segments_csv": segments_csv}
