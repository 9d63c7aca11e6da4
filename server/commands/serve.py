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

from server.commands.serve_options import (add_server_arguments, admission_config, body_config, check_suits,
                                           parse_http, parse_suit_presets, recorder_options, tuning_config)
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
        suit_presets = parse_suit_presets(args.suit_preset)
        config = RuntimeConfig(suits=args.suits, frame_rate_hz=args.rate, frame_delay_s=args.frame_delay,
                               orientation_rate_hz=args.orientation_rate, auto_calibrate=args.auto_calibrate,
                               suit_presets=suit_presets, **body_config(args, suit_presets),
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
