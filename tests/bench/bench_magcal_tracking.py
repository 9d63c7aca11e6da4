"""Benchmark of the hard-iron tracking: the live correction per drain and the offline pass.

Run: ``.venv/bin/python tests/bench/bench_magcal_tracking.py [--segments 17]``.

Live: ``server.live.magcal.MagCalStore.correct`` for ``--segments`` installed calibrations,
tracking off and on, on drains of one row per segment (one-sample payloads) and of ten rows per
segment (ten ranks).  Offline: ``server.offline.magcal.track_hard_iron`` over ``--segments``
segments of 10 minutes at 100 Hz.  Random samples around the field sphere; only the time is
measured.

This script only prints figures; it asserts nothing.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
import sys

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import numpy as np  # noqa: E402

from estimators.magcal import MagCalibration  # noqa: E402
from server.live.magcal import MagCalStore  # noqa: E402
from server.live.sink import NULL_SINK  # noqa: E402
from server.offline.magcal import track_hard_iron  # noqa: E402
from server.session.load import SegmentData  # noqa: E402


def sphere(rng, n, offset):
    d = rng.normal(size=(n, 3))
    return 48.0 * d / np.linalg.norm(d, axis=1, keepdims=True) + offset + rng.normal(0.0, 0.3, (n, 3))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--segments", type=int, default=17)
    ap.add_argument("--calls", type=int, default=2000)
    args = ap.parse_args()
    k = args.segments
    rng = np.random.default_rng(0)
    offset = np.array([10.0, 0.0, 0.0])
    for track in (False, True):
        store = MagCalStore(NULL_SINK)
        for i in range(k):
            store.install("s", f"g{i}", MagCalibration(offset, np.eye(3), 48.0), 5, i, track)
        for ranks in (1, 10):
            inst = np.tile(np.arange(k), ranks)
            rank = np.repeat(np.arange(ranks), k)
            clock = np.full(len(inst), 5)
            dt = np.full(len(inst), 0.01)
            mag = sphere(rng, len(inst), offset)
            store.correct(inst, clock, mag, rank, dt)
            t = time.perf_counter()
            for _ in range(args.calls):
                store.correct(inst, clock, mag, rank, dt)
            us = 1e6 * (time.perf_counter() - t) / args.calls
            print(f"live, tracking {'on ' if track else 'off'}: {k} segments x {ranks:2d} rows a drain: "
                  f"{us:6.0f} µs per correct()")
    n = 60000
    segs = {f"g{i}": SegmentData(np.arange(n) * 10000, np.arange(n), np.arange(n) * 0.01, np.zeros((n, 3)),
                                 np.zeros((n, 3)), sphere(rng, n, offset)) for i in range(k)}
    cals = {name: MagCalibration(offset, np.eye(3), 48.0) for name in segs}
    t = time.perf_counter()
    track_hard_iron(segs, cals, 100.0)
    print(f"offline: {k} segments x {n} samples (10 min at 100 Hz): {time.perf_counter() - t:.2f} s")


if __name__ == "__main__":
    main()
