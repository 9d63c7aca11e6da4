"""``bodycap export FILE --format bvh|csv|sto [-o OUT]``: segment orientations of a session.

Argument parsing only; the exports are :mod:`server.offline.export`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from server.offline.export import FORMATS, export


def register(subparsers) -> None:
    p = subparsers.add_parser("export", help="export a session as BVH, CSV or OpenSim .sto",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("file", type=Path, metavar="FILE", help="session .mcap (complete or truncated)")
    p.add_argument("--format", required=True, choices=FORMATS)
    p.add_argument("-o", "--output", type=Path, default=None, metavar="OUT",
                   help="output file (default FILE with the format's extension)")
    p.add_argument("--body", default=None, metavar="PRESET", help="body model preset (default: the recorded one)")
    p.set_defaults(func=run)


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
