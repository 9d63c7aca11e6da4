"""``bodycap analyze FILE [FILE ...] [-o DIR] [--labels "pre,post"]``: HTML report (plots embedded)
plus CSV of a session, or a comparison of two or more sessions.

One file: per joint range of motion, mean/peak angles and angular velocity on a uniform frame
series (irregular recorded frames resampled onto the grid; the report says how); per segment
data quality (drops, gaps, frame gaps, magnetic disturbance flags); gait, jumps and markers.
Two or more files (at most ``server.offline.compare.MAX_SESSIONS``): the sessions side by side
(normalised curves overlaid, ROM and gait tables with differences to the first file).  See
server/offline/analyze.py, server/offline/compare.py and docs/sessions.md for the definitions.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def register(subparsers) -> None:
    p = subparsers.add_parser("analyze", help="HTML + CSV report of a session, or a comparison of sessions",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("files", type=Path, nargs="+", metavar="FILE",
                   help="session .mcap (complete or truncated); two or more: a comparison, the first the reference")
    p.add_argument("-o", "--output", type=Path, default=None, metavar="DIR",
                   help="output directory (default <FILE stem>_analysis, or <first FILE stem>_comparison, "
                        "beside the (first) FILE)")
    p.add_argument("--labels", default=None, metavar="A,B,...",
                   help="comparison: the sessions' labels in the legends and columns, one per FILE, "
                        "comma-separated (default: each session's subject / trial, else its file stem)")
    p.add_argument("--body", default=None, metavar="PRESET|FILE",
                   help="one FILE: body model, a preset name or an anthropometry file (TOML or JSON: preset, "
                        "height_m, [lengths] measured in m; docs/skeleton.md) over the recorded one")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from server.offline import analyze, compare

    files = list(args.files)
    for f in files:
        if not f.is_file():
            print(f"bodycap analyze: {f} is not a file", file=sys.stderr)
            return 2
    try:
        if len(files) == 1:
            if args.labels is not None:
                print("bodycap analyze: --labels needs two or more files (a comparison)", file=sys.stderr)
                return 2
            paths = analyze.write_report(files[0], args.output, args.body)
        else:
            if args.body is not None:
                print("bodycap analyze: --body applies to one FILE, not to a comparison", file=sys.stderr)
                return 2
            compare.check_count(len(files))
            labels = compare.parse_labels(args.labels, len(files))
            paths = compare.write_report(files, args.output, labels)
    except compare.CompareError as err:
        print(f"bodycap analyze: {err}", file=sys.stderr)
        return 2
    except (ValueError, OSError) as err:
        print(f"bodycap analyze: {err}", file=sys.stderr)
        return 1
    for kind, path in paths.items():
        print(f"{kind:13s} {path}")
    return 0
