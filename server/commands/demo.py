"""``bodycap demo``: the whole system on one machine, running until Ctrl-C.

Starts the server (zenoh runtime on loopback, HTTP API and web viewer on
http://127.0.0.1:8000 in demo mode, recording to ``./sessions``), then a simulated 15-segment
suit as a separate process (``bodycap node sim``, exactly as hardware nodes publish), calibrates
the suit automatically during its initial N-pose, and prints a one-line live status (rate,
drops, latency).  With ``--broad DIR`` (skipped when the directory is absent) a BROAD trial is
replayed as a second suit, ``broad``.

On Ctrl-C or SIGTERM the node processes are stopped first, then the API, runtime, zenoh
session and recorder — every session is closed.  Part of the composition root (may import
``api``).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from server.protocol import zenoh_config
from server.commands.serve import install_stop_signals, run_server
from server.commands.serve_options import add_server_arguments, parse_http

DEMO_SUIT = "demo"


def register(subparsers) -> None:
    p = subparsers.add_parser("demo", help="server + API + recorder + a simulated 15-segment suit, until Ctrl-C",
                              description="Run everything on one machine (loopback only).")
    add_server_arguments(p, demo=True)
    p.add_argument("--motion", default="walk", help="motion of the simulated suit (default walk)")
    p.add_argument("--n-pose-s", type=float, default=5.0, metavar="S",
                   help="seconds the simulated subject holds the N-pose first (default 5)")
    p.add_argument("--broad", default=None, metavar="DIR",
                   help="also replay a BROAD trial from DIR as suit 'broad' (ignored when DIR is absent)")
    p.set_defaults(func=main)


def node_command(*args: str) -> list[str]:
    """The command line running ``bodycap <args>`` with this interpreter (installed or not)."""
    return [sys.executable, "-m", "server.cli", *args]


def _connect_args(args: argparse.Namespace) -> list[str]:
    """``--zenoh-connect`` options reaching the server's listen endpoints (from options or file)."""
    listen = json.loads(zenoh_config.from_args(args, "server").get_json("listen/endpoints") or "[]")
    out: list[str] = []
    for endpoint in listen or [zenoh_config.DEFAULT_ENDPOINT]:
        out += ["--zenoh-connect", endpoint.replace("0.0.0.0", "127.0.0.1").replace("[::]", "[::1]")]
    return out


def _broad_trial(directory: str | None, quiet: bool = False) -> Path | None:
    if not directory:
        return None
    path = Path(directory)
    if not path.is_dir():
        if not quiet:
            print(f"bodycap demo: BROAD directory {path} not found; replaying no trial", file=sys.stderr)
        return None
    trials = sorted(path.glob("*.hdf5"))
    return trials[0] if trials else None


def viewer_hint(http: str) -> str:
    """Where the viewer is, from the ``--http`` value the server was started with."""
    address = parse_http(http)
    if address is None:
        return "the HTTP API is off (--http off)"
    host, port = address
    if port == 0:
        return "the viewer is at the HTTP API address printed above"
    shown = f"[{host}]" if ":" in host else ("127.0.0.1" if host in ("0.0.0.0", "") else host)
    return f"open http://{shown}:{port}"


def main(args: argparse.Namespace) -> int:
    if _broad_trial(args.broad, quiet=True) is not None:
        args.suit_preset = [*args.suit_preset, "broad=arm"]  # one forearm sensor: show an arm
    stop = install_stop_signals()
    children: list[subprocess.Popen] = []

    def start_nodes(_runtime) -> None:
        connect = _connect_args(args)
        children.append(subprocess.Popen(node_command(
            "node", "sim", "--suit", DEMO_SUIT, "--motion", args.motion, "--n-pose-s", str(args.n_pose_s),
            *connect)))
        trial = _broad_trial(args.broad)
        if trial is not None:
            children.append(subprocess.Popen(node_command(
                "node", "replay", str(trial), "--suit", "broad", "--segment", "forearm_r", "--loop", *connect)))
        print(f"bodycap demo: simulated suit '{DEMO_SUIT}' started"
              + (f", replaying {trial.name} as suit 'broad'" if trial is not None else "")
              + f"; {viewer_hint(args.http)} — Ctrl-C to stop", flush=True)

    try:
        return run_server(args, demo=True, started=start_nodes, stopping=lambda: stop_children(children),
                          stop=stop)
    finally:
        stop_children(children)  # also when the server failed to start


def stop_children(children: list[subprocess.Popen], timeout_s: float = 5.0) -> None:
    """SIGTERM each child (they close their sessions), then SIGKILL whatever is left."""
    for child in children:
        if child.poll() is None:
            child.terminate()
    deadline = time.monotonic() + timeout_s
    for child in children:
        try:
            child.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait()
