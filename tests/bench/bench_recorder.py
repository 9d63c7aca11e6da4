"""Benchmark of the recorder: how many raw samples per second its thread writes, by batch size.

Run: ``.venv/bin/python tests/bench/bench_recorder.py [--seconds 3]``.

Feeds pre-encoded 15-segment batches into a real ``Recorder`` from the calling thread as fast as
the queue takes them (as the runtime would), and measures until the queue is drained and the
file closed: samples/s written, the mean ``raw()`` call time seen by the caller, and the file
size per sample.  Beside it, the live-pipeline scale target of 30 000 samples/s (20 suits × 15
segments × 100 Hz).  Prints figures only; asserts nothing.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))


def run(batch: int, seconds: float) -> tuple[float, float, float, int]:
    from server.protocol import wire
    from server.session.recorder import Recorder
    from tests.sessions.helpers import SEGMENTS15, make_payload

    base = [wire.decode_batch(make_payload(i, 0, batch)) for i in range(15)]
    with tempfile.TemporaryDirectory() as tmp:
        rec = Recorder(tmp, max_queue=10**7)
        n_calls, k = 0, 0
        t0 = time.perf_counter()
        put = 0.0
        while time.perf_counter() - t0 < seconds:
            for i, seg in enumerate(SEGMENTS15):
                b = base[i]
                bb = wire.Batch(b.clock_id, k * batch, b.t_us + 10_000 * batch * k, b.gyr, b.acc, b.mag)
                p = bb.encode()
                t = time.perf_counter()
                rec.raw("bench", seg, p, bb, time.time_ns())
                put += time.perf_counter() - t
                n_calls += 1
            k += 1
        rec.close()
        total = time.perf_counter() - t0
        size = sum(f.stat().st_size for f in Path(tmp).glob("*.mcap"))
        dropped = sum(rec.status()["dropped"].values())
    samples = n_calls * batch
    return samples / total, put / n_calls * 1e6, size / samples, dropped


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=3.0)
    args = ap.parse_args()
    print(f"{'batch':>5s} {'samples/s':>10s} {'vs 30k target':>14s} {'raw() us':>9s} {'bytes/sample':>13s} {'dropped':>8s}")
    for batch in (1, 5, 10):
        rate, call_us, per_sample, dropped = run(batch, args.seconds)
        print(f"{batch:5d} {rate:10.0f} {rate / 30000:13.1f}x {call_us:9.1f} {per_sample:13.1f} {dropped:8d}")


if __name__ == "__main__":
    main()
