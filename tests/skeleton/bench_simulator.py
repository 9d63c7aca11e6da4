"""Benchmark (not a test): cost of streaming the simulated suit, beside its real-time budget.

Run: ``python tests/skeleton/bench_simulator.py``.  Prints the time of one ``read(10)`` of the
15-segment suit (what the IMU node does live at 100 Hz) and the ratio to the 100 ms that the
10 samples span, plus the cost of a whole 60 s recording.
"""

from __future__ import annotations

import sys
import timeit
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import numpy as np  # noqa: E402

from skeleton import load_preset  # noqa: E402
from skeleton.simulate import SuitSimulator, simulate_suit  # noqa: E402


def main() -> None:
    model = load_preset("full_body", 1.75)
    for motion in ("walk", "squat"):
        sim = SuitSimulator(model, motion, rate_hz=100.0, seed=0)
        sim.read(500)  # past the N-pose and the blend
        runs = timeit.repeat(lambda: sim.read(10), number=200, repeat=5)
        per_read = min(runs) / 200
        budget = 10 / 100.0
        print(f"{motion:6s} read(10) × 15 segments: {per_read * 1e3:.3f} ms  "
              f"(real-time budget {budget * 1e3:.0f} ms, ratio {per_read / budget:.4f})")
        k = np.arange(10) + 5000
        direct = min(timeit.repeat(lambda: sim._clean(k), number=200, repeat=5)) / 200
        print(f"{motion:6s} same samples computed directly (no table): {direct * 1e3:.3f} ms  "
              f"(ratio to budget {direct / budget:.4f}, to the tabulated read {direct / per_read:.1f})")
    whole = min(timeit.repeat(lambda: simulate_suit(model, "walk", 63.0, seed=0), number=1, repeat=3))
    print(f"walk   simulate_suit 63 s × 15 segments: {whole:.2f} s  (ratio to real time {whole / 63.0:.4f})")


if __name__ == "__main__":
    main()
