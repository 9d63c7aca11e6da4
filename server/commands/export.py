"""bodycap export FILE --format bvh|csv|sto|c3d [-o OUT]: segment orientations of a session.

Resampled onto a uniform grid at the session's frame rate, from the first calibrated frame on
(--include-uncalibrated keeps every frame, flagged).  --opensim-model rajagopal2015 names the
.sto columns after the OpenSense model's bodies (--map SEGMENT=BODY to change one) and writes
the IMU placer and IMU inverse-kinematics setup files beside it.  Argument parsing only; the
exports are server.offline.export.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from server.offline.export import FORMATS, ExportError, export_session


def register(subparsers) -> None:
    from skeleton.opensim import MODELS

    p = subparsers.add_parser("export", help="export a session as BVH, CSV, OpenSim .sto or C3D",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("file", type=Path, metavar="FILE", help="session .mcap (complete or truncated)")
    p.add_argument("--format", required=True, choices=FORMATS)
    p.add_argument("-o", "--output", type=Path, default=None, metavar="OUT",
                   help="output file (default FILE with the format's extension)")
    p.add_argument("--body", default=None, metavar="PRESET|FILE",
                   help="body model: a preset name, or an anthropometry file (TOML or JSON: preset, height_m, "
                        "[lengths] measured in m; docs/skeleton.md) over the recorded one (default: as recorded)")
    p.add_argument("--include-uncalibrated", action="store_true",
                   help="keep the frames before the first calibration (flagged uncalibrated)")
    p.add_argument("--opensim-model", choices=sorted(MODELS), default=None,
                   help="sto: name the columns after this OpenSim model's bodies and write the IMU placer "
                        "and IMU IK setup files")
    p.add_argument("--opensim-model-file", default=None, metavar="OSIM",
                   help="sto: the model file the setup files name (default: the model's usual file name)")
    p.add_argument("--map", action="append", default=None, metavar="SEGMENT=BODY",
                   help="sto: map a segment to another body (SEGMENT= leaves it out); repeatable")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from skeleton.opensim import parse_map

    if not args.file.is_file():
        print(f"bodycap export: {args.file} is not a file", file=sys.stderr)
        return 2
    out = args.output or args.file.with_suffix(f".{args.format}")
    try:
        report = export_session(args.file, args.format, out, args.body,
                                include_uncalibrated=args.include_uncalibrated,
                                opensim_model=args.opensim_model, mapping=parse_map(args.map),
                                opensim_model_file=args.opensim_model_file)
    except (ExportError, ValueError, OSError) as err:
        print(f"bodycap export: {err}", file=sys.stderr)
        return 1
    print(f"{out} ({report.frames} frames from {report.source})")
    for f in report.files[1:]:
        print(f"{f} (beside it)")
    for note in report.notes:
        print(f"note: {note}")
    return 0
