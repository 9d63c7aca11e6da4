"""``bodycap body estimate FILE [--body PRESET|FILE] [-o OUT.json]``: leg segment lengths from a
recorded walk (``skeleton.autobone``), written as an anthropometry file that ``--body`` takes.

The session's orientations are those ``bodycap analyze`` uses (recorded frames on the grid, else
the raw samples re-fused and calibrated from the recorded events); the feet's gyroscopes give
the double supports.  Only the lengths the walk makes observable are written (thighs and
shanks); the report on stderr gives each length with its uncertainty and says which were kept
from the height model and why.  Without a usable walk nothing is written and the exit status
is 1.  Method and limits: docs/skeleton.md, "Automatic segment lengths".
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def register(subparsers) -> None:
    p = subparsers.add_parser("body", help="body model tools: estimate leg lengths from a recorded walk",
                              description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="body_command", metavar="ACTION", required=True)
    e = sub.add_parser("estimate", help="leg lengths from a recorded walk, as an anthropometry file",
                       description=__doc__.split("\n\n")[0])
    e.add_argument("file", type=Path, metavar="FILE", help="session .mcap with a walk (complete or truncated)")
    e.add_argument("--body", default=None, metavar="PRESET|FILE",
                   help="the height model: a preset name or an anthropometry file over the recorded body "
                        "(default: as recorded); its leg-length sum anchors the scale")
    e.add_argument("-o", "--output", type=Path, default=None, metavar="OUT",
                   help="write the anthropometry file (JSON) here (default: print it on stdout)")
    e.set_defaults(func=run)


def estimate(path: Path, body: str | None = None):
    """``(LengthEstimate, model, preset name or None)`` of a session file."""
    import numpy as np

    from server.offline import analyze, gait_report
    from server.session import load
    from skeleton import PRESETS
    from skeleton.autobone import estimate_lengths, refused
    from skeleton.translation import FEET

    data = load.load_session(Path(path), frames=True, orientations=False)
    notes: list[str] = []
    series, _source, _info = analyze.analysis_series(data, notes, body)
    if series is None or not len(series.t):
        raise ValueError("the session has no orientation series: " + "; ".join(notes or ["nothing recorded"]))
    model = series.model
    preset = str(data.config.get("body_model") or model.name)
    preset = preset if preset in PRESETS else (model.name if model.name in PRESETS else None)
    q = {}
    for s, v in series.q.items():  # only calibrated, fresh orientations take part
        st = series.status.get(s)
        ok = np.ones(len(series.t), dtype=bool) if st is None else np.asarray(st) == "ok"
        q[s] = np.where(ok[:, None], np.asarray(v, dtype=float), np.nan)
    if not any(np.isfinite(v).any() for v in q.values()):
        return refused(model, "no calibrated frames: leg lengths not observable"), model, preset
    gyr = {f: gait_report.foot_gyr(data, series, f) if f in model else None for f in FEET}
    return estimate_lengths(model, series.t, q, gyr), model, preset


def run(args: argparse.Namespace) -> int:
    if not args.file.is_file():
        print(f"bodycap body estimate: {args.file} is not a file", file=sys.stderr)
        return 2
    try:
        est, model, preset = estimate(args.file, args.body)
    except (ValueError, OSError) as err:
        print(f"bodycap body estimate: {err}", file=sys.stderr)
        return 1
    print(f"{est.note}; scale: {est.scale}", file=sys.stderr)
    for name, v in est.lengths.items():
        if v.observable:
            print(f"  {name:12s} {v.value_m:.3f} ± {v.uncertainty_m:.3f} m  (height model {v.model_m:.3f} m)",
                  file=sys.stderr)
    kept = sorted({v.note for v in est.lengths.values() if not v.observable})
    for note in kept:
        names = [n for n, v in est.lengths.items() if not v.observable and v.note == note]
        print(f"  kept: {', '.join(names)} — {note}", file=sys.stderr)
    if not est.estimated:
        print("bodycap body estimate: no length observable, nothing written", file=sys.stderr)
        return 1
    doc = {"height_m": round(model.height_m, 4),
           "lengths": {n: round(v, 4) for n, v in est.estimated.items()}}
    if preset is not None:
        doc = {"preset": preset} | doc
    text = json.dumps(doc, indent=2) + "\n"
    if args.output is None:
        sys.stdout.write(text)
    else:
        args.output.write_text(text, encoding="utf-8")
        print(f"anthropometry {args.output}", file=sys.stderr)
    return 0
