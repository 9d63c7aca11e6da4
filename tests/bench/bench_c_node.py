"""Benchmark: bodycap-c-node beside the Python node — CPU per 1 000 samples/s, and node publish →
pose frame latency.

Run: ``.venv/bin/python tests/bench/bench_c_node.py [--segments 15] [--rate 100] [--seconds 10]
[--latency-seconds 15] [--part all|cpu|latency]`` (after ``make c-node``).  One ``bodycap serve``
(``--http off --no-record``) listens on a free loopback port.

- ``cpu``: the C node and the Python node (``bodycap node sim``) each publish ``--segments``
  segments at ``--rate`` Hz (batches of 10), one after the other, each for ``--seconds``.  A
  node's CPU (user + system, from /proc) over the window is printed as CPU-seconds per second
  per 1 000 samples/s (100 % of one core = 1.0), with the server's median ``latency_ms``
  (receive to fused) of that node's segments from its status.
- ``latency``: node publish → pose frame, the method of ``bench_live.py latency`` (its module
  docstring) applied to both nodes in one run, 15 segments, one sample per message at
  100.25 Hz, the yaw-step sequence of ``bench_live.yaw_sequence`` (no magnetometer).  The C
  node reads the sequence from a CSV file (``--source csv:FILE``, the line protocol of
  docs/nodes.md) and writes the CLOCK_MONOTONIC time right after each ``z_publisher_put``
  (``--trace FILE``); the bench maps it to ``time.time()`` with the offset between the two
  clocks read side by side here (same host, same kernel clocks).  The Python peer is
  ``bench_live.py latency-publisher`` (``NodePublisher.send``, publish time taken just before
  the put).  A zenoh subscriber in this process timestamps every pose frame on arrival and
  decodes it back to the newest sample it contains.

This script only prints figures; it asserts nothing and touches only loopback.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve()
REPO = HERE.parents[2]
sys.path.insert(0, str(REPO / "tests"))
sys.path.insert(0, str(REPO))

from pipeline_helpers import client_session, query_status, spawn, stop, wait_until  # noqa: E402

import bench_live  # noqa: E402  (same folder: the latency method and its analysis)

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


# the C node's first messages after connecting may not reach the server (1–2 per segment, counted
# by `bench_live.py lab`): its first samples carry no rotation (bench_live.still_steps)
STILL = 50


def c_latency_run(endpoint: str, n: int, workdir: Path) -> np.ndarray:
    """The C node (suit ``clat``, the 15 segments of bench_live) publishing ``n`` samples of the
    yaw-step sequence, one per message at 100.25 Hz; returns the publish times (``time.time()``
    clock), shape (15, n), NaN where the trace has none."""
    dt_us = bench_live.PUBLISH_DT_US
    gz = bench_live.still_steps(n + 10, STILL) / (dt_us * 1e-6)
    csv = workdir / "yaw.csv"
    with csv.open("w") as f:
        f.write("segment,t_us,gx,gy,gz,ax,ay,az\n")
        for k in range(n):
            for seg in bench_live.SEGMENTS:
                # node clock = exactly dt_us per sample, as the Python peer's
                f.write(f"{seg},{k * dt_us},0,0,{gz[k]:.9g},0,0,9.81\n")
    trace = workdir / "trace.txt"
    rate = 1e6 / dt_us
    # realtime − monotonic, read side by side (the C node's clock is CLOCK_MONOTONIC)
    pairs = [(time.time(), time.monotonic(), time.time()) for _ in range(5)]
    offset = statistics.median((a + c) / 2 - b for a, b, c in pairs)
    node = subprocess.run([str(C_NODE), "--suit", "clat", "--segments", ",".join(bench_live.SEGMENTS),
                           "--connect", endpoint, "--rate", f"{rate:.6f}", "--batch", "1", "--no-mag",
                           "--source", f"csv:{csv}", "--trace", str(trace)],
                          stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, timeout=n / 100 + 60)
    if node.returncode != 0:
        raise RuntimeError(f"bodycap-c-node failed ({node.returncode}): {node.stdout[-400:]}")
    pub = np.full((len(bench_live.SEGMENTS), n), np.nan)
    for row in trace.read_text().split("\n"):
        parts = row.split()
        if len(parts) == 3:
            j, seq, t = int(parts[0]), int(parts[1]), int(parts[2])
            if seq < n and np.isnan(pub[j, seq]):
                pub[j, seq] = t * 1e-6 + offset
    return pub


def bench_latency(seconds: float) -> None:
    if not C_NODE.exists():
        print(f"latency: {C_NODE} not found: run `make c-node` first", file=sys.stderr)
        return
    rate = 1e6 / bench_live.PUBLISH_DT_US
    n = int(seconds * rate)
    print(f"latency: node publish → pose frame, 1 suit × 15 segments × {rate:.2f} Hz, 1 sample per message, "
          f"frames at 100 Hz, {seconds:g} s per node, one after the other to the same server; "
          f"load average {os.getloadavg()[0]:.2f}")
    server = bench_live.Server()
    results = {}
    try:
        with tempfile.TemporaryDirectory() as tmp:
            box: dict = {}
            frames, status = bench_live.capture_frames(
                server.endpoint, "clat", lambda: box.setdefault("pub", c_latency_run(server.endpoint, n, Path(tmp))))
            results["C node"] = bench_live.analyse_latency(frames, box["pub"], status, still=STILL)
        box = {}
        frames, status = bench_live.capture_frames(
            server.endpoint, "lat", lambda: box.setdefault("pub", bench_live.python_latency_run(server.endpoint, n)))
        results["Python node"] = bench_live.analyse_latency(frames, box["pub"], status)
    finally:
        server.close()
    c, py = results["C node"], results["Python node"]
    print(f"  samples traced into frames: C {c['traced']} of {c['expected']}, Python {py['traced']} of "
          f"{py['expected']}; load average after {os.getloadavg()[0]:.2f}")
    drift = {k: "n/a" if r["drift_ppm"] is None else f"{r['drift_ppm']:.1f} ppm" for k, r in (("C", c), ("Python", py))}
    print(f"  server clock estimate, drift median (true: 0): C {drift['C']}, Python {drift['Python']}")
    print(f"  {'figure (ms)':<54} {'C node':>9} {'Python':>9} {'C/Python':>9}")
    for name, key, _target in bench_live.LATENCY_ROWS:
        ratio = c[key] / py[key] if py[key] else float("nan")
        print(f"  {name:<54} {c[key]:9.3f} {py[key]:9.3f} {ratio:9.2f}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--segments", type=int, default=15)
    ap.add_argument("--rate", type=float, default=100.0)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--latency-seconds", type=float, default=15.0)
    ap.add_argument("--part", choices=("all", "cpu", "latency"), default="all")
    args = ap.parse_args()
    if not C_NODE.exists():
        print(f"{C_NODE} not found: run `make c-node` first", file=sys.stderr)
        return 1
    if args.part in ("all", "cpu"):
        bench_cpu(args)
    if args.part in ("all", "latency"):
        bench_latency(args.latency_seconds)
    return 0


def bench_cpu(args) -> None:
    segments = FULL_BODY[:args.segments]
    server = bench_live.Server()  # returns once the server serves: no node starts against a booting one
    endpoint = server.endpoint
    session = client_session(endpoint)
    rate = args.rate * len(segments)
    print(f"{len(segments)} segments at {args.rate:g} Hz each ({rate:.0f} samples/s), batches of 10, "
          f"{args.seconds:g} s per node, {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}")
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
        server.close()


if __name__ == "__main__":
    sys.exit(main())
