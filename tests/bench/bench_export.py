"""Benchmark of the exports of a recorded session: CSV, BVH, OpenSim .sto and C3D.

Run: ``.venv/bin/python tests/bench/bench_export.py [--minutes 10] [--formats csv,bvh,sto,c3d]``.

A ``--minutes`` simulated 15-segment walking session (``full_body``, 100 Hz, calibrated after
2.5 s) is recorded through the real ``Recorder`` into a temporary directory
(``tests.sessions.helpers.simulated_session``, 10 samples per message; raw samples and events,
no frames), and reprocessed (``server.offline.reprocess.run``) into a file with the uniform frame
series.  Each format is exported from both by ``server.offline.export.export`` — what
``bodycap export`` runs — into the same directory: wall time and process CPU time of each
export alone, and the output's size.  From the raw-only file an export reprocesses the samples
itself (``source`` ``reprocessed``); from the other it reads the recorded frames, as from a live
recording (``server.session.load.load_frame_series``: arrays).  Before the exports, the CPU time
of reading that file's frames as arrays and as one document per frame (``load_session``) is
printed side by side.  A format whose library is missing (C3D needs ``ezc3d``) is reported as such.

This script only prints figures; it asserts nothing.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

SUFFIX = {"csv": ".csv", "bvh": ".bvh", "sto": ".sto", "c3d": ".c3d"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--formats", default="csv,bvh,sto,c3d")
    args = ap.parse_args()

    from server.offline import export, reprocess
    from tests.sessions.helpers import simulated_session

    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        raw_only = simulated_session(Path(d), duration_s=60.0 * args.minutes, calibrate_at_s=2.5, batch=10)
        print(f"recorded a simulated {args.minutes:g}-minute 15-segment session in "
              f"{time.perf_counter() - t0:.1f} s: {raw_only.stat().st_size / 1e6:.1f} MB")
        t0 = time.perf_counter()
        framed = Path(d) / "framed.mcap"
        reprocess.run(raw_only, framed)
        print(f"reprocessed it into a file with the frame series in {time.perf_counter() - t0:.1f} s: "
              f"{framed.stat().st_size / 1e6:.1f} MB")
        compare_loads(framed)
        for label, path in (("recorded frames", framed), ("raw samples only", raw_only)):
            print(f"\nexport of the file with {label}")
            export_all(export, path, Path(d), args.formats.split(","))


def compare_loads(path: Path) -> None:
    """CPU time of reading the recorded frames as arrays and as one document per frame."""
    from server.session import load

    c0 = time.process_time()
    series = load.load_frame_series(path)
    arrays = time.process_time() - c0
    c0 = time.process_time()
    data = load.load_session(path, frames=True, orientations=False)
    documents = time.process_time() - c0
    print(f"\nreading the {len(series)} frames: load_frame_series (arrays) {arrays:.2f} s CPU, "
          f"load_session (a document per frame, and the raw samples) {documents:.2f} s CPU "
          f"({documents / arrays:.1f}x); {len(data.frames)} documents")


def export_all(export, path: Path, d: Path, formats: list[str]) -> None:
    print(f"{'format':>6s} {'wall s':>7s} {'CPU s':>7s} {'output MB':>10s}  result")
    for fmt in formats:
        out = Path(d) / f"export{SUFFIX.get(fmt, '.' + fmt)}"
        w0, c0 = time.perf_counter(), time.process_time()
        try:
            result = export.export(path, fmt, out)
        except ImportError as exc:
            print(f"{fmt:>6s} {'—':>7s} {'—':>7s} {'—':>10s}  not run: {exc}")
            continue
        w, c = time.perf_counter() - w0, time.process_time() - c0
        size = sum(p.stat().st_size for p in Path(d).glob("export*")) / 1e6
        for p in Path(d).glob("export*"):
            p.unlink()
        print(f"{fmt:>6s} {w:7.2f} {c:7.2f} {size:10.1f}  {str(result)[:60]}")


if __name__ == "__main__":
    main()
