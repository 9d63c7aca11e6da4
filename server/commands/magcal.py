"""``bodycap magcal FILE [--segment S ...] [--window START:END] [-o OUT.json]``: magnetometer
calibration (hard and soft iron, ``estimators.magcal.fit``) of each segment of a recording.

Reads the raw samples of the session's ``/raw/<segment>`` channels (the exact wire bytes), fits
each segment's magnetometer samples over the whole recording or the ``--window`` (seconds from
the recording's first sample), and prints per segment the quality (direction coverage, residual,
field norm) or the reason of the refusal.  A segment whose node restarted in the window (more
than one clock id) is fitted on the samples of its last clock id.  The output JSON is
``{"suit", "segments": {segment: {"clock_id", "calibration"}}}``; each entry is what
``PUT /api/v1/suits/{suit}/segments/{segment}/magcal`` installs (refused segments are left out).  Rows of batches without magnetometer are left out; a row
with one bad axis counts as non-finite in the fit (``estimators.magcal`` refuses many of them).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def register(subparsers) -> None:
    p = subparsers.add_parser("magcal", help="magnetometer calibration of each segment of a recording",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("file", type=Path, metavar="FILE", help="session .mcap (complete or truncated)")
    p.add_argument("--segment", action="append", default=None, metavar="S",
                   help="only this segment (repeatable; default: every segment with magnetometer samples)")
    p.add_argument("--window", default=None, metavar="START:END",
                   help="seconds from the recording's first sample (either side may be empty: '10:', ':40')")
    p.add_argument("-o", "--output", type=Path, default=None, metavar="OUT.json",
                   help="write the calibrations there (default: print only)")
    p.set_defaults(func=run)


def parse_window(text: str | None) -> tuple[float, float]:
    """``"START:END"`` → (start, end) seconds; ValueError naming the problem."""
    if text is None:
        return 0.0, float("inf")
    start, sep, end = text.partition(":")
    if not sep:
        raise ValueError(f"--window {text!r}: expected START:END in seconds, e.g. 5:65")
    try:
        lo = float(start) if start.strip() else 0.0
        hi = float(end) if end.strip() else float("inf")
    except ValueError:
        raise ValueError(f"--window {text!r}: START and END must be numbers of seconds") from None
    if not (lo >= 0.0 and hi > lo):
        raise ValueError(f"--window {text!r}: need 0 <= START < END")
    return lo, hi


def read_segments(path: Path) -> tuple[str, dict]:
    """``(suit, {segment: (time_s (n,), clock_id (n,), mag (n,3))})`` from a session's raw
    channels; a sample's time is its payload's receive time."""
    import numpy as np

    from server.protocol import wire
    from server.session import layout
    from server.session.reader import iter_messages

    metadata: dict = {}
    raw: dict[str, tuple[list, list]] = {}
    for topic, msg in iter_messages(path, set(), ("/raw/",), metadata=metadata):
        times, payloads = raw.setdefault(topic[5:], ([], []))
        times.append(msg.log_time)
        payloads.append(msg.data)
    suit = metadata.get(layout.META_SESSION, {}).get("suit") or path.stem.rsplit("_", 1)[0]
    out = {}
    for seg, (times, payloads) in sorted(raw.items()):
        dec = wire.decode_batches(payloads)
        clocks = np.array([wire.HEADER.unpack_from(p, 0)[4] if len(p) >= wire.HEADER_SIZE else -1
                           for p in payloads], dtype=np.int64)
        recv = np.asarray(times, dtype=np.int64)
        out[seg] = (recv[dec.batch] / 1e9, clocks[dec.batch], dec.mag)
    return suit, out


def fit_segments(path: Path, segments: list[str] | None = None, window: tuple[float, float] = (0.0, float("inf"))
                 ) -> tuple[str, dict, dict]:
    """``(suit, fitted {segment: {"clock_id", "calibration"}}, refused {segment: reason})``."""
    import numpy as np

    from estimators import magcal

    suit, data = read_segments(path)
    starts = [t[0] for t, _, _ in data.values() if len(t)]
    t0 = min(starts) if starts else 0.0
    fitted, refused = {}, {}
    for seg in segments or sorted(data):
        if seg not in data:
            refused[seg] = "no raw samples of this segment in the recording"
            continue
        t, clock, mag = data[seg]
        rel = t - t0
        sel = (rel >= window[0]) & (rel <= window[1])
        if segments is None and not np.isfinite(mag[sel]).all(axis=1).any():
            continue  # a segment without magnetometer: not asked for, not shown
        if not sel.any():
            refused[seg] = "no samples in the window"
            continue
        last = int(clock[sel][-1])
        sel &= clock == last
        mag = mag[sel]
        mag = mag[~np.isnan(mag).all(axis=1)]  # batches without magnetometer; partly bad rows stay
        try:
            cal = magcal.fit(mag, node_id=f"{suit}/{seg}", clock_id=str(last))
        except magcal.MagCalibrationError as err:
            refused[seg] = str(err)
            continue
        fitted[seg] = {"clock_id": last, "calibration": cal.to_dict()}
    return suit, fitted, refused


def run(args: argparse.Namespace) -> int:
    if not args.file.is_file():
        print(f"bodycap magcal: {args.file} is not a file", file=sys.stderr)
        return 2
    try:
        window = parse_window(args.window)
        suit, fitted, refused = fit_segments(args.file, args.segment, window)
    except (ValueError, OSError) as err:
        print(f"bodycap magcal: {err}", file=sys.stderr)
        return 2
    if not fitted and not refused:
        print(f"bodycap magcal: {args.file} holds no magnetometer samples", file=sys.stderr)
        return 1
    for seg in sorted({*fitted, *refused}):
        if seg in fitted:
            c = fitted[seg]["calibration"]
            print(f"{seg}: ok  coverage {100.0 * c['coverage']:.0f} %  residual {c['residual_ut']:.2f} µT  "
                  f"field {c['field_norm_ut']:.1f} µT  offset [{', '.join(f'{v:.1f}' for v in c['offset_ut'])}] µT  "
                  f"({c['samples']} samples, clock id {fitted[seg]['clock_id']})")
        else:
            print(f"{seg}: refused  {refused[seg]}")
    if args.output is not None:
        doc = {"suit": suit, "segments": fitted}
        args.output.write_text(json.dumps(doc, indent=1) + "\n")
        print(f"wrote {args.output} ({len(fitted)} segment(s))")
    return 0 if fitted else 1
