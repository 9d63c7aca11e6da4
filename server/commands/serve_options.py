"""The options of ``bodycap serve`` (and ``demo``) and their parsing into the runtime's and the
recorder's settings.

Its own module so that the settings model (:mod:`server.commands.settings`), which is generated
from these options, and ``serve`` itself both take them from here without importing each other.
"""

from __future__ import annotations

import argparse

from server.protocol import keys
from server.protocol import zenoh_config


def add_server_arguments(p: argparse.ArgumentParser, *, demo: bool = False) -> None:
    zenoh_config.add_arguments(p)
    p.add_argument("--http", default="127.0.0.1:8000", metavar="HOST:PORT",
                   help="where the HTTP API listens (default 127.0.0.1:8000; 'off' disables it)")
    p.add_argument("--suits", default="*", metavar="KEYEXPR",
                   help="zenoh chunk expression of the suits this server owns (default '*': all)")
    p.add_argument("--rate", type=float, default=100.0, metavar="HZ", help="frame rate per suit (default 100)")
    p.add_argument("--frame-delay", type=float, default=0.0, metavar="S",
                   help="frames show the pose this long ago, interpolated (default 0: newest data)")
    p.add_argument("--orientation-rate", type=float, default=25.0, metavar="HZ",
                   help="rate of bodycap/<suit>/orientation/<segment> messages (default 25; pose frames "
                        "carry every orientation at the full frame rate)")
    p.add_argument("--preset", default="full_body", help="body model of new suits (default full_body)")
    p.add_argument("--suit-preset", action="append", default=[], metavar="SUIT=PRESET",
                   help="body model of one suit (repeatable), e.g. broad=arm")
    p.add_argument("--height", type=float, default=1.75, metavar="M", help="subject height (default 1.75)")
    p.add_argument("--body", default=None, metavar="FILE",
                   help="anthropometry file (TOML or JSON: preset, height_m, [lengths] of measured segment "
                        "lengths in m; [suits.NAME] tables per suit; docs/skeleton.md); its values replace "
                        "--preset and --height")
    p.add_argument("--allow-suit", action="append", default=None, metavar="SUIT",
                   help="admit only these suits (repeatable; default: every suit matching --suits)")
    p.add_argument("--max-suits", type=int, default=32, metavar="N",
                   help="suits held at once; samples of further new suits are dropped (default 32)")
    p.add_argument("--max-segments", type=int, default=32, metavar="N",
                   help="segments held per suit (default 32; only the body model's segments are admitted)")
    p.add_argument("--max-queue-mb", type=float, default=64.0, metavar="MB",
                   help="memory of samples waiting for the filter (default 64); beyond it they are dropped")
    p.add_argument("--evict-after", type=float, default=60.0, metavar="S",
                   help="forget a segment silent this long, then its suit with its calibration "
                        "(default 60; 0: never)")
    p.add_argument("--auto-calibrate", choices=("n-pose", "t-pose"), default="n-pose" if demo else None,
                   help="calibrate each suit once, as soon as it has streamed long enough while still"
                        + (" (demo default n-pose)" if demo else " (default: off; use the API)"))
    p.add_argument("--sessions", default="sessions", metavar="DIR", help="recording directory (default ./sessions)")
    p.add_argument("--server-id", default=None, metavar="NAME",
                   help="this server's id on the zenoh network, in owner tokens, status and session ids "
                        "(default: generated once and kept in DIR/server-id of --sessions)")
    p.add_argument("--advertise-url", default=None, metavar="URL",
                   help="API URL other servers' directories link to (default: the --http address)")
    p.add_argument("--no-record", action="store_true", help="do not record sessions")
    p.add_argument("--status-interval", type=float, default=1.0 if demo else 0.0, metavar="S",
                   help="print a one-line live status every S seconds (0: never)")
    if not demo:
        p.add_argument("--cors-origin", action="append", default=[], metavar="ORIGIN",
                       help="browser origin allowed to call the API (repeatable; none by default)")
    add_tuning_arguments(p)
    p.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")


def add_tuning_arguments(p: argparse.ArgumentParser) -> None:
    """Filter, staleness, calibration, history and recording settings (defaults of the runtime)."""
    from server.live.config import RuntimeConfig

    d = RuntimeConfig()
    p.add_argument("--stale-after", type=float, default=d.stale_after_s, metavar="S",
                   help=f"a segment without a sample for this long is stale (default {d.stale_after_s:g})")
    p.add_argument("--calibration-window", type=float, default=d.calibration_window_s, metavar="S",
                   help=f"live window a calibration averages (default {d.calibration_window_s:g})")
    p.add_argument("--history", type=int, default=d.history_capacity, metavar="N",
                   help=f"filter outputs kept per segment (default {d.history_capacity})")
    p.add_argument("--filter-param", action="append", default=[], metavar="NAME=VALUE",
                   help="override one parameter of the filter (repeatable), e.g. acc_tau=2; "
                        "names: estimators/params.py Params")
    p.add_argument("--idle-timeout", type=float, default=5.0, metavar="S",
                   help="a recording ends after this long without raw data (default 5)")
    p.add_argument("--min-stream", type=float, default=1.0, metavar="S",
                   help="a suit's session file opens once it has streamed this long (default 1)")
    p.add_argument("--max-recording-suits", type=int, default=64, metavar="N",
                   help="suits recorded at once (default 64)")
    p.add_argument("--lsl", action="store_true",
                   help="also send each suit's markers on a Lab Streaming Layer stream (needs pylsl: "
                        "pip install 'bodycap[lsl]')")


def parse_http(value: str) -> tuple[str, int] | None:
    if value.lower() == "off":
        return None
    host, sep, port = value.rpartition(":")
    if not sep or not host or not port.isdigit() or not (0 <= int(port) < 65536):
        raise ValueError(f"--http must be HOST:PORT (e.g. 127.0.0.1:8000) or 'off', got {value!r}")
    return host, int(port)


def parse_suit_presets(values: list[str]) -> dict[str, str]:
    """``["broad=arm", …]`` → ``{"broad": "arm"}`` (presets are checked when the suit appears)."""
    import skeleton

    out = {}
    for value in values:
        suit, sep, preset = value.partition("=")
        if not sep:
            raise ValueError(f"--suit-preset must be SUIT=PRESET, got {value!r}")
        if preset not in skeleton.PRESETS:
            raise ValueError(f"--suit-preset {value!r}: unknown preset {preset!r} (known: {', '.join(skeleton.PRESETS)})")
        out[keys.check_name(suit, "suit")] = preset
    return out


def body_config(args: argparse.Namespace, suit_presets: dict[str, str]) -> dict:
    """The body fields of ``RuntimeConfig`` (``preset``, ``height_m``, ``lengths``,
    ``suit_bodies``) from ``--preset``, ``--height`` and ``--body FILE`` (ValueError naming the
    file and the key if invalid)."""
    from skeleton import anthropometry
    from skeleton.model import BodyModelError, check_height

    import skeleton

    if args.preset not in skeleton.PRESETS:
        raise ValueError(f"--preset: unknown preset {args.preset!r} (known: {', '.join(skeleton.PRESETS)})")
    try:
        height = check_height(args.height)
    except BodyModelError as err:
        raise ValueError(f"--height: {err}") from None
    out = {"preset": args.preset, "height_m": height, "lengths": {}, "suit_bodies": {}}
    path = getattr(args, "body", None)
    if not path:
        return out
    try:
        found = anthropometry.load(path, preset=args.preset)
        top = found.default
        preset = top.preset or args.preset
        height = top.height_m if top.height_m is not None else height
        anthropometry.body_model(preset, height, top.lengths)  # the lengths fit the preset
        lengths = dict(top.lengths or {})
        out.update(preset=preset, height_m=height, lengths=lengths)
        for name in found.suits:
            keys.check_name(name, "suit")
            spec = found.for_suit(name)
            suit_preset = spec.preset or suit_presets.get(name, preset)
            suit_height = spec.height_m if spec.height_m is not None else height
            suit_lengths = spec.lengths if spec.lengths is not None else (lengths if suit_preset == preset else {})
            try:
                anthropometry.body_model(suit_preset, suit_height, suit_lengths)
            except BodyModelError as err:
                raise BodyModelError(f"{found.source}: suits.{name}.{err}") from None
            out["suit_bodies"][name] = (suit_preset, suit_height, dict(suit_lengths))
    except BodyModelError as err:
        raise ValueError(f"--body {path}: {err}") from None
    return out


def _require_positive(args: argparse.Namespace, *names: str) -> None:
    for name in names:
        if getattr(args, name) <= 0:
            raise ValueError(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")


def admission_config(args: argparse.Namespace) -> dict:
    """The admission and bounds fields of ``RuntimeConfig`` from the options (ValueError if invalid)."""
    _require_positive(args, "max_suits", "max_segments", "max_queue_mb")
    if args.evict_after < 0:
        raise ValueError(f"--evict-after must be 0 (never) or positive, got {args.evict_after}")
    allowed = None if args.allow_suit is None else tuple(keys.check_name(s, "suit") for s in args.allow_suit)
    return {"allowed_suits": allowed, "max_suits": args.max_suits, "max_segments_per_suit": args.max_segments,
            "max_queue_bytes": int(args.max_queue_mb * 1024 * 1024),
            "evict_after_s": args.evict_after or None}


def parse_filter_params(values: list[str]) -> dict[str, float | bool]:
    """``["acc_tau=2", …]`` → ``{"acc_tau": 2.0}``, names checked against the filter's parameters."""
    from estimators.params import Params

    known = Params.names()
    out: dict[str, float | bool] = {}
    for value in values:
        name, sep, text = value.partition("=")
        name = name.strip()
        if not sep or name not in known:
            raise ValueError(f"--filter-param must be NAME=VALUE with NAME one of {', '.join(known)}; got {value!r}")
        if isinstance(getattr(Params(), name), bool):
            if text.strip().lower() not in ("true", "false", "1", "0"):
                raise ValueError(f"--filter-param {name} takes true or false, got {text!r}")
            out[name] = text.strip().lower() in ("true", "1")
        else:
            try:
                out[name] = float(text)
            except ValueError:
                raise ValueError(f"--filter-param {name} takes a number, got {text!r}") from None
    return out


def tuning_config(args: argparse.Namespace) -> dict:
    """The filter, staleness, calibration, history and LSL fields of ``RuntimeConfig`` (ValueError if invalid)."""
    _require_positive(args, "stale_after", "calibration_window", "history")
    if getattr(args, "lsl", False):
        from server.live.lsl import available

        problem = available()
        if problem:
            raise ValueError(f"--lsl: {problem}")
    return {"stale_after_s": args.stale_after, "calibration_window_s": args.calibration_window,
            "history_capacity": args.history, "filter_params": parse_filter_params(args.filter_param),
            "lsl_markers": bool(getattr(args, "lsl", False))}


def recorder_options(args: argparse.Namespace) -> dict:
    """Keyword arguments of ``Recorder`` from the options (ValueError if invalid)."""
    for name in ("idle_timeout", "min_stream", "max_recording_suits"):
        if getattr(args, name) <= 0:
            raise ValueError(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    return {"idle_timeout_s": args.idle_timeout, "min_stream_s": args.min_stream,
            "max_recording_suits": args.max_recording_suits}


def check_suits(expr: str) -> str:
    """Validate ``--suits``: one key-expression chunk (a name, ``*``, or e.g. ``lab-$*``)."""
    import zenoh

    if "/" in expr or not expr:
        raise ValueError(f"--suits must be one key-expression chunk (e.g. 'suit1', '*', 'lab-$*'), got {expr!r}")
    try:
        zenoh.KeyExpr(keys.imu_pattern(expr))
    except Exception as err:
        raise ValueError(f"--suits {expr!r} is not a valid zenoh key expression: {err}") from None
    return expr
