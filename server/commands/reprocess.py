"""``bodycap reprocess FILE [--method M] [--param k=v ...] -o OUT.mcap``: rerun a session offline.

Estimation (any estimator method, e.g. ``two-stage-ekf-offline``, with parameters), calibration
(from the recorded calibration events' windows, or the recorded calibration) and kinematics, on
the recorded raw samples; writes a new session file with a progress bar on stderr.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def register(subparsers) -> None:
    import estimators

    p = subparsers.add_parser("reprocess", help="rerun estimation, calibration and kinematics offline",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("file", type=Path, metavar="FILE", help="session .mcap (complete or truncated)")
    p.add_argument("-o", "--output", type=Path, required=True, metavar="OUT.mcap")
    p.add_argument("--method", default="two-stage-ekf", choices=estimators.METHODS)
    p.add_argument("--param", action="append", default=[], metavar="KEY=VALUE",
                   help="estimator parameter (repeatable), e.g. --param acc_adapt=0.5")
    p.add_argument("--calibration", default="auto", choices=("auto", "events", "recorded", "none"),
                   help="auto (default): recompute from the recorded calibration events' windows, "
                        "else the recorded calibration; events; recorded; none")
    p.add_argument("--frame-rate", type=float, default=None, help="frame rate of the output (default: recorded)")
    p.add_argument("--body", default=None, metavar="PRESET|FILE",
                   help="body model: a preset name, or an anthropometry file (TOML or JSON: preset, height_m, "
                        "[lengths] measured in m; docs/skeleton.md) over the recorded one (default: as recorded)")
    p.add_argument("--copy-imu", action="store_true", help="also copy the per-sample /imu channels")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from server.offline import reprocess
    from server.offline.progress import Progress

    if not args.file.is_file():
        print(f"bodycap reprocess: {args.file} is not a file", file=sys.stderr)
        return 2
    bars: list[Progress] = []

    def bar(label: str) -> Progress:
        if bars:
            bars[-1].done()
        bars.append(Progress(f"{label:9s}"))
        return bars[-1]

    try:
        params = reprocess.parse_params(args.param)
        report = reprocess.run(args.file, args.output, method=args.method, params=params,
                               calibration=args.calibration,
                               frame_rate_hz=args.frame_rate, body=args.body, copy_imu=args.copy_imu,
                               progress_factory=bar)
    except (ValueError, TypeError, FileExistsError, OSError) as err:
        print(f"\nbodycap reprocess: {err}", file=sys.stderr)
        return 1
    if bars:
        bars[-1].done()
    print(report.text())
    return 0
