"""Benchmark of the WebSocket fan-out: 100 clients at 100 Hz, with and without one slow client.

Run: ``.venv/bin/python tests/bench/bench_api.py [--clients 100] [--seconds 10]``.

A server process runs the real API (``api.create_app`` + ``api.HttpServer``) over a synthetic
runtime view producing 15-segment frames at ``--rate`` Hz (the filter pipeline is left out so
the figures are the API's own); ``--runtime real`` runs ``bodycap serve`` with a ``bodycap node
sim`` suit instead (server CPU then includes fusion and frame assembly).  Client processes (asyncio, ``websockets``) hold the fast
clients; each records, for every frame, its sequence number and its age on arrival (receive
time − frame server time, same machine clock).  Three runs of ``--seconds`` each, printed side
by side: the fast clients alone; with one slow client that acknowledges (window 1) and reads
5 frames/s; with one slow client that reads 5 frames/s and never acknowledges.  Server CPU is
read from /proc for the server process over each measurement window (100 % = one core).

This script only prints figures; it asserts nothing and touches only loopback.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve()
REPO = HERE.parents[2]


# --- server process ------------------------------------------------------------------------
def serve(rate: float) -> None:
    sys.path.insert(0, str(REPO))
    sys.path.insert(0, str(REPO / "tests" / "api"))
    from api_synthetic import SyntheticView

    from api import HttpServer, create_app

    view = SyntheticView(rate_hz=rate).start()
    server = HttpServer(create_app(view, demo=True), "127.0.0.1", 0).start()
    print(server.url, flush=True)
    try:
        sys.stdin.read()  # runs until the parent closes our stdin
    finally:
        server.stop()
        view.stop()


# --- client worker process ---------------------------------------------------------------
def _seq_time(message: str) -> tuple[int, float]:
    i = message.index('"seq":') + 6
    seq = int(message[i:message.index(",", i)])
    j = message.index('"time":') + 7
    return seq, float(message[j:message.index(",", j)])


WINDOW = [float("inf"), float("inf")]  # measurement window, set once every client is connected


async def fast_client(ws) -> dict:
    seqs, ages = [], []
    while time.time() < WINDOW[1]:
        try:
            message = await asyncio.wait_for(ws.recv(), 1.0)
        except TimeoutError:
            continue
        now = time.time()
        seq, t = _seq_time(message)
        if now >= WINDOW[0] and t >= WINDOW[0] and now < WINDOW[1]:
            seqs.append(seq)
            ages.append(now - t)
    await ws.close()
    return {"seqs": seqs, "ages": ages}


async def slow_client(ws, ack: bool) -> dict:
    """Reads 5 frames/s; with ``ack`` it uses window 1 and acknowledges each frame it consumed."""
    lags = []
    while time.time() < WINDOW[1]:
        message = await ws.recv()
        now = time.time()
        seq, t = _seq_time(message)
        if WINDOW[0] <= now < WINDOW[1]:
            lags.append(now - t)  # the newest frame is at most one frame period old
        await asyncio.sleep(0.2)
        if ack:
            await ws.send(json.dumps({"ack": seq}))
    await ws.close()
    return {"lags": lags}


async def worker_main(url: str, mode: str, clients: int) -> list[dict]:
    """Connect every client, say ``ready``, read the window ``t_start t_end`` from stdin, measure."""
    import websockets

    if mode == "fast":
        sockets = [await websockets.connect(url, max_queue=None, open_timeout=60) for _ in range(clients)]
        tasks = [asyncio.create_task(fast_client(ws)) for ws in sockets]
    else:
        ws = await websockets.connect(url + ("?window=1" if mode == "slow-ack" else ""), open_timeout=60,
                                      max_queue=16)
        tasks = [asyncio.create_task(slow_client(ws, ack=(mode == "slow-ack")))]
    print("ready", flush=True)
    line = await asyncio.get_running_loop().run_in_executor(None, sys.stdin.readline)
    WINDOW[0], WINDOW[1] = map(float, line.split())
    return await asyncio.gather(*tasks)


# --- orchestration -----------------------------------------------------------------------
def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def stream_clients(url: str) -> float:
    import httpx

    time.sleep(1.0)
    for line in httpx.get(url + "/metrics", timeout=10).text.splitlines():
        if line.startswith('bodycap_stream_clients{transport="ws"}'):
            return float(line.rsplit(" ", 1)[1])
    return float("nan")


def stream_drops(url: str) -> dict[str, float]:
    import httpx

    drops = {}
    for line in httpx.get(url + "/metrics", timeout=10).text.splitlines():
        if line.startswith("bodycap_stream_frames_dropped_total{"):
            reason = line.split('reason="', 1)[1].split('"', 1)[0]
            drops[reason] = float(line.rsplit(" ", 1)[1])
    return drops


def run_scenario(url: str, server_pid: int, clients: int, seconds: float, slow: str | None,
                 workers: int = 2, suit: str = "s1") -> dict:
    ws_url = url.replace("http://", "ws://") + f"/api/v1/suits/{suit}/stream"
    procs = []
    per = [clients // workers + (1 if i < clients % workers else 0) for i in range(workers)]
    modes = [("fast", n) for n in per] + ([(slow, 1)] if slow else [])
    for mode, n in modes:
        procs.append(subprocess.Popen([sys.executable, str(HERE), "--worker", mode, "--url", ws_url,
                                       "--clients", str(n)],
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True))
    for p in procs:
        if p.stdout.readline().strip() != "ready":
            raise SystemExit("bench_api: a client worker failed to connect")
    t_start = time.time() + 2.0  # let every client settle
    t_end = t_start + seconds
    for p in procs:
        p.stdin.write(f"{t_start!r} {t_end!r}\n")
        p.stdin.flush()
    time.sleep(max(0.0, t_start - time.time()))
    cpu0, wall0, drops0 = cpu_seconds(server_pid), time.time(), stream_drops(url)
    time.sleep(max(0.0, t_end - time.time()))
    cpu1, wall1, drops1 = cpu_seconds(server_pid), time.time(), stream_drops(url)
    results = []
    for p in procs:
        out, _ = p.communicate(timeout=120)
        results.extend(json.loads(out.strip().splitlines()[-1]))
    fast = [r for r in results if "seqs" in r]
    fractions, medians, ages = [], [], []
    for r in fast:
        if not r["seqs"]:
            fractions.append(0.0)
            continue
        expected = max(r["seqs"]) - min(r["seqs"]) + 1
        fractions.append(len(set(r["seqs"])) / expected)
        medians.append(statistics.median(r["ages"]))
        ages.extend(r["ages"])
    ages.sort()
    out = {
        "clients": len(fast),
        "min_fraction": min(fractions) if fractions else 0.0,
        "mean_fraction": statistics.fmean(fractions) if fractions else 0.0,
        "median_latency_ms": 1000 * statistics.median(ages) if ages else float("nan"),
        "p99_latency_ms": 1000 * ages[int(0.99 * (len(ages) - 1))] if ages else float("nan"),
        "worst_client_median_ms": 1000 * max(medians) if medians else float("nan"),
        "server_cpu_pct": 100 * (cpu1 - cpu0) / (wall1 - wall0),
        "machine_load": os.getloadavg()[0],
    }
    for reason, n in drops1.items():
        out[f"dropped_{reason}"] = n - drops0.get(reason, 0.0)
    slow_results = [r for r in results if "lags" in r]
    if slow_results and slow_results[0]["lags"]:
        lags = slow_results[0]["lags"]
        out["slow_frames_read"] = len(lags)
        out["slow_max_lag_ms"] = 1000 * max(lags)
        out["slow_median_lag_ms"] = 1000 * statistics.median(lags)
    return out


def stop_process(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def start_real_runtime(rate: float):
    """``bodycap serve`` + ``bodycap node sim`` (suit ``bench``) on free loopback ports."""
    import socket

    import httpx

    def free_port() -> int:
        with socket.socket() as sock:
            sock.bind(("127.0.0.1", 0))
            return sock.getsockname()[1]

    import shlex

    cli = shlex.split(os.environ["BODYCAP_CLI"]) if os.environ.get("BODYCAP_CLI") else [sys.executable, "-m", "server.cli"]
    endpoint, http_port = f"tcp/127.0.0.1:{free_port()}", free_port()
    env = dict(os.environ, PYTHONPATH=str(REPO))
    server = subprocess.Popen([*cli, "serve", "--zenoh-listen", endpoint, "--http", f"127.0.0.1:{http_port}",
                               "--no-record", "--suits", "bench", "--rate", f"{rate:g}", "--auto-calibrate", "n-pose"],
                              cwd=REPO, env=env, stdout=subprocess.DEVNULL)
    node = subprocess.Popen([*cli, "node", "sim", "--suit", "bench", "--zenoh-connect", endpoint],
                            cwd=REPO, env=env, stdout=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{http_port}"
    deadline = time.time() + 60
    while time.time() < deadline:
        try:
            if any(s["suit"] == "bench" and s["frames"] > 100 for s in httpx.get(url + "/api/v1/suits").json()):
                return server, node, url
        except (httpx.HTTPError, ValueError):
            pass
        time.sleep(0.5)
    stop_process(node)
    stop_process(server)
    raise SystemExit("bench_api: the real runtime did not start streaming within 60 s")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clients", type=int, default=100)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--rate", type=float, default=100.0)
    parser.add_argument("--runtime", choices=("synthetic", "real"), default="synthetic",
                        help="synthetic frames (the API alone) or bodycap serve + node sim (the whole server)")
    parser.add_argument("--scenarios", default="fast,ack,noack",
                        help="runs, in order: fast (fast clients only), ack / noack (plus one slow client)")
    parser.add_argument("--serve", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--worker", choices=("fast", "slow-ack", "slow-noack"), help=argparse.SUPPRESS)
    parser.add_argument("--url", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.serve:
        serve(args.rate)
        return 0
    if args.worker:
        results = asyncio.run(worker_main(args.url, args.worker, args.clients))
        print(json.dumps(results))
        return 0

    node = None
    if args.runtime == "real":
        server, node, url = start_real_runtime(args.rate)
        suit = "bench"
    else:
        server = subprocess.Popen([sys.executable, str(HERE), "--serve", "--rate", str(args.rate)],
                                  stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        url = server.stdout.readline().strip()
        suit = "s1"
    try:
        print(f"bench_api: {args.clients} WebSocket clients, {args.rate:g} Hz, 15-segment frames "
              f"({args.runtime} runtime), {args.seconds:g} s per run, server {url} (pid {server.pid}), "
              f"{os.cpu_count()} cores")
        scenarios = {"fast": ("fast only", None), "ack": ("+ slow (acks)", "slow-ack"),
                     "noack": ("+ slow (no acks)", "slow-noack")}
        runs = {}
        for key in args.scenarios.split(","):
            name, slow = scenarios[key]
            runs[name] = run_scenario(url, server.pid, args.clients, args.seconds, slow, suit=suit)
            runs[name]["clients_left"] = stream_clients(url)
    finally:
        if node is not None:
            stop_process(node)
        if args.runtime == "real":
            stop_process(server)
        else:
            server.stdin.close()
            server.wait(20)
    rows = [("fast clients", "clients", "{:.0f}"),
            ("min frames received / produced", "min_fraction", "{:.4f}"),
            ("mean frames received / produced", "mean_fraction", "{:.4f}"),
            ("median frame age on arrival (ms)", "median_latency_ms", "{:.2f}"),
            ("p99 frame age on arrival (ms)", "p99_latency_ms", "{:.2f}"),
            ("worst client's median (ms)", "worst_client_median_ms", "{:.2f}"),
            ("server CPU (% of one core)", "server_cpu_pct", "{:.1f}"),
            ("machine load average (1 min)", "machine_load", "{:.2f}"),
            ("stream clients left 1 s after the run", "clients_left", "{:.0f}"),
            ("skipped: queue full (frames)", "dropped_queue", "{:.0f}"),
            ("skipped: credit window (frames)", "dropped_credit", "{:.0f}"),
            ("skipped: write buffer (frames)", "dropped_write_buffer", "{:.0f}"),
            ("slow client: frames read", "slow_frames_read", "{:.0f}"),
            ("slow client: median lag (ms)", "slow_median_lag_ms", "{:.1f}"),
            ("slow client: max lag (ms)", "slow_max_lag_ms", "{:.1f}")]
    names = list(runs)
    print(f"{'':36s}" + "".join(f"{n:>18s}" for n in names))
    for label, key, fmt in rows:
        cells = [fmt.format(runs[n][key]) if key in runs[n] else "-" for n in names]
        print(f"{label:36s}" + "".join(f"{c:>18s}" for c in cells))
    if "fast only" in runs:
        base = runs["fast only"]["median_latency_ms"]
        for n in names:
            if n != "fast only":
                print(f"ratio median age {n!r} / 'fast only': {runs[n]['median_latency_ms'] / base:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
