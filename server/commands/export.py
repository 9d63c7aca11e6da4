"""``bodycap export FILE --format bvh|csv|sto [-o OUT]``: segment orientations of a session.

Uses the skeleton package's writers (BVH for animation tools, CSV with joint angles, OpenSim
``.sto`` orientations for OpenSense).  Takes the recorded skeleton frames, or reprocesses the
raw samples when the file has none (e.g. a recovered file cut before the first frame).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

FORMATS = ("bvh", "csv", "sto")


def register(subparsers) -> None:
    p = subparsers.add_parser("export", help="export a session as BVH, CSV or OpenSim .sto",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("file", type=Path, metavar="FILE", help="session .mcap (complete or truncated)")
    p.add_argument("--format", required=True, choices=FORMATS)
    p.add_argument("-o", "--output", type=Path, default=None, metavar="OUT",
                   help="output file (default FILE with the format's extension)")
    p.add_argument("--body", default=None, metavar="PRESET", help="body model preset (default: the recorded one)")
    p.set_defaults(func=run)


def export(path: Path, fmt: str, out: Path, preset: str | None = None) -> tuple[int, str]:
    """Write the export; returns ``(frames, source)``."""
    import skeleton
    from skeleton import export as writers

    from server import reprocess, sessions

    if fmt not in FORMATS:
        raise ValueError(f"unknown format {fmt!r}: choose bvh, csv or sto")
    data = sessions.load_session(path, frames=True, orientations=False)
    t, q, model, source = reprocess.segment_series(data, preset)
    if len(t) < 2:
        raise ValueError(f"{path} has fewer than 2 frames to export")
    rate = float(1.0 / np.median(np.diff(t)))
    rel = t - t[0]
    if fmt == "bvh":
        positions = skeleton.forward_kinematics(model, q)
        writers.write_bvh(out, model, q, rate, root_positions=positions[model.root.name])
    elif fmt == "csv":
        writers.write_csv(out, rel, q, skeleton.joint_angles(model, q))
    else:
        writers.write_sto(out, rel, q, rate)
    return len(t), source


def run(args: argparse.Namespace) -> int:
    if not args.file.is_file():
        print(f"bodycap export: {args.file} is not a file", file=sys.stderr)
        return 2
    out = args.output or args.file.with_suffix(f".{args.format}")
    try:
        frames, source = export(args.file, args.format, out, args.body)
    except (ValueError, OSError) as err:
        print(f"bodycap export: {err}", file=sys.stderr)
        return 1
    print(f"{out} ({frames} frames from {source})")
    return 0
