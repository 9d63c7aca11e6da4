"""``bodycap analyze FILE [-o DIR]``: an HTML report (plots embedded) plus CSV of a session.

Per joint range of motion, mean/peak angles and angular velocity on a uniform frame series
(irregular recorded frames resampled onto the grid; the report says how); per segment data
quality (drops, gaps, frame gaps, magnetic disturbance flags).  See server/offline/analyze.py
and docs/sessions.md for the definitions.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def register(subparsers) -> None:
    p = subparsers.add_parser("analyze", help="HTML + CSV report of a session",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("file", type=Path, metavar="FILE", help="session .mcap (complete or truncated)")
    p.add_argument("-o", "--output", type=Path, default=None, metavar="DIR",
                   help="output directory (default <FILE stem>_analysis beside FILE)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from server.offline import analyze

    if not args.file.is_file():
        print(f"bodycap analyze: {args.file} is not a file", file=sys.stderr)
        return 2
    try:
        paths = analyze.write_report(args.file, args.output)
    except (ValueError, OSError) as err:
        print(f"bodycap analyze: {err}", file=sys.stderr)
        return 1
    for kind, path in paths.items():
        print(f"{kind:13s} {path}")
    return 0
