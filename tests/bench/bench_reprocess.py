"""Benchmark of ``bodycap reprocess`` on a simulated 15-segment session (target: ≥ 200× real time).

Run: ``.venv/bin/python tests/bench/bench_reprocess.py [--seconds 60] [--zstd-level N] [--no-thread]``.

Records a simulated full-body suit (15 segments × 100 Hz, walking) through the real Recorder,
then times each phase of ``server.offline.reprocess.run`` in this one process (one core): reading the
raw payloads (``sessions.load_session(keep_raw=True)``: one pass that also keeps the ``/raw``
messages for the copy, payloads decoded together by ``wire.decode_batches``), estimation (one
``estimators.FilterBank`` of 15 instances, stepped sample after sample), calibration +
kinematics, writing the output session (the offline layout of docs/sessions.md: frames encoded a
block at a time as fixed-point JSON, zstd level ``reprocess.OUTPUT_ZSTD_LEVEL`` with
``reprocess.OUTPUT_ZSTD_PARAMS``, chunks compressed in a worker thread unless ``--no-thread``).
Besides wall time it prints the CPU time of the whole run (all threads): the one-core figure.
Beside it, the peers: the bare FilterBank stepping the same arrays (``step`` per sample, and
``step_series``: the estimation floor of this design) and ``vqf.offlineVQF`` (C++) over the same
samples, one segment after another.  Prints figures only; asserts nothing.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="session length (default 60 s)")
    ap.add_argument("--zstd-level", type=int, default=None,
                    help="zstd level of the output's chunks (default reprocess.OUTPUT_ZSTD_LEVEL)")
    ap.add_argument("--no-thread", action="store_true",
                    help="compress output chunks in the calling thread (reprocess.COMPRESS_IN_THREAD off)")
    args = ap.parse_args()

    import numpy as np

    from server.offline import reprocess
    from server.session import load as sessions
    from tests.sessions.helpers import simulated_session

    if args.zstd_level is not None:
        reprocess.OUTPUT_ZSTD_LEVEL = args.zstd_level
    if args.no_thread:
        reprocess.COMPRESS_IN_THREAD = False

    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        path = simulated_session(Path(tmp), duration_s=args.seconds, calibrate_at_s=2.5)
        print(f"session: 15 segments x 100 Hz x {args.seconds:g} s, {path.stat().st_size / 1e6:.1f} MB "
              f"(recorded in {time.perf_counter() - t:.1f} s)")
        out = Path(tmp) / "out.mcap"
        cpu = time.process_time()
        report = reprocess.run(path, out)
        cpu = time.process_time() - cpu
        dur = report.duration_s
        print(f"output: {report.frames} frames, {out.stat().st_size / 1e6:.1f} MB "
              f"(zstd level {reprocess.OUTPUT_ZSTD_LEVEL} {reprocess.OUTPUT_ZSTD_PARAMS or ''}, "
              f"{'worker thread' if reprocess.COMPRESS_IN_THREAD else 'no thread'})")
        compute = report.seconds["read"] + report.seconds["estimate"] + report.seconds["calibrate+kinematics"]
        print(f"\n{'phase':24s} {'seconds':>8s} {'x real time':>12s}")
        for phase, sec in report.seconds.items():
            print(f"{phase:24s} {sec:8.3f} {dur / sec:12.0f}")
        print(f"{'compute (no output)':24s} {compute:8.3f} {dur / compute:12.0f}")
        print(f"{'end to end':24s} {sum(report.seconds.values()):8.3f} {report.realtime_factor:12.0f}")
        print(f"{'end to end, CPU time':24s} {cpu:8.3f} {dur / cpu:12.0f}   (one core: all threads' CPU)")
        print(f"{'target':24s} {'':8s} {200:12d}")

        # peers on the same samples
        data = sessions.load_session(path, frames=False, orientations=False)
        import estimators

        segs = [data.segments[k] for k in sorted(data.segments)]
        n = min(len(s.t_us) for s in segs)
        gyr = np.stack([s.gyr[:n] for s in segs], axis=1)
        acc = np.stack([s.acc[:n] for s in segs], axis=1)
        mag = np.stack([s.mag[:n] for s in segs], axis=1)
        bank = estimators.FilterBank(100.0, len(segs))
        idx = np.arange(len(segs))
        dt = np.full(len(segs), 0.01)
        t = time.perf_counter()
        for j in range(n):
            bank.step(idx, gyr[j], acc[j], mag[j], dt)
        bank_s = time.perf_counter() - t
        bank = estimators.FilterBank(100.0, len(segs))
        t = time.perf_counter()
        bank.step_series(idx, gyr, acc, mag, np.full((n, len(segs)), 0.01))
        series_s = time.perf_counter() - t
        print(f"\n{'peer':24s} {'seconds':>8s} {'x real time':>12s} {'us/sample':>10s}")
        print(f"{'FilterBank.step alone':24s} {bank_s:8.3f} {n / 100 / bank_s:12.0f} {bank_s / (n * len(segs)) * 1e6:10.1f}")
        print(f"{'FilterBank.step_series':24s} {series_s:8.3f} {n / 100 / series_s:12.0f} "
              f"{series_s / (n * len(segs)) * 1e6:10.1f}")
        try:
            from vqf import offlineVQF

            t = time.perf_counter()
            for s in segs:
                offlineVQF(np.ascontiguousarray(s.gyr[:n]), np.ascontiguousarray(s.acc[:n]),
                           np.ascontiguousarray(s.mag[:n]), 0.01)
            v = time.perf_counter() - t
            print(f"{'vqf.offlineVQF (C++)':24s} {v:8.3f} {n / 100 / v:12.0f} {v / (n * len(segs)) * 1e6:10.1f}")
        except ImportError:
            print("vqf not installed: peer skipped")
        for note in report.notes:
            print("note:", note)


if __name__ == "__main__":
    main()
