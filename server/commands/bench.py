"""``bodycap bench accuracy --broad DIR``: the accuracy table on BROAD trials, with the peers.

Prints total RMSE per trial and per group and the mean total/heading/inclination for the
project's methods beside VQF (9D, 6D, offline) and x-io Fusion, all computed in this run, and
writes the same figures as JSON (``--json FILE``, default ``bench-accuracy.json``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _split(text: str | None):
    return None if text is None else [t.strip() for t in text.split(",") if t.strip()]


def _parse_params(pairs: list[str]) -> dict:
    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep:
            raise ValueError(f"--param expects KEY=VALUE, got {pair!r}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def register(subparsers) -> None:
    p = subparsers.add_parser("bench", help="benchmarks (accuracy on BROAD)", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="bench", metavar="BENCH")
    a = sub.add_parser("accuracy", help="accuracy of every method on BROAD trials, beside VQF and x-io Fusion")
    a.add_argument("--broad", type=Path, required=True, metavar="DIR", help="folder with BROAD *.hdf5 trials")
    a.add_argument("--methods", default=None, help="comma-separated methods (default: all of ours)")
    a.add_argument("--peers", default=None, help="comma-separated peers (default: vqf-9d,vqf-6d,vqf-offline-9d,xio-fusion-9d; '' for none)")
    a.add_argument("--param", action="append", default=[], metavar="KEY=VALUE", help="filter parameter override (repeatable)")
    a.add_argument("--json", type=Path, default=Path("bench-accuracy.json"), help="where to write the JSON report")
    a.set_defaults(func=run_accuracy)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def run_accuracy(args: argparse.Namespace) -> int:
    from estimators.evaluation import benchmark

    try:
        params = _parse_params(args.param)
        report = benchmark.run(
            args.broad, methods=_split(args.methods), peers=_split(args.peers), params=params,
            progress=lambda name: print(f"  done: {name}", file=sys.stderr, flush=True),
        )
    except (FileNotFoundError, ValueError, TypeError) as exc:
        print(f"bodycap bench accuracy: {exc}", file=sys.stderr)
        return 2
    print(benchmark.format_table(report))
    args.json.write_text(json.dumps(report, indent=2))
    print(f"JSON written to {args.json}")
    return 0
