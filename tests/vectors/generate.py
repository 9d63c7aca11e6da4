"""Writes the golden wire-format vectors (NAME.json + NAME.bin) in this folder.

The committed files are the truth; this script only documents how they were made.  It builds
the bytes with a plain ``struct.pack`` reference writer, independent of ``server.protocol.wire``'s numpy
encoder, and refuses to write anything if the two disagree.  Run from the repository root:
``.venv/bin/python tests/vectors/generate.py``.  It must never overwrite a vector silently with
different bytes: pass ``--force`` to do that on purpose (a wire-format change).

JSON layout: ``name``, ``description``, ``clock_id``, ``seq``, ``t_us`` (ints), ``gyr``/``acc``/
``mag`` (rows of 3 numbers — the exact float32 values — or the strings "nan", "inf", "-inf";
``mag`` is null when absent), ``size`` and ``hex`` (the payload).
"""

from __future__ import annotations

import json
import math
import struct
import sys
import zlib
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1]))

from server.protocol.wire import encode_batch  # noqa: E402

F32_MAX = float(np.finfo(np.float32).max)
F32_TINY = float(np.finfo(np.float32).tiny)  # smallest normal
F32_SUB = float(np.float32(1e-45))  # smallest subnormal
NAN = float("nan")


def reference_bytes(clock_id, seq, t_us, gyr, acc, mag) -> bytes:
    """The format written out field by field (docs/wire-format.md), for cross-checking."""
    flags = 1 if mag is not None else 0
    out = bytearray(struct.pack("<4sBBHIQ", b"BCAP", 1, flags, len(t_us), clock_id, seq))
    for i, t in enumerate(t_us):
        out += struct.pack("<q", t)
        out += struct.pack("<3f", *gyr[i]) + struct.pack("<3f", *acc[i])
        if mag is not None:
            out += struct.pack("<3f", *mag[i])
    out += struct.pack("<I", zlib.crc32(bytes(out)))
    return bytes(out)


def to_json_value(x: float):
    x = float(np.float32(x))
    if math.isnan(x):
        return "nan"
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return x


def rows(a):
    return None if a is None else [[to_json_value(v) for v in row] for row in a]


def dump(doc: dict) -> str:
    """JSON with one key per line and one sample (row) per line: diff-friendly and compact."""
    lines = []
    for key, value in doc.items():
        if isinstance(value, list) and len(value) > 1:
            inner = ",\n  ".join(json.dumps(x, separators=(",", ":")) for x in value)
            lines.append(f' "{key}": [\n  {inner}\n ]')
        else:
            lines.append(f" {json.dumps(key)}: {json.dumps(value)}")
    return "{\n" + ",\n".join(lines) + "\n}\n"


def vectors():
    rng = np.random.default_rng(4)
    yield dict(
        name="one_sample_mag",
        description="one sample with magnetometer, a device at rest, z up",
        clock_id=1, seq=0, t_us=[1_000_000],
        gyr=[[0.01, -0.02, 0.005]], acc=[[0.1, -0.2, 9.81]], mag=[[20.5, 5.25, -42.0]],
    )
    yield dict(
        name="one_sample_no_mag",
        description="one sample, 6-D node (magnetometer flag clear, 32-byte sample)",
        clock_id=2, seq=41, t_us=[123_456_789],
        gyr=[[1.5, 0.0, -3.25]], acc=[[0.0, 9.81, 0.0]], mag=None,
    )
    n = 100
    t = 5_000_000 + 10_000 * np.arange(n)
    yield dict(
        name="walk_100_mag",
        description="100 samples at 100 Hz with noise-like values and magnetometer",
        clock_id=0x12345678, seq=1000, t_us=[int(v) for v in t],
        gyr=rng.normal(0, 1.5, (n, 3)).tolist(),
        acc=(rng.normal(0, 2.0, (n, 3)) + [0, 0, 9.81]).tolist(),
        mag=(rng.normal(0, 2.0, (n, 3)) + [0, 20, -40]).tolist(),
    )
    n = 1024
    k = np.arange(n)
    yield dict(
        name="max_1024_no_mag",
        description="the largest batch: 1024 samples, no magnetometer",
        clock_id=0xCAFEF00D, seq=2**32 + 7, t_us=[int(v) for v in 10**12 + 2_500 * k],
        gyr=np.stack([k / 8 - 64, -k / 16, (k % 7) - 3.0], axis=1).tolist(),
        acc=np.stack([(k % 5) * 0.5, k / 1024, 9.8125 + 0 * k], axis=1).tolist(),
        mag=None,
    )
    yield dict(
        name="edge_values_mag",
        description="extremes: int64 timestamp range, uint32/uint64 maxima, -0.0, float32 max, "
        "smallest normal and subnormal, and an all-NaN mag row (no reading for that sample)",
        clock_id=0xFFFFFFFF, seq=2**64 - 1,
        t_us=[-(2**63), -1, 0, 1, 2**62, 2**63 - 1],
        gyr=[[-0.0, 0.0, 1 / 3], [F32_MAX, -F32_MAX, F32_TINY], [F32_SUB, -F32_SUB, 1e-30],
             [3.14159265, -2.71828183, 1e30], [0.1, 0.2, 0.3], [-1.0, -1.0, -1.0]],
        acc=[[9.81, -9.81, 0.0], [1e-38, 1e38, -1e38], [0.5, 0.25, 0.125],
             [F32_MAX, F32_MAX, F32_MAX], [-F32_TINY, -0.0, 0.0], [123456.789, -0.001, 7.0]],
        mag=[[NAN, NAN, NAN], [40.0, -40.0, 0.0], [F32_SUB, F32_TINY, -F32_MAX],
             [NAN, NAN, NAN], [1e-5, 1e5, -1e-5], [25.0, 0.0, -45.0]],
    )
    n = 6
    mag = np.array([[18.0 + i, 3.0 - i, -41.0] for i in range(n)])
    mag[1::2] = NAN
    yield dict(
        name="mag_half_rate",
        description="magnetometer at half the gyroscope rate: every other mag row all-NaN",
        clock_id=77, seq=600, t_us=[int(v) for v in 20_000_000 + 5_000 * np.arange(n)],
        gyr=[[0.1 * i, -0.05 * i, 0.0] for i in range(n)],
        acc=[[0.0, 0.0, 9.81 - 0.01 * i] for i in range(n)],
        mag=mag.tolist(),
    )


def main(force: bool) -> int:
    for v in vectors():
        f32 = {k: None if v[k] is None else np.asarray(v[k], dtype=np.float64).astype(np.float32)
               for k in ("gyr", "acc", "mag")}
        ref = reference_bytes(v["clock_id"], v["seq"], v["t_us"], f32["gyr"], f32["acc"], f32["mag"])
        got = encode_batch(v["clock_id"], v["seq"], v["t_us"], v["gyr"], v["acc"], v["mag"])
        if ref != got:
            raise SystemExit(f"{v['name']}: server.protocol.wire.encode_batch disagrees with the reference writer")
        doc = dict(
            name=v["name"], description=v["description"], clock_id=v["clock_id"], seq=v["seq"],
            t_us=v["t_us"], gyr=rows(f32["gyr"]), acc=rows(f32["acc"]), mag=rows(f32["mag"]),
            size=len(ref), hex=ref.hex(),
        )
        bin_path = HERE / f"{v['name']}.bin"
        if bin_path.exists() and bin_path.read_bytes() != ref and not force:
            raise SystemExit(f"{bin_path.name} would change; pass --force if the format changed on purpose")
        bin_path.write_bytes(ref)
        (HERE / f"{v['name']}.json").write_text(dump(doc))
        print(f"{v['name']}: {len(ref)} bytes")
    return 0


if __name__ == "__main__":
    sys.exit(main("--force" in sys.argv[1:]))
