"""``bodycap router``: a zenoh router (the Python zenoh session in router mode), until Ctrl-C/SIGTERM.

A router forwards for every session connected to it and for other routers (``deploy/README.md``,
"How zenoh connects things"): nodes, servers and viewers connect to it instead of to each other.
It listens on ``--listen`` endpoints (default ``tcp/127.0.0.1:7447``; ``tcp/0.0.0.0:7447`` for
a lab network) and connects to ``--connect`` endpoints (other sites' routers).  ``--config FILE``
loads a zenoh JSON5 configuration first (e.g. ``deploy/zenoh/router.json5``); the endpoint
options then replace its ``listen``/``connect`` endpoints, and the mode is always ``router``.
Without a file, multicast scouting is off, as everywhere in bodycap.

Exit status: 0 after SIGINT/SIGTERM, 1 when zenoh cannot open the router (e.g. an endpoint that
cannot be bound), 2 for invalid options.  ``zenohd`` does the same job natively, with plugins and
lower overhead, for large sites.
"""

from __future__ import annotations

import argparse
import json
import re
import sys

from server.protocol import zenoh_config


def register(subparsers) -> None:
    p = subparsers.add_parser("router", help="run a zenoh router that nodes, servers and viewers connect to",
                              description="Run a zenoh router (router mode) until Ctrl-C/SIGTERM.")
    p.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help=f"endpoint to listen on (repeatable; default {zenoh_config.DEFAULT_ENDPOINT}, "
                        "e.g. tcp/0.0.0.0:7447 for every interface)")
    p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="endpoint of another router to connect to (repeatable; default none)")
    p.add_argument("--config", default=None, metavar="FILE",
                   help="zenoh JSON5 configuration file (--listen/--connect replace its endpoints)")
    p.set_defaults(func=main)


def router_config(listen: list[str] | None, connect: list[str] | None, config_file: str | None):
    """The zenoh configuration of the router (ValueError naming the problem)."""
    if config_file is None:
        listen = listen if listen is not None else [zenoh_config.DEFAULT_ENDPOINT]
        connect = connect if connect is not None else []
    config = zenoh_config.build_config("server", listen=listen, connect=connect, config_file=config_file)
    config.insert_json5("mode", json.dumps("router"))
    return config


def _endpoints(config, key: str) -> list[str]:
    try:
        return json.loads(config.get_json(f"{key}/endpoints") or "[]") or []
    except Exception:  # a config file may give per-mode endpoints ({router: [...], ...})
        return []


def main(args: argparse.Namespace) -> int:
    import zenoh

    from server.commands.serve import install_stop_signals

    try:
        config = router_config(args.listen, args.connect, args.config)
    except ValueError as err:
        print(f"bodycap router: {err}", file=sys.stderr)
        return 2
    listen, connect = _endpoints(config, "listen"), _endpoints(config, "connect")
    stop = install_stop_signals()
    try:
        session = zenoh.open(config)
    except Exception as err:
        reason = re.sub(r" at \S+\.rs:\d+", "", str(err))  # zenoh's source locations say nothing here
        print(f"bodycap router: cannot start on {', '.join(listen) or '(config)'}: {reason} "
              f"(is another router or server on the port? choose one with --listen)", file=sys.stderr)
        return 1
    try:
        print(f"bodycap router: zid {session.info.zid()}, listening on {', '.join(listen) or '(config)'}"
              + (f", connecting to {', '.join(connect)}" if connect else "") + "; Ctrl-C to stop", flush=True)
        while not stop.wait(0.5):
            pass
    finally:
        session.close()
    print("bodycap router: stopped", flush=True)
    return 0
