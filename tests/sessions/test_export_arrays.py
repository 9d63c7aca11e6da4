"""Exports from the recorded frames read as arrays (``server.session.load.load_frame_series``)
give the same files as the frames read as one document per frame (``load_session``).

The reference is the per-frame path: ``load_session``'s frame documents walked frame by frame
into each segment's orientations and statuses (:func:`_series_from_documents`, the loop the
export ran on them), resampled and written by the same code (``export.export_series``).  Each
of csv, bvh, sto and c3d (and the status companions) must be byte for byte the same, from a
file written offline (reprocess: 9 decimals), a live-layout file of grid frames (6 decimals,
NaN values, stale and missing segments, a segment joining mid-file, a block with numbers out
of the fixed-point range) and a file of ``/pose`` documents.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import skeleton
from estimators import quaternion as quat
from server.live.frames import GridFrame
from server.offline import export, reprocess
from server.schemas import SkeletonFrame
from server.session import load
from server.session.writer import SessionWriter
from tests.sessions.helpers import simulated_session

T0_NS = 1_800_000_000_000_000_000


def _series_from_documents(data, preset=None) -> export.Series:
    """The uniform series from ``load_session``'s frame documents, one frame at a time."""
    from server.session.body import session_model

    frames = sorted(data.frames, key=lambda f: f.get("seq", 0)) if all("seq" in f for f in data.frames) else data.frames
    t = np.array([f["time"] for f in frames], dtype=float)
    keep = np.ones(len(t), dtype=bool)
    keep[1:] = np.diff(t) > 0
    frames, t = [f for f, k in zip(frames, keep) if k], t[keep]
    recorded = sorted({s for f in frames for s in f.get("segments", {})})
    model = session_model(data.config, recorded, preset)
    intervals = np.diff(t)
    configured = data.config.get("frame_rate_hz")
    rate = float(configured) if configured else export.sensible_rate(float(np.median(intervals)))
    period = 1.0 / rate
    n = int(np.floor((t[-1] - t[0]) * rate + 0.01)) + 1
    grid = t[0] + np.arange(n) / rate
    window_s = float(data.config.get("calibration_window_s") or 2.0)
    calibrations = export._calibration_docs(data, window_s)
    epoch = np.searchsorted(np.array([c[0] for c in calibrations]), t, side="right")
    segments = [s for s in model.anatomical_order if s in recorded]
    q_out, s_out = {}, {}
    for s in segments:
        q = np.tile([1.0, 0.0, 0.0, 0.0], (len(t), 1))
        st = np.full(len(t), "missing", dtype=object)
        for k, f in enumerate(frames):
            sp = f.get("segments", {}).get(s)
            if sp is not None:
                q[k] = sp["orientation"]
                st[k] = sp.get("status", "ok")
        q_out[s], s_out[s] = export._resample_segment(t, q, st, epoch, grid, period)
    no_data = [s for s in model.anatomical_order if s not in segments or not np.isin(s_out[s], export.DATA).any()]
    for s in no_data:
        q_out.pop(s, None)
        s_out.pop(s, None)
    repeats = sum(1 for k in range(1, len(frames)) if frames[k].get("segments") == frames[k - 1].get("segments"))
    resampled = export.resampled_note(len(t), intervals, period, rate, configured, repeats)
    series = export.Series(grid, q_out, s_out, rate, model, "recorded frames", resampled, calibrations,
                           export._events(data), no_data, markers=export._markers(data))
    series.suit, series.complete = data.suit, data.complete
    return series


def _motion(names: list[str], n: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    t = np.arange(n) / 100.0
    out = {}
    for i, s in enumerate(names):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = 0.7 * np.sin(2 * np.pi * (0.9 + 0.1 * i) * t + i)
        out[s] = quat.normalize(np.concatenate([np.cos(angle / 2)[:, None], np.sin(angle / 2)[:, None] * axis], axis=1))
    return out


def grid_session(path: Path, seconds: float = 12.0) -> Path:
    """A live-layout file: grid frames (``GridFrame``) through ``SessionWriter`` — uncalibrated,
    then calibrated; a stale and a missing stretch; NaN orientations; a segment that joins late
    (another tree); a stretch with positions beyond 10 m (another number width)."""
    model = skeleton.load_preset("lower_body", 1.75)
    names = list(model.anatomical_order)
    n = int(seconds * 100)
    q_of = _motion(names, n, 5)
    config = {"body_model": "lower_body", "height_m": 1.75, "body": model.to_dict(), "frame_rate_hz": 100.0,
              "calibration_window_s": 2.0}
    w = SessionWriter(path, suit="grid", session_id="g1", start_ns=T0_NS, config=config)
    w.write_event("calibration", {"pose": "n-pose"}, T0_NS + int(3e9))
    for k in range(n):
        here = names if k >= 150 else names[:-1]   # the last segment joins at 1.5 s
        q = np.stack([q_of[s][k] for s in here])
        p = np.zeros((len(here), 3)) + 0.1 * np.arange(len(here))[:, None]
        if 700 <= k < 720:
            p[0, 0] = 12.5                          # out of the fixed-point range
        if k % 7 == 3:
            q[1] = np.nan
        status = tuple("uncalibrated" if k < 300 else
                       "stale" if s == here[1] and 800 <= k < 900 else
                       "missing" if s == here[2] and 1000 <= k < 1060 else "ok" for s in here)
        w.write_frame(GridFrame("grid", k, T0_NS + k * 10_000_000, list(here), q, p, status, (), np.zeros(0)))
    w.close()
    return path


def pose_session(path: Path, seconds: float = 6.0) -> Path:
    """A file of frame documents (``/pose``) at irregular times, some repeating the previous one."""
    model = skeleton.load_preset("lower_body", 1.75)
    names = ["pelvis", "thigh_r", "shank_r"]
    n = int(seconds * 100)
    q_of = _motion(names, n, 7)
    rng = np.random.default_rng(7)
    config = {"body_model": "lower_body", "height_m": 1.75, "body": model.to_dict(), "calibration_window_s": 0.5}
    w = SessionWriter(path, suit="docs", session_id="d1", start_ns=T0_NS, config=config)
    w.write_event("calibration", {"pose": "n-pose"}, T0_NS + int(1e9))
    last = None
    for k in range(n):
        if rng.uniform() < 0.05:
            continue
        segs = {s: {"orientation": q_of[s][k].tolist(), "position": [0.0, 0.0, 0.0],
                    "status": "ok" if k >= 100 else "uncalibrated"} for s in names}
        if last is not None and rng.uniform() < 0.2:
            segs = last
        last = segs
        frame = SkeletonFrame(suit="docs", seq=k, time=T0_NS / 1e9 + k / 100 + rng.uniform(0, 0.004), segments=segs)
        w.write_frame(frame)
    w.close()
    return path


@pytest.fixture(scope="module")
def sessions(tmp_path_factory):
    d = tmp_path_factory.mktemp("arrays")
    raw = simulated_session(d / "sim", duration_s=8.0, calibrate_at_s=2.5)
    offline = d / "offline.mcap"
    reprocess.run(raw, offline)
    return {"offline": offline, "grid": grid_session(d / "grid.mcap"), "pose": pose_session(d / "pose.mcap")}


@pytest.mark.parametrize("kind", ["offline", "grid", "pose"])
def test_the_arrays_are_the_frames_of_the_documents(sessions, kind):
    path = sessions[kind]
    fs = load.load_frame_series(path)
    ref = load.frame_arrays(load.load_session(path, frames=True, orientations=False).frames)
    assert fs.source == ("pose" if kind == "pose" else "skeleton") and len(fs) > 500
    assert fs.names == ref.names and fs.status_names == ref.status_names
    for key in ("t", "seq", "q", "p", "status", "present"):
        assert np.array_equal(getattr(fs, key), getattr(ref, key), equal_nan=True), key
    if kind == "grid":
        assert not fs.present[:150, -1].any() and fs.present[150:, -1].all()
        assert np.isnan(fs.q[3, 1]).all() and (fs.p[700:720, 0, 0] == 12.5).all()
        assert set(fs.status_names[c] for c in np.unique(fs.status)) == {"ok", "uncalibrated", "stale", "missing"}


@pytest.mark.parametrize("kind", ["offline", "grid", "pose"])
@pytest.mark.parametrize("fmt", ["csv", "bvh", "sto", "c3d"])
def test_exports_from_the_arrays_are_those_of_the_documents(sessions, kind, fmt, tmp_path):
    if fmt == "c3d":
        pytest.importorskip("ezc3d", reason="C3D export needs the ezc3d package")
    path = sessions[kind]
    (tmp_path / "new").mkdir()
    (tmp_path / "old").mkdir()
    new = export.export_session(path, fmt, tmp_path / "new" / f"x.{fmt}")
    ref_series = _series_from_documents(load.load_session(path, frames=True, orientations=False))
    old = export.export_series(ref_series, path.name, fmt, tmp_path / "old" / f"x.{fmt}")
    assert new.frames == old.frames > 100 and new.notes == old.notes and new.source == "recorded frames"
    assert [f.name for f in new.files] == [f.name for f in old.files]
    for a, b in zip(new.files, old.files):
        assert a.read_bytes() == b.read_bytes(), a.name


def test_a_file_without_frames_gives_an_empty_series_and_the_export_reprocesses(sessions, tmp_path):
    raw = next((sessions["offline"].parent / "sim").glob("*.mcap"))
    fs = load.load_frame_series(raw)
    assert fs.source == "none" and len(fs) == 0 and fs.events and fs.config["frame_rate_hz"] == 100.0
    assert export.export_session(raw, "csv", tmp_path / "x.csv").source == "reprocessed"


def test_the_writers_print_each_value_as_its_own_fixed_point_text(tmp_path):
    """The writers format blocks of rows at once: every cell must be the value's own
    ``f"{x:.Nf}"`` (negative zeros and large values included), empty where the CSV leaves it empty."""
    from skeleton import export as writers

    rng = np.random.default_rng(11)
    n = 5000  # more rows than one formatting block
    t = np.arange(n) / 100.0
    q = {"pelvis": rng.normal(size=(n, 4)), "thigh_r": rng.normal(size=(n, 4)) * 1e3}
    q["pelvis"][[3, 7], 1] = [-0.0, -4e-7]   # "-0.000000" both
    q["thigh_r"][9, 2] = 0.5e-8
    status = {"pelvis": np.where(np.arange(n) % 5 == 0, "stale", "ok").astype(object),
              "thigh_r": np.full(n, "ok", dtype=object)}
    q = writers._series(q)[0]  # the unit quaternions the writers write
    writers.write_sto(tmp_path / "x.sto", t, q, 100.0)
    rows = (tmp_path / "x.sto").read_text().split("endheader\n", 1)[1].splitlines()[1:]
    assert len(rows) == n
    for k in (0, 3, 7, 9, n - 1):
        assert rows[k] == "\t".join([f"{t[k]:.6f}"] + [",".join(f"{c:.8f}" for c in q[s][k]) for s in q])
    writers.write_csv(tmp_path / "x.csv", t, q, status=status)
    lines = (tmp_path / "x.csv").read_text().splitlines()[1:]
    for k in (0, 1, 3, 7, 9, n - 1):
        cells = [f"{t[k]:.6f}"]
        for s in q:
            cells += ["" if status[s][k] == "stale" else f"{c:.6f}" for c in q[s][k]]
            cells.append(status[s][k])
        assert lines[k] == ",".join(cells)
    writers.write_status(tmp_path / "x.status.csv", t, status)
    assert (tmp_path / "x.status.csv").read_text().splitlines()[4] == f"{t[3]:.6f},ok,ok"


def test_rows_outside_the_block_layout_are_read_as_json():
    """``/skeleton`` rows of shortest numbers (each its own width, as ``write_frame`` of a
    document writes them) among block rows: the same arrays as the per-frame path."""
    from types import SimpleNamespace

    from server.session import layout

    parents = {"pelvis": None, "thigh_r": "pelvis", "shank_r": "thigh_r"}
    q_of = _motion(list(parents), 40, 9)
    rows = []
    for k in range(40):
        segs = {s: SimpleNamespace(orientation=q_of[s][k].tolist(), position=[0.1 * k, 0.0, 1e-7 * k]) for s in parents}
        rows.append((k, T0_NS + k * 10_000_000, layout.frame_transforms_json(segs, parents, T0_NS + k * 10_000_000)))
    status = [(0, layout.dumps({"seq": 0, "segments": {s: "ok" for s in parents}}))]
    fs = load._skeleton_series(list(rows), status)
    ref = load.frame_arrays(load._frames_from_skeleton("x", list(rows), status))
    assert len(fs) == 40 and fs.names == list(parents)
    for key in ("t", "seq", "q", "p", "status", "present"):
        assert np.array_equal(getattr(fs, key), getattr(ref, key), equal_nan=True), key
