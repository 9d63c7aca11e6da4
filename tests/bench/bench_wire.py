"""Benchmark: wire decode (one numpy frombuffer) beside a naive per-sample struct.unpack loop.

Prints µs per batch and per sample for several batch sizes, with and without magnetometer,
and the ratio naive / numpy.  Both decoders do the same header and CRC checks and return the
same arrays.  Not a test: run ``.venv/bin/python tests/bench/bench_wire.py`` (a few seconds).
"""

from __future__ import annotations

import struct
import sys
import timeit
import zlib
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from server.protocol.wire import HEADER, decode_batch, encode_batch  # noqa: E402


def naive_decode(payload: bytes):
    """The obvious decoder: struct.unpack per sample, then arrays (same checks as decode_batch)."""
    magic, version, flags, count, clock_id, seq = HEADER.unpack_from(payload, 0)
    if magic != b"BCAP" or version != 1:
        raise ValueError("bad header")
    has_mag = bool(flags & 1)
    sample = struct.Struct("<q9f" if has_mag else "<q6f")
    if len(payload) != HEADER.size + count * sample.size + 4:
        raise ValueError("bad length")
    if zlib.crc32(payload[:-4]) != struct.unpack_from("<I", payload, len(payload) - 4)[0]:
        raise ValueError("bad crc")
    t, gyr, acc, mag = [], [], [], []
    for i in range(count):
        v = sample.unpack_from(payload, HEADER.size + i * sample.size)
        if i and v[0] <= t[-1]:
            raise ValueError("time backwards")
        t.append(v[0])
        gyr.append(v[1:4])
        acc.append(v[4:7])
        if has_mag:
            mag.append(v[7:10])
    return (clock_id, seq, np.array(t, dtype=np.int64), np.array(gyr), np.array(acc),
            np.array(mag) if has_mag else None)


def per_call_us(fn, payload, budget_s=0.25):
    number = max(1, int(budget_s / max(timeit.timeit(lambda: fn(payload), number=1), 1e-7)))
    best = min(timeit.repeat(lambda: fn(payload), number=number, repeat=3))
    return best / number * 1e6


def main() -> int:
    rng = np.random.default_rng(0)
    print(f"{'samples':>8} {'mag':>4} {'bytes':>7} | {'numpy µs/batch':>14} {'naive µs/batch':>14} | "
          f"{'numpy µs/sample':>15} {'naive µs/sample':>15} | {'naive/numpy':>11}")
    for n in (1, 10, 100, 1024):
        for has_mag in (True, False):
            payload = encode_batch(1, 0, 10_000 * np.arange(n), rng.normal(size=(n, 3)),
                                   rng.normal(size=(n, 3)), rng.normal(size=(n, 3)) if has_mag else None)
            fast = decode_batch(payload)
            slow = naive_decode(payload)
            assert np.array_equal(fast.gyr, slow[3]) and np.array_equal(fast.t_us, slow[2])
            t_fast = per_call_us(decode_batch, payload)
            t_slow = per_call_us(naive_decode, payload)
            print(f"{n:>8} {'yes' if has_mag else 'no':>4} {len(payload):>7} | {t_fast:>14.2f} {t_slow:>14.2f} | "
                  f"{t_fast / n:>15.3f} {t_slow / n:>15.3f} | {t_slow / t_fast:>10.1f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
