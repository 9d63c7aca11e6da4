"""``bodycap replay FILE [--speed X]``: republish a recorded session's raw samples over zenoh.

The live server (or any subscriber) then sees the session again, as if its nodes were back,
with the session's calibration.  Each run publishes the node clocks under fresh clock ids, so
a server takes a replay for restarted nodes (``--same-clock-ids``: the recorded bytes as they
are).  Takes the same zenoh options as every zenoh command (--zenoh-connect …).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from server.protocol import zenoh_config


def register(subparsers) -> None:
    p = subparsers.add_parser("replay", help="republish a recorded session's raw samples over zenoh",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("file", type=Path, metavar="FILE", help="session .mcap (complete or truncated)")
    p.add_argument("--speed", type=float, default=1.0,
                   help="time scale: 2 = twice as fast; 0 = as fast as possible (default 1)")
    p.add_argument("--suit", default=None, help="publish under this suit name (default: the recorded one)")
    p.add_argument("--segments", default=None, help="comma-separated segments to replay (default all)")
    p.add_argument("--no-liveliness", action="store_true", help="do not declare node liveliness tokens")
    p.add_argument("--same-clock-ids", action="store_true",
                   help="publish the recorded payloads byte for byte (default: fresh clock ids per run, "
                        "so a server does not take the replay for repeated samples)")
    p.add_argument("--no-calibration", action="store_true",
                   help="do not send the recorded calibrations to the server (bodycap/<suit>/calibration)")
    zenoh_config.add_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import zenoh

    from server.offline import replay
    from server.commands.serve import install_stop_signals
    from server.offline.progress import Progress

    if not args.file.is_file():
        print(f"bodycap replay: {args.file} is not a file", file=sys.stderr)
        return 2
    if args.speed < 0:
        print("bodycap replay: --speed must be >= 0", file=sys.stderr)
        return 2
    try:
        suit = replay.session_suit(args.file) if args.suit is None else args.suit
        config = zenoh_config.from_args(args, "node")
    except ValueError as err:
        print(f"bodycap replay: {err}", file=sys.stderr)
        return 2
    segments = {s.strip() for s in args.segments.split(",") if s.strip()} if args.segments else None
    stop = install_stop_signals()
    bar = Progress(f"replay {args.file.name}")
    with zenoh.open(config) as session:
        try:
            report = replay.replay(args.file, session, speed=args.speed, suit=suit, segments=segments,
                                   liveliness=not args.no_liveliness, fresh_clock_ids=not args.same_clock_ids,
                                   calibration=not args.no_calibration, stop=stop, progress=bar)
        except ValueError as err:
            print(f"\nbodycap replay: {err}", file=sys.stderr)
            return 2
    bar.done()
    for problem in report.calibration_errors:
        print(f"bodycap replay: {problem}", file=sys.stderr)
    print(f"bodycap replay: {report.total} payloads of {len(report.payloads)} segments of suit "
          f"{report.suit} over {report.duration_s:.1f} s, {report.calibrations} calibrations"
          + (" (interrupted)" if report.stopped else ""),
          file=sys.stderr)
    return 130 if report.stopped else 0
