"""Benchmark: CPU of bodycap-c-node beside the Python node (``bodycap node sim``), and the
server's receive → fused latency for the C node's samples.

Run: ``.venv/bin/python tests/bench/bench_c_node.py [--segments 15] [--rate 100] [--seconds 10]``
(after ``make c-node``).  One ``bodycap serve`` listens on a free loopback port; the C node and
the Python node each publish ``--segments`` segments at ``--rate`` Hz (batches of 10) to it, one
after the other, each for ``--seconds``.  A node's CPU (user + system, from /proc) over the
window is printed as CPU-seconds per second per 1 000 samples/s (100 % of one core = 1.0), with
the server's median ``latency_ms`` (receive to fused) of that node's segments from its status.

This script only prints figures; it asserts nothing and touches only loopback.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve()
REPO = HERE.parents[2]
sys.path.insert(0, str(REPO / "tests"))
sys.path.insert(0, str(REPO))

from pipeline_helpers import client_session, free_port, query_status, spawn, stop, wait_until  # noqa: E402

C_NODE = REPO / "clients" / "c" / "build" / "bodycap-c-node"
FULL_BODY = ["pelvis", "torso", "head", "upper_arm_l", "upper_arm_r", "forearm_l", "forearm_r", "hand_l",
             "hand_r", "thigh_l", "thigh_r", "shank_l", "shank_r", "foot_l", "foot_r"]
TICK = os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK


def measure(name, proc, session, suit, segments, seconds, samples_per_s):
    wait_until(lambda: _live(session, suit, segments), 30.0)
    c0, t0 = cpu_s(proc.pid), time.monotonic()
    wait_until(lambda: time.monotonic() - t0 >= seconds, seconds + 1)
    c1, t1 = cpu_s(proc.pid), time.monotonic()
    lat = [s["latency_ms"] for s in _status(session, suit)["segments"]
           if s["name"] in segments and s["latency_ms"] is not None]
    load = (c1 - c0) / (t1 - t0)
    shown = f"{statistics.median(lat):.2f} ms" if lat else "n/a (the server reported none)"
    print(f"{name:>12}: CPU {100 * load:5.1f} % of a core for {samples_per_s:.0f} samples/s = "
          f"{1000 * load / samples_per_s:.4f} CPU-s/s per 1000 samples/s; server receive->fused latency "
          f"median {shown}")


def _status(session, suit):
    replies = query_status(session, f"bodycap/{suit}/status")
    return replies[0][1] if replies and replies[0][0] != "error" else {"segments": []}


def _live(session, suit, segments):
    st = {s["name"]: s["status"] for s in _status(session, suit)["segments"]}
    return all(st.get(s) in ("ok", "uncalibrated") for s in segments)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--segments", type=int, default=15)
    ap.add_argument("--rate", type=float, default=100.0)
    ap.add_argument("--seconds", type=float, default=10.0)
    args = ap.parse_args()
    if not C_NODE.exists():
        print(f"{C_NODE} not found: run `make c-node` first", file=sys.stderr)
        return 1
    segments = FULL_BODY[:args.segments]
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    server = spawn("serve", "--zenoh-listen", endpoint, "--http", "off", "--no-record")
    session = client_session(endpoint)
    rate = args.rate * len(segments)
    print(f"{len(segments)} segments at {args.rate:g} Hz each ({rate:.0f} samples/s), batches of 10, "
          f"{args.seconds:g} s per node, {os.cpu_count()} cores")
    try:
        c = subprocess.Popen([str(C_NODE), "--suit", "cbench", "--segments", ",".join(segments), "--connect",
                              endpoint, "--rate", str(args.rate), "--batch", "10"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            measure("C node", c, session, "cbench", segments, args.seconds, rate)
        finally:
            stop(c)
        p = spawn("node", "sim", "--suit", "pbench", "--segments", ",".join(segments), "--rate", str(args.rate),
                  "--batch", "10", "--zenoh-connect", endpoint)
        try:
            measure("Python node", p, session, "pbench", segments, args.seconds, rate)
        finally:
            stop(p)
    finally:
        session.close()
        stop(server)
    return 0


if __name__ == "__main__":
    sys.exit(main())
