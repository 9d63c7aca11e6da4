"""Speed of the filters: µs per segment-update, beside vqf's and imufusion's per-sample cost.

The FilterBank is measured on both backends (numpy, and the compiled C kernel when it is built)
for each bank size.

Run: ``.venv/bin/python tests/bench/bench_filters.py [--seconds S]``.  Prints one table; every
figure comes from this run, on the same synthetic 100 Hz recording, so the ratios compare like
with like on a noisy machine.  Not a test: nothing here asserts a time.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from estimators import FilterBank, TwoStageEKF  # noqa: E402
from estimators.bank import kernel_status  # noqa: E402
from estimators.simulation import rotation_table  # noqa: E402


def timed(fn, min_seconds: float) -> float:
    """Best-of-3 wall time of ``fn`` (each run at least ``min_seconds`` total via repetition)."""
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        reps = 0
        while True:
            fn()
            reps += 1
            if time.perf_counter() - t0 >= min_seconds:
                break
        best = min(best, (time.perf_counter() - t0) / reps)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seconds", type=float, default=0.5, help="minimum time per measurement")
    ap.add_argument("--sizes", default="1,17,256,1024")
    args = ap.parse_args()

    rec = rotation_table(rate_hz=100.0)
    n_samples = 2000
    gyr, acc, mag = rec.gyr[:n_samples], rec.acc[:n_samples], rec.mag[:n_samples]

    rows: list[tuple[str, float]] = []

    for backend in ("python", "c"):
        try:
            TwoStageEKF(100.0, backend=backend)
        except RuntimeError as exc:
            print(f"TwoStageEKF backend {backend}: {exc}")
            continue

        def scalar_run(backend=backend):
            f = TwoStageEKF(100.0, backend=backend)
            for i in range(n_samples):
                f.update(gyr[i], acc[i], mag[i])

        rows.append((f"TwoStageEKF scalar ({backend})", timed(scalar_run, args.seconds) / n_samples * 1e6))

    available, reason = kernel_status()
    backends = ["numpy", "c"] if available else ["numpy"]
    if not available:
        print(f"C backend not measured: {reason}")
    for n in [int(s) for s in args.sizes.split(",")]:
        steps = max(50, min(n_samples, 20000 // n))
        g = np.repeat(gyr[:steps, None, :], n, axis=1)
        a = np.repeat(acc[:steps, None, :], n, axis=1)
        m = np.repeat(mag[:steps, None, :], n, axis=1)
        idx = np.arange(n)
        dt = np.full(n, 0.01)

        for backend in backends:

            def bank_run(g=g, a=a, m=m, idx=idx, dt=dt, n=n, steps=steps, backend=backend):
                bank = FilterBank(100.0, n, backend=backend)
                for i in range(steps):
                    bank.step(idx, g[i], a[i], m[i], dt)

            per = timed(bank_run, args.seconds) / (steps * n) * 1e6
            rows.append((f"FilterBank N={n} ({backend})", per))

    peers: list[tuple[str, float]] = []
    try:
        from vqf import VQF

        def vqf_run():
            VQF(0.01).updateBatch(np.ascontiguousarray(gyr), np.ascontiguousarray(acc), np.ascontiguousarray(mag))

        peers.append(("vqf 9D updateBatch (C++)", timed(vqf_run, args.seconds) / n_samples * 1e6))

        def vqf_loop():
            v = VQF(0.01)
            for i in range(n_samples):
                v.update(np.ascontiguousarray(gyr[i]), np.ascontiguousarray(acc[i]), np.ascontiguousarray(mag[i]))

        peers.append(("vqf 9D update() per sample from Python", timed(vqf_loop, args.seconds) / n_samples * 1e6))
    except ImportError:
        print("vqf not installed: pip install vqf (dev extra) to compare")
    try:
        import imufusion

        def fusion_run():
            ahrs = imufusion.Ahrs()
            ahrs.set_sample_period(0.01)
            for i in range(n_samples):
                ahrs.update(gyr[i] * 57.29577951308232, acc[i] / 9.81, mag[i])

        peers.append(("imufusion Ahrs.update per sample from Python", timed(fusion_run, args.seconds) / n_samples * 1e6))
    except ImportError:
        print("imufusion not installed: pip install imufusion (dev extra) to compare")

    ref = dict(peers).get("vqf 9D updateBatch (C++)")
    print(f"{'implementation':48s} {'µs/update':>10s} {'× vqf batch':>12s}")
    for name, us in rows + peers:
        ratio = f"{us / ref:10.2f}×" if ref else "-"
        print(f"{name:48s} {us:10.2f} {ratio:>12s}")


if __name__ == "__main__":
    main()
