"""Speed of the filters: µs per segment-update, beside vqf's and imufusion's per-sample cost.

- ``estimators.estimate`` on a whole recording (one call of the compiled kernel when it is built)
  beside ``vqf.VQF.updateBatch`` on the same recording, as a ratio (goal ≤ 1.0);
- the FilterBank on both backends (the compiled C kernel when it is built, and the fallback
  without it: one scalar reference per instance, ``backend="python"``) for each bank size, per
  segment-update (the live path steps every segment of every suit per sample; the bank's
  construction and its first, initialising step are not timed);
- the live per-sample step (``FilterBank.step``) with the kernel loaded by ``ctypes.CDLL`` (the
  GIL released during the call, what the bank uses) and by ``ctypes.PyDLL`` (the GIL kept).

Run: ``.venv/bin/python tests/bench/bench_filters.py [--seconds S]``.  Prints one table; every
figure comes from this run, on the same synthetic 100 Hz recording, so the ratios compare like
with like on a noisy machine.  Times are the CPU time of the measuring thread (a busy machine
preempts it without counting), best of several runs; the ``estimate()``/VQF ratios come from
runs of the two taken in turn.  Not a test: nothing here asserts a time.
"""

from __future__ import annotations

import argparse
import ctypes
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import estimators  # noqa: E402
from estimators import FilterBank, TwoStageEKF, bank as bank_module  # noqa: E402
from estimators.bank import kernel_status  # noqa: E402
from estimators.evaluation.simulation import rotation_table  # noqa: E402
from estimators.frames import GRAVITY  # noqa: E402


clock = time.thread_time


def timed(fn, min_seconds: float) -> float:
    """Best-of-3 CPU time of ``fn`` (each run at least ``min_seconds`` total via repetition)."""
    best = float("inf")
    for _ in range(3):
        t0 = clock()
        reps = 0
        while True:
            fn()
            reps += 1
            if clock() - t0 >= min_seconds:
                break
        best = min(best, (clock() - t0) / reps)
    return best


def timed_inner(fn, min_seconds: float) -> float:
    """:func:`timed` for a function that returns the CPU time of its own measured part."""
    best = float("inf")
    for _ in range(3):
        spent, reps, t0 = 0.0, 0, clock()
        while True:
            spent += fn()
            reps += 1
            if clock() - t0 >= min_seconds:
                break
        best = min(best, spent / reps)
    return best


def paired(fns: dict, min_seconds: float) -> dict:
    """Best single-run CPU time of each function, the functions taken in turn (so a busy spell of
    the machine falls on all of them alike) until every one has had ``min_seconds``."""
    best = {k: float("inf") for k in fns}
    spent = 0.0
    while spent < min_seconds * len(fns):
        for k, fn in fns.items():
            t0 = clock()
            fn()
            dt = clock() - t0
            best[k] = min(best[k], dt)
            spent += dt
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

    g_all, a_all, m_all = (np.ascontiguousarray(x) for x in (rec.gyr, rec.acc, rec.mag))
    whole_fns = {"9D": lambda: estimators.estimate(g_all, a_all, m_all, 100.0),
                 "6D": lambda: estimators.estimate(g_all, a_all, None, 100.0)}
    try:
        from vqf import VQF

        whole_fns["vqf 9D"] = lambda: VQF(0.01).updateBatch(g_all, a_all, m_all)
        whole_fns["vqf 6D"] = lambda: VQF(0.01).updateBatch(g_all, a_all)
    except ImportError:
        pass
    whole = {k: v / len(g_all) * 1e6 for k, v in paired(whole_fns, 2 * args.seconds).items()}
    for name in ("9D", "6D"):
        rows.append((f"estimate() two-stage-ekf {name}, whole recording", whole[name]))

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
    backends = ["python", "c"] if available else ["python"]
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

            def bank_run(g=g, a=a, m=m, idx=idx, dt=dt, n=n, steps=steps, backend=backend) -> float:
                # a server builds its bank once: construction and the first step (which only
                # initialises every instance) are outside the timed part
                bank = FilterBank(100.0, n, backend=backend)
                bank.step(idx, g[0], a[0], m[0], dt)
                t0 = clock()
                for i in range(1, steps):
                    bank.step(idx, g[i], a[i], m[i], dt)
                return clock() - t0

            per = timed_inner(bank_run, args.seconds) / ((steps - 1) * n) * 1e6
            rows.append((f"FilterBank N={n} ({backend})", per))

    call_cost: list[tuple[str, float]] = []
    if available:
        for n in (1, 17):
            for dll in (ctypes.CDLL, ctypes.PyDLL):
                lib = bank_module._Kernel(dll).get()
                g1, a1, m1 = (np.repeat(x[:200, None, :], n, axis=1) for x in (gyr, acc, mag))
                idx = np.arange(n)

                def live_steps(lib=lib, g1=g1, a1=a1, m1=m1, idx=idx, n=n):
                    bank = FilterBank(100.0, n, backend="c")
                    bank._lib = lib
                    for i in range(200):
                        bank.step(idx, g1[i], a1[i], m1[i])

                call_cost.append((f"FilterBank.step N={n}, kernel via {dll.__name__}", timed(live_steps, args.seconds) / 200 * 1e6))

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
                ahrs.update(gyr[i] * 57.29577951308232, acc[i] / GRAVITY, mag[i])

        peers.append(("imufusion Ahrs.update per sample from Python", timed(fusion_run, args.seconds) / n_samples * 1e6))
    except ImportError:
        print("imufusion not installed: pip install imufusion (dev extra) to compare")

    ref = dict(peers).get("vqf 9D updateBatch (C++)")
    print(f"{'implementation':48s} {'µs/update':>10s} {'× vqf batch':>12s}")
    for name, us in rows + peers:
        ratio = f"{us / ref:10.2f}×" if ref else "-"
        print(f"{name:48s} {us:10.2f} {ratio:>12s}")
    print()
    for name in ("9D", "6D"):
        if f"vqf {name}" in whole:
            ours, theirs = whole[name], whole[f"vqf {name}"]
            print(f"estimate() {name} / VQF updateBatch {name}, same {len(g_all)}-sample recording: "
                  f"{ours:.3f} / {theirs:.3f} µs/sample = {ours / theirs:.2f} (goal <= 1.0)")
    bank256 = dict(rows).get("FilterBank N=256 (c)")
    if bank256 is not None:
        print(f"FilterBank N=256 (c): {bank256:.3f} µs per segment-update")
    for name, us in call_cost:
        print(f"{name}: {us:.2f} µs per call")


if __name__ == "__main__":
    main()
