"""Session exports: a session's segment orientations as BVH, CSV, OpenSim ``.sto`` or C3D.

Every export is built from one uniform frame series (docs/skeleton.md, "Exports"), made from the
recorded frames read as arrays (``server.session.load.load_frame_series``; :func:`series_from_frames`
also takes ``load_session``'s frame documents):

- **Grid.** ``t_k = t_0 + k / rate``, ``t_0`` the first frame, ``rate`` the recorded
  ``frame_rate_hz`` of the session's config, else the median frame interval rounded to a usual
  rate (:func:`sensible_rate`).  Recorded frames are resampled onto it per segment: only frames
  where the segment had data (``ok``/``uncalibrated``) count, exact repeats of the previous value
  (frames that held an old filter output) are dropped, and the grid value is the slerp between
  the recorded frames around it, or the one before where they differ in status or calibration
  (so statuses change at the grid time after the recorded change, for every segment alike).
  A grid time inside a hole of more than :data:`BRIDGE_S` without new data (repeats are copies)
  is ``stale`` (before the segment's first data: ``missing``), its value held, never presented
  as data.  A session
  without frames (a recovered file cut early) is reprocessed from its raw samples, which gives
  the grid directly.  The header or metadata of each file says which.
- **Rows.** From the first calibrated frame (any segment ``ok``) on, unless
  ``include_uncalibrated``; a ``.sto`` starts with the N-pose window the first calibration used
  (calibrated with that calibration), which is what OpenSense's IMU placer takes as its pose.
- **Status.** Per frame and segment: columns in CSV, analog channels in C3D, a companion
  ``<stem>.status.csv`` beside ``.sto`` and BVH (neither can hold text per frame).
- **Markers** (``marker`` events: API, viewer, sync input).  C3D: one ``EVENT`` each, labelled with
  the marker's label (other events keep their kind as label).  CSV: a last ``marker`` column
  (written when the session holds markers) with the label at the row nearest the marker time,
  empty elsewhere (markers at one row joined by ``; ``); a marker more than half a frame outside
  the exported rows is left out and the metadata says how many.
- **Bad input** raises :class:`ExportError` with what is missing: no frames and no raw samples,
  no calibration ever (unless ``include_uncalibrated``), fewer than two segments with data for a
  skeleton format (BVH, C3D), frame times that step back (a server clock step).

Segments are listed in the body model's anatomical order.  This module reads a session and
calls the skeleton package's writers; it never talks to zenoh or imports the API.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from estimators import quaternion as quat

FORMATS = ("bvh", "csv", "sto", "c3d")
BRIDGE_S = 0.5            # longest interval without data that is interpolated (the live stale_after_s)
MAX_FORWARD_JUMP_S = 600  # a forward jump of the frame times longer than this is taken for a clock step
USUAL_RATES = (10, 20, 24, 25, 30, 40, 48, 50, 60, 90, 100, 120, 125, 200, 240, 250, 400, 500, 1000)
DATA = ("ok", "uncalibrated")

QUATERNION_FRAME = ("segment-to-world unit quaternions w,x,y,z (they rotate segment-frame vectors into the world); "
                    "status ok: world = the body heading frame of the calibration in force (x forward, y left, "
                    "z up: earth ENU turned about z by the calibration heading), segment frames x anterior, y left, "
                    "z up in the N-pose; status uncalibrated: the sensor-to-earth (ENU) orientation of the sensor")
STATUS_MEANING = ("ok = calibrated and fresh; uncalibrated = sensor orientation, no calibration yet; "
                  "stale = no data within the bridged gap (value held, not data); missing = no data yet")


class ExportError(ValueError):
    """The session cannot give this export; the message says what is missing."""


@dataclass
class Series:
    """A session's segment orientations on a uniform grid."""

    t: np.ndarray                          # (T,) server time, s
    q: dict[str, np.ndarray]               # segment → (T, 4), anatomical order
    status: dict[str, np.ndarray]          # segment → (T,) status names
    rate_hz: float
    model: object                          # skeleton.BodyModel
    source: str                            # "recorded frames" | "reprocessed"
    resampled: str                         # how the grid was made (goes into the metadata)
    calibrations: list = field(default_factory=list)   # (time_s, window_s, Calibration | None)
    events: list = field(default_factory=list)         # (time_s, kind, description)
    no_data: list = field(default_factory=list)        # model segments never seen
    q_sensor: dict | None = None           # reprocessed: sensor orientations (the calibration window's rows)
    suit: str = ""
    complete: bool = True                  # False: a truncated (recovered) file
    markers: list = field(default_factory=list)        # (time_s, label, source) of the marker events


@dataclass
class ExportReport:
    frames: int
    source: str
    files: list[Path]
    notes: list[str]


# ------------------------------------------------------------------------------------------
# The uniform series
# ------------------------------------------------------------------------------------------

def sensible_rate(median_interval_s: float) -> float:
    """The usual frame rate within 2 % of ``1 / median_interval_s``, else that rate rounded to 1 Hz."""
    raw = 1.0 / median_interval_s
    best = min(USUAL_RATES, key=lambda r: abs(r - raw))
    return float(best) if abs(best - raw) <= 0.02 * best else float(max(1, round(raw)))


def _events(data) -> list[tuple[float, str, str]]:
    out = []
    for ev in data.events:
        desc = ", ".join(f"{k}={v}" for k, v in (ev.get("data") or {}).items() if not isinstance(v, (dict, list)))
        out.append((ev["log_time_ns"] / 1e9, str(ev.get("kind", "event")), desc))
    return out


def _markers(data) -> list[tuple[float, str, str]]:
    out = []
    for ev in data.events:
        d = ev.get("data") or {}
        if ev.get("kind") == "marker" and isinstance(d.get("label"), str) and d["label"]:
            out.append((ev["log_time_ns"] / 1e9, d["label"], str(d.get("source", ""))))
    return sorted(out)


def marker_rows(t: np.ndarray, markers: list[tuple[float, str, str]], rate_hz: float) -> tuple[list[str], int]:
    """Per row of ``t`` the labels of the markers nearest it (``; ``-joined, empty for none), and how
    many markers fell more than half a frame outside ``t``."""
    cells: list[list[str]] = [[] for _ in range(len(t))]
    outside = 0
    half = 0.5 / rate_hz + 1e-9
    for mt, label, _source in markers:
        if not len(t) or mt < t[0] - half or mt > t[-1] + half:
            outside += 1
            continue
        k = int(np.clip(np.searchsorted(t, mt), 1, max(1, len(t) - 1)))
        if len(t) > 1 and abs(t[k - 1] - mt) <= abs(t[k] - mt):
            k -= 1
        cells[min(k, len(t) - 1)].append(label)
    return ["; ".join(c) for c in cells], outside


def _calibration_docs(data, window_s: float) -> list:
    import skeleton

    out = []
    events = [ev for ev in data.events if ev.get("kind") == "calibration"]
    for k, ev in enumerate(events):
        doc = (ev.get("data") or {}).get("calibration")
        if doc is None and k == len(events) - 1:
            doc = data.config.get("calibration")  # the session's calibration is its last one
        cal = None
        if isinstance(doc, dict):
            try:
                cal = skeleton.Calibration.from_dict(doc)
            except ValueError:
                cal = None
        out.append((ev["log_time_ns"] / 1e9, window_s, cal))
    return out


def _check_clock(t: np.ndarray, seq: np.ndarray | None) -> None:
    dt = np.diff(t)
    back = np.flatnonzero(dt < 0)
    if len(back):
        k = int(back[0])
        at = f"frame seq {int(seq[k + 1])}" if seq is not None else f"frame {k + 1}"
        raise ExportError(f"frame times step back by {-dt[k]:.3f} s at {at} ({len(back)} time(s)): the server clock "
                          f"stepped while recording, so the frames are not one time series; "
                          f"`bodycap reprocess` rebuilds them from the raw samples' node clocks")
    jump = np.flatnonzero(dt > MAX_FORWARD_JUMP_S)
    if len(jump):
        k = int(jump[0])
        raise ExportError(f"frame times jump forward by {dt[k]:.0f} s after frame {k}: a server clock step "
                          f"(longer than {MAX_FORWARD_JUMP_S} s without frames); `bodycap reprocess` rebuilds the "
                          f"frames from the raw samples' node clocks")


def _resample_segment(t: np.ndarray, q: np.ndarray, st: np.ndarray, epoch: np.ndarray, grid: np.ndarray,
                      period: float) -> tuple[np.ndarray, np.ndarray]:
    """One segment's recorded frames (all frames of the session, its status in each) → grid."""
    n = len(grid)
    have = np.isin(st, DATA)
    if not have.any():
        return np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)), np.full(n, "missing", dtype=object)
    td, qd, sd, ed = t[have], q[have], st[have], epoch[have]
    # exact repeats: a frame that held the previous filter output carries no new time information
    same = np.zeros(len(td), dtype=bool)
    same[1:] = np.all(qd[1:] == qd[:-1], axis=1) & (sd[1:] == sd[:-1]) & (ed[1:] == ed[:-1])
    keep = ~same
    tk, qk, sk, ek = td[keep], qd[keep], sd[keep], ed[keep]
    # interpolation between the kept frames around each grid time
    j = np.clip(np.searchsorted(tk, grid, side="right"), 1, max(1, len(tk) - 1))
    if len(tk) == 1:
        out_q = np.repeat(qk, n, axis=0)
        out_s = np.full(n, sk[0], dtype=object)
    else:
        a, b = j - 1, j
        ta, tb = tk[a], tk[b]
        u = np.clip((grid - ta) / np.where(tb > ta, tb - ta, 1.0), 0.0, 1.0)
        alike = (sk[a] == sk[b]) & (ek[a] == ek[b])
        u = np.where(alike, u, 0.0)  # up to a status/calibration change: the frame before it, held
        out_q = quat.slerp(qk[a], qk[b], u)
        out_s = sk[a].astype(object)  # the status of the last frame at or before the grid time
    # freshness from the frames with new data (a repeat is a copy): a hole longer than BRIDGE_S is stale
    i = np.searchsorted(tk, grid, side="right")
    prev = np.where(i > 0, tk[np.maximum(i - 1, 0)], -np.inf)
    nxt = np.where(i < len(tk), tk[np.minimum(i, len(tk) - 1)], np.inf)
    near = np.minimum(grid - prev, nxt - grid) <= period / 2 + 1e-9
    gap = (nxt - prev) > BRIDGE_S
    out_s = out_s.copy()
    out_s[gap & ~near] = "stale"
    out_s[(grid < tk[0]) & ~near] = "missing"
    return out_q, out_s


def resampled_note(n: int, intervals: np.ndarray, period: float, rate: float, configured: bool, repeats: int) -> str:
    """What the export says of ``n`` recorded frames: on the grid already, or resampled onto it."""
    rate_from = (f"the recorded frame rate {rate:g} Hz" if configured else
                 f"the rate of the median frame interval ({rate:g} Hz)")
    if repeats == 0 and np.all(np.abs(intervals - period) < 2e-6):
        return f"no: the {n} recorded frames are on a uniform grid at {rate_from}"
    return (f"yes: {n} recorded frames (intervals {intervals.min() * 1e3:.2f}-"
            f"{intervals.max() * 1e3:.1f} ms, {repeats} repeating the previous frame) resampled per "
            f"segment onto a uniform grid at {rate_from} (slerp between the frames with data, "
            f"exact repeats dropped, holes over {BRIDGE_S:g} s stale)")


def series_from_frames(data, preset: str | None = None) -> Series:
    """The session's recorded frames resampled onto the uniform grid.

    ``data``: a :class:`server.session.load.FrameSeries` (:func:`load_series` reads one), or
    a ``SessionData`` of ``load_session`` (its frame documents are put into arrays first)."""
    from server.session.body import session_model
    from server.session.load import FrameSeries, frame_arrays

    fs = data if isinstance(data, FrameSeries) else frame_arrays(data.frames)
    t, seq = fs.t, fs.seq
    if not np.all(np.isfinite(t)):
        raise ExportError("frame times contain NaN or inf: the frames are not a time series")
    _check_clock(t, seq)
    # equal times: the later frame is a repeat of the tick
    keep = np.ones(len(t), dtype=bool)
    keep[1:] = np.diff(t) > 0
    t, present = t[keep], fs.present[keep]
    if len(t) < 2:
        raise ExportError(f"the session has {len(t)} skeleton frame(s): at least 2 are needed for a time series")
    q_all, p_all, codes = fs.q[keep], fs.p[keep], fs.status[keep]
    col = {s: i for i, s in enumerate(fs.names)}
    recorded = sorted(s for s in fs.names if present[:, col[s]].any())
    model = session_model(data.config, recorded, preset)
    config = data.config
    intervals = np.diff(t)
    configured = config.get("frame_rate_hz")
    rate = float(configured) if configured else sensible_rate(float(np.median(intervals)))
    period = 1.0 / rate
    n = int(np.floor((t[-1] - t[0]) * rate + 0.01)) + 1  # times are stored to the microsecond
    grid = t[0] + np.arange(n) / rate
    window_s = float(config.get("calibration_window_s") or 2.0)
    calibrations = _calibration_docs(data, window_s)
    cal_times = np.array([c[0] for c in calibrations])
    epoch = np.searchsorted(cal_times, t, side="right")
    segments = [s for s in model.anatomical_order if s in recorded]
    status_names = np.array(fs.status_names, dtype=object)
    q_out, s_out = {}, {}
    for s in segments:
        i = col[s]
        here = present[:, i]
        q = np.where(here[:, None], q_all[:, i], np.array([1.0, 0.0, 0.0, 0.0]))
        st = np.where(here, status_names[codes[:, i]], "missing").astype(object)
        q_out[s], s_out[s] = _resample_segment(t, q, st, epoch, grid, period)
    no_data = [s for s in model.anatomical_order if s not in segments or not np.isin(s_out[s], DATA).any()]
    for s in no_data:
        q_out.pop(s, None)
        s_out.pop(s, None)
    repeats = _repeats(q_all, p_all, codes, present)
    resampled = resampled_note(len(t), intervals, period, rate, configured, repeats)
    return Series(grid, q_out, s_out, rate, model, "recorded frames", resampled, calibrations, _events(data), no_data,
                  markers=_markers(data))


def _repeats(q: np.ndarray, p: np.ndarray, codes: np.ndarray, present: np.ndarray) -> int:
    """Frames that repeat the previous one: the same segments with the same orientations,
    positions (NaN equal to NaN, as the documents' nulls) and statuses."""
    if len(q) < 2:
        return 0
    def same(a: np.ndarray) -> np.ndarray:
        return (a[1:] == a[:-1]) | (np.isnan(a[1:]) & np.isnan(a[:-1]))

    here = present[1:]
    seg = same(q).all(axis=2) & same(p).all(axis=2) & (codes[1:] == codes[:-1])
    return int(np.sum(np.all(present[1:] == present[:-1], axis=1) & np.all(seg | ~here, axis=1)))


def series_from_raw(data, preset: str | None = None) -> Series:
    """The session reprocessed from its raw samples (a file without frames)."""
    from server.offline import reprocess
    from server.session.body import session_model

    if not data.segments:
        raise ExportError(f"{data.path.name} holds neither skeleton frames nor raw samples: nothing to export")
    model = session_model(data.config, sorted(data.segments), preset)
    est = reprocess.estimate(data)
    steps, _ = reprocess.calibrate(data, est, model)
    rate = float(data.config.get("frame_rate_hz") or 100.0)
    fs = reprocess.frames(est, model, steps, rate)
    window_s = float(data.config.get("calibration_window_s") or 2.0)
    segments = [s for s in model.anatomical_order if s in fs.q_segment]
    q = {s: fs.q_segment[s] for s in segments}
    status = {s: np.asarray(fs.status[s], dtype=object) for s in segments}
    return Series(fs.t, q, status, rate, model, "reprocessed",
                    f"no: reprocessed from the raw samples onto a uniform grid at {rate:g} Hz",
                    [(st.time_s, window_s, st.calibration) for st in steps if np.isfinite(st.time_s)],
                  _events(data), [s for s in model.anatomical_order if s not in segments],
                  q_sensor={s: fs.q_sensor[s] for s in segments}, markers=_markers(data))


def load_series(path: Path, preset: str | None = None) -> Series:
    """The uniform series of a session file: its recorded frames (read as arrays,
    ``server.session.load.load_frame_series``), else its raw samples reprocessed."""
    from server.session.load import load_frame_series, load_session

    data = load_frame_series(path)
    if not len(data):
        data = load_session(path, frames=False, orientations=False)
        series = series_from_raw(data, preset)
    else:
        series = series_from_frames(data, preset)
    series.suit = data.suit
    series.complete = data.complete
    return series


# ------------------------------------------------------------------------------------------
# Rows to export
# ------------------------------------------------------------------------------------------

def _first_calibrated(series: Series) -> int | None:
    ok = np.zeros(len(series.t), dtype=bool)
    for st in series.status.values():
        ok |= st == "ok"
    idx = np.flatnonzero(ok)
    return int(idx[0]) if len(idx) else None


def _calibration_rows(series: Series, first: int) -> tuple[np.ndarray, dict[str, np.ndarray], str]:
    """The N-pose window of the calibration in force at row ``first``, calibrated with it:
    ``(rows, {segment: q (k, 4)}, note)``; empty when the calibration is not known."""
    t_first = series.t[first]
    before = [c for c in series.calibrations if c[0] <= t_first + 1e-9]
    if not before or before[-1][2] is None:
        return np.array([], dtype=int), {}, ("first row: the first calibrated frame (the calibration document is "
                                            "not recorded, so its N-pose window could not be rebuilt)")
    t_cal, window_s, cal = before[-1]
    rows = np.flatnonzero((series.t >= t_cal - window_s - 1e-9) & (series.t < t_first))
    source = series.q_sensor
    q = {}
    for s in series.q:
        if s not in cal.segments:
            continue
        if source is not None:
            raw = source[s][rows]
        else:
            if not np.all(series.status[s][rows] == "uncalibrated"):
                return np.array([], dtype=int), {}, "first row: the first calibrated frame (the window lacks data)"
            raw = series.q[s][rows]
        q[s] = cal.apply(s, raw)
    return rows, q, (f"rows 0-{len(rows) - 1}: the N-pose window of the calibration at {t_cal - series.t[0]:.3f} s "
                     f"({window_s:g} s before it), calibrated with that calibration (status ok)")


def _joint_angles_masked(model, q: dict[str, np.ndarray], status: dict[str, np.ndarray]):
    import skeleton
    from skeleton.kinematics import model_joints

    angles = skeleton.joint_angles(model, q)
    joints = {j.name: j for j in model_joints(model)}
    for name, series in angles.items():
        j = joints.get(name)
        if j is None:
            continue
        bad = np.isin(status[j.parent], ("stale", "missing")) | np.isin(status[j.child], ("stale", "missing"))
        if bad.any():
            deg = np.array(series.degrees, dtype=float)
            deg[bad] = np.nan
            angles[name] = dataclasses.replace(series, degrees=deg)
    return angles


def _companion(out: Path, suffix: str) -> Path:
    return out.with_name(out.stem + suffix)


# ------------------------------------------------------------------------------------------
# The export
# ------------------------------------------------------------------------------------------

def export_session(path: Path, fmt: str, out: Path, preset: str | None = None, *, include_uncalibrated: bool = False,
                   opensim_model: str | None = None, mapping: dict[str, str] | None = None,
                   opensim_model_file: str | None = None) -> ExportReport:
    """Write the export (and its companions); raises :class:`ExportError` for unusable input."""
    if fmt not in FORMATS:
        raise ExportError(f"unknown format {fmt!r}: choose {', '.join(FORMATS)}")
    if (opensim_model or mapping) and fmt != "sto":
        raise ExportError("--opensim-model and --map apply to --format sto only")
    path = Path(path)
    return export_series(load_series(path, preset), path.name, fmt, out, include_uncalibrated=include_uncalibrated,
                         opensim_model=opensim_model, mapping=mapping, opensim_model_file=opensim_model_file)


def export_series(series: Series, name: str, fmt: str, out: Path, *, include_uncalibrated: bool = False,
                  opensim_model: str | None = None, mapping: dict[str, str] | None = None,
                  opensim_model_file: str | None = None) -> ExportReport:
    """:func:`export_session` of a loaded series (``name``: the session file's name, for the
    metadata and the messages)."""
    from skeleton import export as writers
    from skeleton import opensim

    if fmt not in FORMATS:
        raise ExportError(f"unknown format {fmt!r}: choose {', '.join(FORMATS)}")
    if (opensim_model or mapping) and fmt != "sto":
        raise ExportError("--opensim-model and --map apply to --format sto only")
    out = Path(out)
    model = series.model
    notes: list[str] = []
    if series.no_data:
        notes.append(f"no data from {', '.join(series.no_data)} (left out)")
    if not series.q:
        raise ExportError(f"{name}: no segment of body model {model.name!r} has data in this session")
    if fmt in ("bvh", "c3d") and len(series.q) < 2:
        raise ExportError(f"{name}: only {', '.join(series.q)} has data; a skeleton ({fmt}) needs at least two "
                          f"segments with data (export csv or sto for one segment's orientations)")
    first = _first_calibrated(series)
    if first is None and not include_uncalibrated:
        raise ExportError(f"{name}: no calibrated frame (the session was never calibrated), so there are no "
                          f"segment orientations; --include-uncalibrated exports the sensor orientations, "
                          f"flagged uncalibrated")
    start = 0 if include_uncalibrated else first
    rows = np.arange(start, len(series.t))
    q = {s: v[rows] for s, v in series.q.items()}
    status = {s: v[rows] for s, v in series.status.items()}
    cal_note = None
    if fmt == "sto" and first is not None and not include_uncalibrated:
        cal_rows, cal_q, cal_note = _calibration_rows(series, first)
        if len(cal_rows):
            rows = np.concatenate([cal_rows, rows])
            for s in q:
                q_cal = cal_q.get(s, series.q[s][cal_rows])
                q[s] = np.concatenate([q_cal, q[s]])
                st_cal = np.full(len(cal_rows), "ok" if s in cal_q else "uncalibrated", dtype=object)
                status[s] = np.concatenate([st_cal, status[s]])
    t = series.t[rows]
    rel = t - t[0]
    if len(t) < 2:
        raise ExportError(f"{name}: {len(t)} frame(s) after the first calibrated frame; nothing to export")
    uncal = sum(int(np.sum(st == "uncalibrated")) for st in status.values())
    stale = sum(int(np.sum(np.isin(st, ("stale", "missing")))) for st in status.values())
    if include_uncalibrated and uncal:
        notes.append(f"{uncal} segment-frames uncalibrated (included, flagged)")
    if stale:
        notes.append(f"{stale} segment-frames stale or missing (flagged, value held)")
    meta: dict[str, object] = {
        "bodycap_export": fmt,
        "session": name + ("" if series.complete else " (truncated file)"),
        "suit": series.suit,
        "body_model": model.name,
        "source": series.source,
        "resampled": series.resampled,
        "rate_hz": writers.exact(series.rate_hz),
        "frames": len(t),
        "start_time_s": f"{t[0]:.6f} (server time, s since the Unix epoch; time columns count from it)",
        "rows": ("all frames, uncalibrated ones flagged" if include_uncalibrated else
                 f"from the first calibrated frame ({series.t[first] - series.t[0]:.3f} s into the session)"),
        "quaternion_frame": QUATERNION_FRAME,
        "segments": " ".join(q),
        "status": STATUS_MEANING,
    }
    if cal_note:
        meta["calibration_rows"] = cal_note
    if series.no_data:
        meta["segments_without_data"] = " ".join(series.no_data)
    root = None
    if fmt in ("bvh", "c3d"):
        from skeleton.translation import root_from_orientations

        tr = root_from_orientations(model, t, q, series.rate_hz)
        root = tr.root if tr.available else None
        notes.append(f"root: {tr.note}")
    files = [out]
    if fmt == "csv":
        angles = _joint_angles_masked(model, q, status)
        cells = None
        if series.markers:
            cells, outside = marker_rows(t, series.markers, series.rate_hz)
            meta["markers"] = (f"{len(series.markers) - outside} in the marker column (label at the row nearest the "
                               f"marker time)" + (f"; {outside} outside the exported rows left out" if outside else ""))
            if outside:
                notes.append(f"{outside} marker(s) outside the exported rows left out")
        writers.write_csv(out, rel, q, angles, status=status, metadata=meta, markers=cells)
    elif fmt == "bvh":
        writers.write_bvh(out, model, q, series.rate_hz, root_positions=root)
        files.append(_companion(out, ".status.csv"))
        writers.write_status(files[-1], rel, status, metadata=meta)
    elif fmt == "c3d":
        from skeleton.c3d import write_c3d

        # an event up to one frame before the first row (the calibration that starts it) is at 0
        events = [(max(0.0, et - t[0]), kind, desc) for et, kind, desc in series.events
                  if t[0] - 1.5 / series.rate_hz <= et <= t[-1] and kind != "marker"]
        half = 0.5 / series.rate_hz
        in_rows = [(mt, label, source) for mt, label, source in series.markers if t[0] - half <= mt <= t[-1] + half]
        events += [(min(max(0.0, mt - t[0]), float(t[-1] - t[0])), label, f"marker ({source})" if source else "marker")
                   for mt, label, source in in_rows]
        events.sort(key=lambda e: e[0])
        if len(in_rows) < len(series.markers):
            notes.append(f"{len(series.markers) - len(in_rows)} marker(s) outside the exported frames left out")
        write_c3d(out, model, q, series.rate_hz, status=status, events=events, root_positions=root,
                  metadata={k: v for k, v in meta.items() if k in ("source", "resampled", "quaternion_frame", "rows",
                                                                    "session", "body_model", "status")})
    else:
        segs, unmapped = opensim.body_mapping(opensim_model, list(q), mapping)
        if not segs:
            raise ExportError("no segment maps to a body of the OpenSim model")
        if unmapped:
            notes.append(f"not in the OpenSim file (no body of {opensim_model}): {', '.join(unmapped)}")
            meta["unmapped_segments"] = " ".join(unmapped)
        if opensim_model:
            meta["opensim_model"] = opensim_model
            meta["opensim_mapping"] = " ".join(f"{s}:{b}" for s, b in segs.items())
        q_sto = {s: q[s] for s in segs}
        columns = {s: f"{b}_imu" for s, b in segs.items()}
        writers.write_sto(out, rel, q_sto, series.rate_hz, columns=columns,
                          metadata={k if k.startswith("bodycap") else f"bodycap_{k}": v for k, v in meta.items()})
        files.append(_companion(out, ".status.csv"))
        writers.write_status(files[-1], rel, {columns[s]: status[s] for s in segs}, metadata=meta)
        if opensim_model or opensim_model_file:
            model_file = opensim_model_file or opensim.MODEL_FILES.get(opensim_model, "model.osim")
            placed = f"{out.stem}_placed.osim"
            base = "pelvis_imu" if "pelvis_imu" in columns.values() else next(iter(columns.values()))
            files.append(_companion(out, "_imu_placer.xml"))
            opensim.write_placer_setup(files[-1], model_file=model_file, orientations_file=out.name,
                                       output_model_file=placed, base_imu_label=base)
            files.append(_companion(out, "_imu_ik.xml"))
            opensim.write_ik_setup(files[-1], model_file=placed, orientations_file=out.name,
                                   time_range=(0.0, float(rel[-1])), output_motion_file=f"{out.stem}_ik.mot")
    return ExportReport(len(t), series.source, files, notes)


def export(path: Path, fmt: str, out: Path, preset: str | None = None, **options) -> tuple[int, str]:
    """Write the export; returns ``(frames, source)`` (options: :func:`export_session`)."""
    report = export_session(path, fmt, out, preset, **options)
    return report.frames, report.source


__all__ = ["FORMATS", "ExportError", "ExportReport", "Series", "export", "export_series", "export_session", "load_series",
           "sensible_rate", "series_from_frames", "series_from_raw"]
