"""Benchmark of the offline gait and jump analysis.

Run: ``.venv/bin/python tests/bench/bench_gait.py [--minutes 10] [--events-only]``; ``make
bench-gaitmap`` runs the event part in a separate virtual environment (``.venv-gaitmap``) that
also holds ``gaitmap`` and ``gaitmap-mad``, which are not dependencies of bodycap.

1. Event accuracy: simulated walks (several speeds, cadences and noise seeds; sensor noise and
   gyro bias on) and one run through ``skeleton.gait``: initial contact (IC) and toe-off (TO)
   errors against the simulator's true events, and the cadence error.  When ``gaitmap`` is importable the same
   foot recordings also go through its pipeline — ``BarthDtw`` stride segmentation, then
   ``RamppEventDetection`` and ``HerzerEventDetection`` — and the errors are printed side by
   side.  When it is not importable the script says so and prints bodycap's figures alone.
2. Analysis time: a ``--minutes`` simulated 15-segment walking session (recorded through the
   Recorder into a temporary directory) through ``server.offline.analyze.analyze`` — wall time
   and process CPU time of the analysis alone.
3. Live translation cost: ``skeleton.translation.OnlineTranslation.step`` per frame on a
   simulated 60 s walk (ankles from forward kinematics), CPU time of the measuring thread, beside
   ``skeleton.forward_kinematics`` of one frame (a reference for scale: the live frames use a
   batched plan over all suits, cheaper per frame), as a ratio.

gaitmap's input: the foot sensor frame it expects (FSF: x towards the toes, y to the left, z up,
the accelerometer reading +g on z at rest) is the simulated foot segment's own frame, so each
sample is turned from the randomly mounted sensor's frame into the segment frame with the
simulator's true mounting rotation (``v_segment = R_mountᵀ v_sensor``), the gyroscope from rad/s
into deg/s, and gaitmap's ``convert_left_foot_to_fbf`` / ``convert_right_foot_to_fbf`` give its
foot body frame (pa, ml, si).  bodycap's detector uses only the gyroscope norm, which does not
depend on the mounting.  Errors: for every true event inside the span of a method's detections,
the nearest detection of that method minus the truth (positive: detected late; a missed event
counts with its distance to the nearest other detection); "found" is the number of detections
in that span.

This script only prints figures; it asserts nothing.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

RATE_HZ = 100.0
DURATION_S = 60.0
STEADY_S = 5.0  # events before this (the N-pose, the blend into the walk) are not scored
FEET = ("foot_l", "foot_r")
# (motion, speed m/s, cadence steps/min, seed) of the simulated recordings
CONDITIONS = (("walk", 1.2, 120.0, 4), ("walk", 1.0, 105.0, 5), ("walk", 1.4, 125.0, 6), ("walk", 0.8, 95.0, 7),
              ("run", 3.0, 170.0, 8))


def _errors(found: np.ndarray, true: np.ndarray) -> tuple[np.ndarray, int]:
    """Nearest detection − truth (s) of the true events inside the detections' span, and the
    number of detections."""
    found = np.asarray(found, dtype=float)
    found = found[np.isfinite(found)]
    if found.size == 0:
        return np.empty(0), 0
    true = true[(true > found.min() - 0.3) & (true < found.max() + 0.3) & (true >= STEADY_S)]
    return np.array([found[np.argmin(np.abs(found - x))] - x for x in true]), int(np.sum(found >= STEADY_S - 0.3))


def _row(name: str, key: str, e: np.ndarray, found: int | None, n_true: int) -> str:
    if e.size == 0:
        return f"  {name:<8} {key.upper():<2}: no events detected"
    counts = f"{n_true:4d} true, {found:4d} found" if found is not None else f"{n_true:4d} true"
    a = np.abs(e)
    return (f"  {name:<8} {key.upper():<2}: {counts}, error median {1000 * np.median(e):+6.1f} ms, |error| median "
            f"{1000 * np.median(a):5.1f} ms, max {1000 * a.max():6.1f} ms, within 20 ms {100 * np.mean(a <= 0.02):5.1f} %")


def _gaitmap_events(t: np.ndarray, gyr: np.ndarray, acc: np.ndarray, mount: np.ndarray, foot: str,
                    show_frame: bool = False) -> dict[str, dict[str, np.ndarray]]:
    """IC and TO times (s) of one foot from gaitmap's BarthDtw → Rampp / Herzer pipeline
    (``show_frame``: print the body-frame signals' signature, to check the conversion)."""
    import pandas as pd
    from gaitmap.event_detection import HerzerEventDetection, RamppEventDetection
    from gaitmap.stride_segmentation import BarthDtw
    from gaitmap.utils.coordinate_conversion import convert_left_foot_to_fbf, convert_right_foot_to_fbf

    from estimators import quaternion as quat

    r = quat.to_matrix(mount)  # v_sensor = R_mount v_segment
    fsf = pd.DataFrame(np.hstack([acc @ r, np.degrees(gyr @ r)]),
                       columns=["acc_x", "acc_y", "acc_z", "gyr_x", "gyr_y", "gyr_z"])
    fbf = (convert_left_foot_to_fbf if foot.endswith("_l") else convert_right_foot_to_fbf)(fsf)
    if show_frame:
        rest = fbf[["acc_pa", "acc_ml", "acc_si"]].iloc[: int(RATE_HZ)].mean().to_numpy()
        print(f"  gaitmap frame check ({foot}): standing acc_pa, acc_ml, acc_si = {np.round(rest, 2)} m/s²; "
              f"gyr_ml max {fbf['gyr_ml'].max():.0f} deg/s (mid-swing), min {fbf['gyr_ml'].min():.0f} deg/s")
    strides = BarthDtw().segment(data=fbf, sampling_rate_hz=RATE_HZ).stride_list_
    out = {}
    for name, det in (("Rampp", RamppEventDetection()), ("Herzer", HerzerEventDetection())):
        ev = det.detect(data=fbf, stride_list=strides, sampling_rate_hz=RATE_HZ).annotated_original_event_list_
        out[name] = {key: np.interp(ev[col].dropna().to_numpy(float), np.arange(t.size), t)
                     for key, col in (("ic", "ic"), ("to", "tc"))}
    return out


def event_accuracy() -> None:
    from skeleton import load_preset
    from skeleton.gait import detect_events, gait_parameters
    from skeleton.simulate import SuitSimulator

    try:
        import gaitmap
        import gaitmap_mad  # noqa: F401 — BarthDtw and RamppEventDetection live there
        have_gaitmap = f"gaitmap {gaitmap.__version__}"
    except ImportError as exc:
        have_gaitmap = ""
        print(f"gaitmap: not importable here ({exc}) — bodycap's figures alone; `make bench-gaitmap` compares")
    pooled: dict[tuple[str, str, str], list[np.ndarray]] = {}
    for motion, speed, cadence, seed in CONDITIONS:
        sim = SuitSimulator(load_preset("full_body", 1.75), motion, seed=seed, rate_hz=RATE_HZ,
                            speed_m_s=speed, cadence_spm=cadence)
        rec = sim.read(int(DURATION_S * RATE_HZ))
        truth = sim.gait_events(DURATION_S)
        res = gait_parameters(rec["foot_l"].t, {f: rec[f].gyr for f in FEET})
        print(f"{motion} {speed:.1f} m/s, {cadence:.0f} steps/min, seed {seed}, {DURATION_S:.0f} s at {RATE_HZ:.0f} Hz: "
              f"bodycap cadence {res.cadence_spm:.2f} steps/min ({100 * abs(res.cadence_spm / sim.cadence_spm - 1):.2f} % off)")
        for foot in FEET:
            c = rec[foot]
            ev = detect_events(c.t, c.gyr)
            methods = {"bodycap": {"ic": ev.ic, "to": ev.to}}
            if have_gaitmap:
                try:
                    methods.update(_gaitmap_events(c.t, c.gyr, c.acc, sim.mounts[foot], foot,
                                                   show_frame=foot == "foot_l" and not pooled))
                except Exception as exc:  # noqa: BLE001 — report gaitmap's failure and go on
                    print(f"  gaitmap failed on {foot}: {type(exc).__name__}: {exc}")
            print(f" {foot}")
            for key in ("ic", "to"):
                n_true = int(np.sum(truth[foot][key] >= STEADY_S))
                for name, ev in methods.items():
                    e, found = _errors(ev[key], truth[foot][key])
                    pooled.setdefault((motion, name, key), []).append(e)
                    print(_row(name, key, e, found, n_true))
    for motion in dict.fromkeys(c[0] for c in CONDITIONS):
        print(f"{motion}, all recordings and both feet pooled{' (' + have_gaitmap + ')' if have_gaitmap else ''}:")
        part = {k[1:]: v for k, v in pooled.items() if k[0] == motion}
        for (name, key), parts in sorted(part.items(), key=lambda kv: (kv[0][1], kv[0][0] != "bodycap", kv[0][0])):
            e = np.concatenate(parts)
            print(_row(name, key, e, None, e.size))


def analysis_time(minutes: float) -> None:
    from server.offline import analyze
    from tests.sessions.helpers import simulated_session

    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        path = simulated_session(Path(d), duration_s=60.0 * minutes, calibrate_at_s=2.5, batch=50)
        print(f"recording the simulated session: {time.perf_counter() - t0:.1f} s")
        w0, c0 = time.perf_counter(), time.process_time()
        a = analyze.analyze(path)
        w, c = time.perf_counter() - w0, time.process_time() - c0
        g = a.gait or {}
        print(f"analysis of {minutes:g} min, {len(a.segments)} segments: wall {w:.2f} s, CPU {c:.2f} s; "
              f"cadence {g.get('cadence_spm')}, translation {g.get('translation')}")


def translation_cost() -> None:
    from skeleton import forward_kinematics, load_preset
    from skeleton.simulate import SuitSimulator
    from skeleton.translation import FEET, OnlineTranslation

    rate = 100.0
    model = load_preset("full_body", 1.75)
    rec = SuitSimulator(model, "walk", rate_hz=rate, seed=3, n_pose_s=3.0).read(int(63 * rate))
    t = rec["pelvis"].t
    q = {s: c.q_segment for s, c in rec.items()}
    rel = forward_kinematics(model, q, root_position=(0.0, 0.0, 0.0))
    ankles = {f: rel[f] for f in FEET}
    rates = {f: np.linalg.norm(rec[f].gyr, axis=1) for f in FEET}
    n = len(t)
    best_tr = best_fk = float("inf")
    for _ in range(3):
        tr = OnlineTranslation(model, rate)
        c0 = time.thread_time()
        for k in range(n):
            tr.step(t[k], ankles["foot_l"][k], ankles["foot_r"][k], rates["foot_l"][k], rates["foot_r"][k])
        best_tr = min(best_tr, (time.thread_time() - c0) / n)
        c0 = time.thread_time()
        for k in range(0, n, 10):  # a tenth of the frames: forward kinematics of one frame
            forward_kinematics(model, {s: v[k] for s, v in q.items()}, root_position=(0.0, 0.0, 0.0))
        best_fk = min(best_fk, (time.thread_time() - c0) / len(range(0, n, 10)))
    print(f"live translation: OnlineTranslation.step {best_tr * 1e6:.1f} µs per frame per suit; forward "
          f"kinematics of one 15-segment frame {best_fk * 1e6:.1f} µs; ratio {best_tr / best_fk:.2f} "
          f"({n} frames, best of 3, thread CPU time)")


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--events-only", action="store_true", help="the event accuracy part alone")
    ap.add_argument("--translation-only", action="store_true", help="the live translation cost alone")
    args = ap.parse_args()
    if args.translation_only:
        translation_cost()
        raise SystemExit(0)
    event_accuracy()
    if not args.events_only:
        analysis_time(args.minutes)
        translation_cost()
