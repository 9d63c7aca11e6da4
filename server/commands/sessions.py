"""``bodycap sessions list|recover``: the recorded sessions in a directory, and crash recovery.

``list`` prints one line per session (id, state, duration, samples, size, labels) or JSON;
``recover FILE [-o OUT]`` copies every complete record of a (truncated) file into a new valid,
indexed MCAP file with a summary and prints what it kept.  Never modifies FILE.
"""

from __future__ import annotations

import argparse
import json
import sys
from datetime import datetime, timezone
from pathlib import Path

DEFAULT_DIR = "sessions"


def register(subparsers) -> None:
    p = subparsers.add_parser("sessions", help="list recorded sessions, recover a truncated file",
                              description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="sessions_command", metavar="ACTION")
    ls = sub.add_parser("list", help="list the sessions in a directory")
    ls.add_argument("--sessions", default=DEFAULT_DIR, metavar="DIR",
                    help=f"sessions directory (default ./{DEFAULT_DIR}/)")
    ls.add_argument("--json", action="store_true", help="print JSON instead of a table")
    ls.set_defaults(func=run_list)
    rc = sub.add_parser("recover", help="rewrite a truncated session into a valid, indexed file")
    rc.add_argument("file", type=Path, metavar="FILE")
    rc.add_argument("-o", "--output", type=Path, default=None, metavar="OUT",
                    help="output file (default FILE with .recovered.mcap)")
    rc.set_defaults(func=run_recover)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def run_list(args: argparse.Namespace) -> int:
    from server.session import store as sessions

    directory = Path(args.sessions)
    if not directory.is_dir():
        print(f"error: no sessions directory {directory} (use --sessions DIR)", file=sys.stderr)
        return 1
    infos = sessions.list_sessions(directory)
    if args.json:
        print(json.dumps([i.model_dump() for i in infos], indent=2))
        return 0
    if not infos:
        print(f"no sessions in {directory}")
        return 0
    print(f"{'id':40s} {'state':9s} {'start (UTC)':19s} {'duration':>9s} {'samples':>9s} {'size':>9s}  labels")
    for i in infos:
        start = datetime.fromtimestamp(i.start_time, tz=timezone.utc).strftime("%Y-%m-%d %H:%M:%S")
        labels = ", ".join(f"{k}={v}" for k, v in i.labels.model_dump().items() if v)
        print(f"{i.id:40s} {i.state:9s} {start:19s} {i.duration_s:8.1f}s {i.raw_samples:9d} "
              f"{_size(i.size_bytes):>9s}  {labels}")
    return 0


def run_recover(args: argparse.Namespace) -> int:
    from server.session import store as sessions

    if not args.file.is_file():
        print(f"error: {args.file} is not a file", file=sys.stderr)
        return 1
    try:
        report = sessions.recover(args.file, args.output)
    except (FileExistsError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(report.text())
    return 0


def _size(n: int) -> str:
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1024 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return str(n)
