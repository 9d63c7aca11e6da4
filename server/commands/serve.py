"""``bodycap serve``: the server process — zenoh runtime, HTTP API, session recorder.

This is part of the composition root (loaded by ``server.cli``): it may import ``api``.  It
wires :class:`server.live.runtime.Runtime` to a zenoh session, the recorder and the FastAPI app,
runs until SIGINT/SIGTERM and then stops everything in reverse order, always closing the zenoh
session (an open session with callback subscribers hangs interpreter exit).

:func:`run_server` is shared with ``bodycap demo``.  ``serve`` options left off the command line
come from ``BODYCAP_*`` environment variables, then from ``--config FILE`` (TOML), then from the
defaults (:mod:`server.commands.settings`; ``demo`` takes its options from the command line only).
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from contextlib import ExitStack

from server.protocol import keys
from server.protocol import zenoh_config

log = logging.getLogger("bodycap.serve")

SWITCH_INTERVAL_S = 0.0005


def register(subparsers) -> None:
    p = subparsers.add_parser("serve", help="run the server: zenoh ingest, fusion, frames, HTTP API, recording",
                              description="Run the bodycap server until Ctrl-C/SIGTERM.")
    add_server_arguments(p)
    p.add_argument("--config", default=None, metavar="FILE",
                   help="TOML file of settings (keys and BODYCAP_* variables: docs/configuration.md); "
                        "options given here override the environment, which overrides the file")
    from server.commands import settings

    settings.defer_defaults(p)  # options left off come from BODYCAP_*, then --config, then defaults
    p.set_defaults(func=main)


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


def admission_config(args: argparse.Namespace) -> dict:
    """The admission and bounds fields of ``RuntimeConfig`` from the options (ValueError if invalid)."""
    for name in ("max_suits", "max_segments", "max_queue_mb"):
        if getattr(args, name) <= 0:
            raise ValueError(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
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
    """The filter, staleness, calibration and history fields of ``RuntimeConfig`` (ValueError if invalid)."""
    for name in ("stale_after", "calibration_window", "history"):
        if getattr(args, name) <= 0:
            raise ValueError(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    return {"stale_after_s": args.stale_after, "calibration_window_s": args.calibration_window,
            "history_capacity": args.history, "filter_params": parse_filter_params(args.filter_param)}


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


def install_stop_signals() -> threading.Event:
    """An event set by SIGINT or SIGTERM (main thread only)."""
    stop = threading.Event()

    def handler(signum, frame):
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return stop


def status_line(view) -> str:
    """``suit: ok/total segs, rate Hz, drops, latency ms`` for every suit, on one line."""
    parts = []
    for s in view.suits():
        live = [g for g in s.segments if g.status in ("ok", "uncalibrated")]
        ok = sum(g.status == "ok" for g in s.segments)
        rate = sum(g.sample_rate_hz for g in live) / len(live) if live else 0.0
        drops = sum(sum(g.drops.values()) for g in s.segments)
        lat = sorted(g.latency_ms for g in live if g.latency_ms is not None)
        lat_s = f"{lat[len(lat) // 2]:.2f} ms" if lat else "-"
        cal = s.calibration or "uncalibrated"
        parts.append(f"{s.suit}: {ok}/{len(s.segments)} ok, {len(live)} live, {rate:.0f} Hz/seg, "
                     f"drops {drops}, fuse latency {lat_s}, frames {s.frames}, {cal}")
    return " | ".join(parts) if parts else "waiting for nodes…"


def run_server(args: argparse.Namespace, *, demo: bool = False,
               started: Callable[[object], None] | None = None,
               stopping: Callable[[], None] | None = None,
               stop: threading.Event | None = None) -> int:
    """Run the server until ``stop`` (default: SIGINT/SIGTERM); returns the exit code.

    ``started(runtime)`` runs once everything listens; ``stopping()`` runs first on shutdown,
    before the API, runtime, zenoh session and recorder are closed (in that order).
    """
    import zenoh

    from server.live.config import RuntimeConfig
    from server.live.runtime import Runtime

    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        check_suits(args.suits)
        http = parse_http(args.http)
        conf = zenoh_config.from_args(args, "server")
        config = RuntimeConfig(suits=args.suits, frame_rate_hz=args.rate, frame_delay_s=args.frame_delay,
                               orientation_rate_hz=args.orientation_rate, preset=args.preset,
                               height_m=args.height, auto_calibrate=args.auto_calibrate,
                               suit_presets=parse_suit_presets(args.suit_preset),
                               **admission_config(args), **tuning_config(args))
        recorder_kwargs = recorder_options(args)
        from server.live.ownership import resolve_server_id

        server_id = resolve_server_id(getattr(args, "server_id", None), args.sessions)
    except ValueError as err:
        print(f"bodycap: {err}", file=sys.stderr)
        return 2
    if stop is None:
        stop = install_stop_signals()
    # hand the GIL over every 0.5 ms (default 5 ms): the filter worker and the frame thread must
    # not wait behind each other, or behind the API, for whole milliseconds
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    with ExitStack() as stack:
        recorder = sessions = None
        if not args.no_record:
            from server.offline.service import RecordedSessions
            from server.session.recorder import Recorder

            recorder = Recorder(args.sessions, server_id=server_id, **recorder_kwargs)
            stack.callback(recorder.close)
            sessions = RecordedSessions(recorder, recorder.sessions_dir)
        try:
            session = zenoh.open(conf)
        except Exception as err:
            print(f"bodycap: cannot open zenoh session ({err}); is another server on the port? "
                  f"use --zenoh-listen", file=sys.stderr)
            return 1
        stack.callback(session.close)
        runtime = Runtime(session, config, recorder=recorder, server_id=server_id)
        stack.callback(runtime.close)
        # the HTTP app first (importing and starting it takes the GIL for a while), then the
        # zenoh subscriptions and threads, so the first samples do not queue behind start-up
        if http is not None:
            import api

            app = api.create_app(
                runtime, sessions=sessions, demo=demo,
                admin_token=os.environ.get("BODYCAP_ADMIN_TOKEN") or None,
                read_token=None if demo else (os.environ.get("BODYCAP_READ_TOKEN") or None),
                cors_origins=tuple(getattr(args, "cors_origin", ()) or ()),
            )
            try:
                server = api.HttpServer(app, http[0], http[1]).start()
            except (RuntimeError, ValueError) as err:
                print(f"bodycap: {err}", file=sys.stderr)
                return 1
            stack.callback(server.stop)
            runtime.ownership.api_url = getattr(args, "advertise_url", None) or server.url
            print(f"bodycap: HTTP API on {server.url}", flush=True)
        from server.live.ownership import ServerIdTaken

        try:
            runtime.start()
        except ServerIdTaken as err:
            print(f"bodycap: {err}", file=sys.stderr)
            return 1
        print(f"bodycap: server id {runtime.server_id}", flush=True)
        listen = args.zenoh_listen or ([zenoh_config.DEFAULT_ENDPOINT] if not args.zenoh_config else ["(config)"])
        print(f"bodycap: serving suits '{args.suits}' on zenoh {', '.join(listen)}", flush=True)
        if stopping is not None:
            stack.callback(stopping)
        if started is not None:
            started(runtime)
        _wait(runtime, stop, args.status_interval)
    return 0


def _wait(runtime, stop: threading.Event, interval: float) -> None:
    tty = sys.stdout.isatty()
    next_print = time.monotonic() + interval
    while not stop.wait(0.2):
        if interval > 0 and time.monotonic() >= next_print:
            next_print += interval
            line = status_line(runtime)
            if tty:
                print("\r\033[K" + line[: os.get_terminal_size().columns - 1], end="", flush=True)
            else:
                print(line, flush=True)
    if tty and interval > 0:
        print()


def main(args: argparse.Namespace) -> int:
    from server.commands import settings

    try:
        settings.resolve(args, settings.serve_model(), getattr(args, "config", None))
    except settings.SettingsError as err:
        print(f"bodycap: {err}", file=sys.stderr)
        return 2
    return run_server(args)
