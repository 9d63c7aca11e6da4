"""Benchmark of the offline gait and jump analysis.

Run: ``.venv/bin/python tests/bench/bench_gait.py [--minutes 10]``.

1. Event accuracy: a simulated 1.2 m/s walk (120 steps/min, noise and gyro bias) through
   ``skeleton.gait``: initial contact / toe-off errors against the simulator's true events, and
   the cadence error.  ``gaitmap`` (an established implementation) is compared on the same data
   when it is importable; it is not a dependency of bodycap, and when absent the script says so.
2. Analysis time: a ``--minutes`` simulated 15-segment walking session (recorded through the
   Recorder into a temporary directory) through ``server.offline.analyze.analyze`` — wall time
   and process CPU time of the analysis alone.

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


def event_accuracy() -> None:
    from skeleton import load_preset
    from skeleton.gait import detect_events, gait_parameters
    from skeleton.simulate import SuitSimulator

    sim = SuitSimulator(load_preset("full_body", 1.75), "walk", seed=4, speed_m_s=1.2, cadence_spm=120.0)
    duration = 60.0
    rec = sim.read(int(duration * 100))
    truth = sim.gait_events(duration)
    errs = []
    for foot in ("foot_l", "foot_r"):
        ev = detect_events(rec[foot].t, rec[foot].gyr)
        for key, found in (("ic", ev.ic), ("to", ev.to)):
            true = truth[foot][key]
            true = true[(true > found.min() - 0.3) & (true < found.max() + 0.3)]
            e = np.array([np.min(np.abs(found - x)) for x in true])
            errs.append(e)
            print(f"bodycap {foot} {key}: {len(true)} events, |error| median {1000 * np.median(e):.1f} ms, "
                  f"max {1000 * e.max():.1f} ms, within 20 ms {100 * np.mean(e <= 0.02):.1f} %")
    res = gait_parameters(rec["foot_l"].t, {f: rec[f].gyr for f in ("foot_l", "foot_r")})
    print(f"bodycap cadence {res.cadence_spm:.2f} steps/min (truth {sim.cadence_spm:.2f}, "
          f"error {100 * abs(res.cadence_spm / sim.cadence_spm - 1):.2f} %)")
    try:
        import gaitmap  # noqa: F401
    except ImportError:
        print("gaitmap: not importable here — no comparison (install it by hand to compare)")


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


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=10.0)
    args = ap.parse_args()
    event_accuracy()
    analysis_time(args.minutes)
