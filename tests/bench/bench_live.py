"""Benchmark of the live pipeline: latency (node publish → pose frame) and scale (suits × segments).

Not a test: run ``.venv/bin/python tests/bench/bench_live.py
[components|latency|scale|sweep|lab|lab-sweep|lab-scaling|all]`` (``all``: the first four).
Everything is real: ``bodycap serve`` runs as its own process on a free loopback port; nodes
publish over zenoh from other processes; the figures are printed beside their targets (issue 4)
as ratios.

- ``components``: in-process cost of the filter worker per sample and of frame assembly per tick
  (1 and 20 suits), no zenoh — where the server's CPU goes.
- ``latency``: 1 suit × 15 segments, one sample per message.  The bench process publishes
  samples whose yaw encodes their index (steps of 2° or 4°, pseudo-random so the rest detector
  never mistakes the rotation for gyro bias; no magnetometer) and decodes each pose frame back to
  the newest sample it contains.  *Including* the wait for the next frame tick:
  ``frame arrival − sample publish`` for the first frame containing each sample.  *Excluding* it:
  nodes publish at 100.25 Hz against 100 Hz frames, so the publish phase slides evenly through
  the frame period; the fraction of samples caught by the first tick d ms after their publish is
  the distribution of "publish → ready for a frame"; added (Monte Carlo) to the measured "frame
  tick → frame arrival" (frame ``time`` is the tick's server time; same host clock).
- ``scale``: N suits × 15 segments × 100 Hz from several publisher processes (pre-simulated
  walking, ``--batch`` samples per message): zero loss (every published sample fused, no drop
  counted), frames per suit per second, server CPU per 1 000 samples/s (``/proc``).
- ``sweep``: scale runs with growing suit counts: the largest number of segments one server
  process sustains at 100 Hz (zero loss and ≥ 95 % of the frame rate).
- ``lab``: a lab-like configuration: ``--servers`` × ``bodycap serve`` recording into a
  temporary directory with the HTTP API on (a read token set), ``--suits`` suits × 15 segments
  × 100 Hz from nodes sending one sample per message (``--nodes c``: one ``bodycap-c-node``
  process per suit, its sim source; ``--nodes python``: four ``NodePublisher`` processes), and
  one WebSocket stream client per suit (``/api/v1/suits/{suit}/stream``, all in one process,
  reading every frame).  Counted over ``--duration`` (at most 15 s) after every suit is live:
  frames each WebSocket client received, server / node / client CPU (``/proc``), frames the
  servers' tickers skipped and stream frames not sent (the servers' ``/metrics``).  Zero loss:
  every sample a node sampled after its segment's first message the servers saw was fused (a
  subscriber in this process notes each segment's first sequence number while the nodes start:
  a C node's first 1–2 messages after connecting do not reach the servers; for Python nodes
  every sample counts) and no drop of any reason (``seq_gap`` included) was counted.
  ``--without record,ws,http`` leaves parts out, to see what each costs.
- ``lab-sweep``: lab runs with growing ``--counts``: the largest number of segments sustained
  (zero loss and every suit's WebSocket client ≥ 95 frames/s).
- ``lab-scaling``: the same lab load on one server process, then on two (``--suits``
  partitions, each with its own HTTP port and recording directory; each node and WebSocket
  client talks to its suit's owner), side by side with the ratio.

Long file: one benchmark whose parts share the server and node processes, the publishers and the
latency analysis (``bench_c_node.py`` reuses the latter), and each part's subprocess entry point
(``publisher``, ``latency-publisher``, ``ws-clients``) lives beside the part that starts it.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))

import zenoh  # noqa: E402

from pipeline_helpers import free_port, spawn, stop  # noqa: E402
from server.protocol.zenoh_config import build_config  # noqa: E402

SEGMENTS = ["pelvis", "torso", "head", "upper_arm_l", "upper_arm_r", "forearm_l", "forearm_r", "hand_l",
            "hand_r", "thigh_l", "thigh_r", "shank_l", "shank_r", "foot_l", "foot_r"]
CLK_TCK = os.sysconf("SC_CLK_TCK")


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def pct(values, q) -> float:
    return float(np.percentile(np.asarray(values), q)) if len(values) else float("nan")


def line(name: str, value: float, unit: str, target: float | None = None, better: str = "lower") -> None:
    if target is None:
        print(f"  {name:<52} {value:10.3f} {unit}")
    else:
        ratio = value / target
        ok = ratio <= 1.0 if better == "lower" else ratio >= 1.0
        print(f"  {name:<52} {value:10.3f} {unit}   target {target:g}  ratio {ratio:5.2f}  {'ok' if ok else 'MISSED'}")


class Server:
    """``bodycap serve`` on a free loopback port, ``--http off --no-record`` unless ``http`` (HOST:PORT)
    or ``sessions`` (a recording directory) are given; returns once the server is serving (its
    ``bodycap/@servers/<id>`` token is seen), so nodes never start against a server still booting."""

    def __init__(self, *extra: str, http: str | None = None, sessions: Path | None = None, timeout: float = 60.0):
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.log = Path(tempfile.gettempdir()) / f"bodycap-bench-serve-{os.getpid()}-{time.time_ns()}.log"
        args = ["--http", http or "off"]
        args += ["--sessions", str(sessions)] if sessions is not None else ["--no-record"]
        self.proc = spawn("serve", "--zenoh-listen", self.endpoint, *args, *extra, log=self.log)
        self._wait_ready(timeout)

    def _wait_ready(self, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"bodycap serve exited ({self.proc.returncode}); log: {self.log}")
            try:
                with socket.create_connection(("127.0.0.1", int(self.endpoint.rsplit(":", 1)[1])), timeout=1):
                    break
            except OSError:
                time.sleep(0.1)  # polling a port that is not listening yet
        with zenoh.open(build_config("client", connect=[self.endpoint])) as session:
            while time.monotonic() < deadline:
                if list(session.liveliness().get("bodycap/@servers/*", timeout=2)):
                    return
                time.sleep(0.1)
        raise RuntimeError(f"bodycap serve not ready after {timeout:g} s; log: {self.log}")

    def close(self):
        stop(self.proc)


# ------------------------------------------------------------------------------------------------
# components (in-process)
# ------------------------------------------------------------------------------------------------
def bench_components() -> None:
    import skeleton
    from server.protocol import wire
    from server.live.ingest import SampleItem
    from server.live.config import RuntimeConfig
    from server.live.runtime import Runtime
    from skeleton.simulate import simulate_suit

    print("components (in-process, no zenoh; CPU time of this process, robust to a busy machine)")
    model = skeleton.load_preset("full_body")
    chunks = simulate_suit(model, "walk", 3.0, seed=1)
    for suits, batch in ((1, 1), (20, 1), (20, 10)):
        rt = Runtime(None, RuntimeConfig())
        drains = []
        for i in range(0, 200, batch):
            items = []
            for s in range(suits):
                for seg, c in chunks.items():
                    sl = slice(i, i + batch)
                    t_us = np.round(c.t[sl] * 1e6).astype(np.int64) + 1000
                    b = wire.decode_batch(wire.encode_batch(7, i, t_us, c.gyr[sl], c.acc[sl], c.mag[sl]))
                    items.append(SampleItem(f"s{s}", seg, b, b"", time.time(), False))
            drains.append(items)
        t0 = time.process_time()
        for items in drains:
            rt.process(items)
        dt = time.process_time() - t0
        n = 200 * suits * 15
        line(f"worker: {suits} suit(s), batch {batch}: µs per sample", dt / n * 1e6, "µs")
        for _ in range(3):
            rt.tick(time.time())
        t0 = time.process_time()
        for _ in range(50):
            rt.tick(time.time())
        tick = (time.process_time() - t0) / 50
        line(f"frames: {suits} suit(s): ms per tick", tick * 1e3, "ms")
    import estimators

    for k in (15, 300):
        bank = estimators.FilterBank(100.0, k)
        idx = np.arange(k)
        g, a, m = np.zeros((k, 3)), np.tile([0, 0, 9.81], (k, 1)), np.tile([0, 20.0, -40.0], (k, 1))
        bank.step(idx, g, a, m, np.full(k, 0.01))
        t0 = time.process_time()
        for _ in range(100):
            bank.step(idx, g, a, m, np.full(k, 0.01))
        line(f"estimators.FilterBank.step with {k} instances", (time.process_time() - t0) / 100 * 1e3, "ms")
    q = {s: np.tile([1.0, 0, 0, 0], (20, 1)) for s in SEGMENTS}
    for name, fn in (("skeleton.forward_kinematics, 20 suits", lambda: skeleton.forward_kinematics(model, q)),
                     ("skeleton.joint_angles, 20 suits", lambda: skeleton.joint_angles(model, q, unwrap=False))):
        fn()
        t0 = time.process_time()
        for _ in range(50):
            fn()
        line(name, (time.process_time() - t0) / 50 * 1e3, "ms")


# ------------------------------------------------------------------------------------------------
# latency
# ------------------------------------------------------------------------------------------------
STEP_DEG = (2.0, 4.0)
PUBLISH_DT_US = 9975  # 100.25 Hz: the publish phase slides through the 10 ms frame period every 4 s


def yaw_sequence(n: int, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    steps = np.radians(np.where(rng.random(n) < 0.5, *STEP_DEG))
    steps[0] = 0.0
    return np.cumsum(steps), steps


def still_steps(n: int, still: int) -> np.ndarray:
    """The steps of ``yaw_sequence(n)`` with the first ``still`` set to 0: a node whose first
    messages may not reach the server (the C node's, after connecting) still leaves the yaw of
    every later sample where the decoder expects it; ``still`` < the warm-up skipped."""
    steps = yaw_sequence(n)[1].copy()
    steps[:still] = 0.0
    return steps


def latency_publisher_main(args) -> int:
    """The nodes of the latency run, in their own process (as nodes are): 15 segments, one sample
    per message at 100.25 Hz; writes every sample's publish time (``time.time()``) to ``--out``."""
    from clients.node.publisher import NodePublisher

    n = int(args.samples)
    _yaw, steps = yaw_sequence(n + 10)
    gyr = np.zeros((n + 10, 3))
    gyr[:, 2] = steps / (PUBLISH_DT_US * 1e-6)
    acc = np.array([[0.0, 0.0, 9.81]])
    pub_times = np.full((len(SEGMENTS), n), np.nan)
    with zenoh.open(build_config("node", connect=[args.endpoint])) as session:
        nodes = [NodePublisher(session, "lat", seg) for seg in SEGMENTS]
        time.sleep(2.0)
        print("ready", flush=True)
        start = time.perf_counter()
        for k in range(n):
            target = start + k * PUBLISH_DT_US * 1e-6
            while (wait := target - time.perf_counter()) > 0:
                time.sleep(wait if wait > 0.001 else 0)
            # node clock = exactly PUBLISH_DT_US per sample: the filter integrates the gyro over
            # node-clock dt, so sample k turns the sensor to exactly yaw[k]
            t_us = np.array([k * PUBLISH_DT_US], dtype=np.int64)
            for j, node in enumerate(nodes):
                pub_times[j, k] = time.time()
                node.send(t_us, gyr[k:k + 1], acc, None)
        time.sleep(0.5)
        for node in nodes:
            node.close()
    np.save(args.out, pub_times)
    return 0


def capture_frames(endpoint: str, suit: str, run) -> tuple[list[tuple[float, bytes]], list[dict]]:
    """Subscribe to ``bodycap/<suit>/pose`` on ``endpoint``, call ``run()`` (the nodes' run), then
    query the suit's status; returns (arrival ``time.time()``, frame payload) and the status replies."""
    frames: list[tuple[float, bytes]] = []
    with zenoh.open(build_config("client", connect=[endpoint])) as session:
        sub = session.declare_subscriber(f"bodycap/{suit}/pose", lambda smp: frames.append(
            (time.time(), smp.payload.to_bytes())))
        run()
        status = [json.loads(r.ok.payload.to_bytes()) for r in session.get(f"bodycap/{suit}/status", timeout=5)
                  if r.ok is not None]
        sub.undeclare()
    return frames, status


def python_latency_run(endpoint: str, n: int) -> np.ndarray:
    """The latency publisher process (15 Python nodes, suit ``lat``) for ``n`` samples; returns the
    publish times (``time.time()``), shape (15, n)."""
    out = Path(tempfile.gettempdir()) / f"bodycap-bench-latency-{os.getpid()}-{time.time_ns()}.npy"
    try:
        nodes = subprocess.run([sys.executable, __file__, "latency-publisher", "--endpoint", endpoint,
                                "--samples", str(n), "--out", str(out)], cwd=REPO, timeout=n / 100 + 60,
                               stdout=subprocess.DEVNULL)
        if nodes.returncode != 0:
            raise RuntimeError(f"latency publisher failed ({nodes.returncode})")
        return np.load(out)
    finally:
        out.unlink(missing_ok=True)


def bench_latency(duration_s: float = 15.0) -> dict:
    """See the module docstring; returns the figures printed."""
    rate_hz = 1e6 / PUBLISH_DT_US
    print(f"latency: 1 suit × 15 segments × {rate_hz:.2f} Hz, 1 sample per message, frames at 100 Hz, "
          f"{duration_s:g} s; nodes, server and this subscriber in three processes")
    server = Server()
    n = int(duration_s * rate_hz)
    box = {}
    try:
        frames, status = capture_frames(server.endpoint, "lat",
                                        lambda: box.setdefault("pub", python_latency_run(server.endpoint, n)))
    finally:
        server.close()
    return print_latency(analyse_latency(frames, box["pub"], status))


def analyse_latency(frames: list[tuple[float, bytes]], pub_times: np.ndarray, status: list[dict],
                    still: int = 0) -> dict:
    """Latency figures of a run of the yaw-step sequence (``yaw_sequence``), one sample per message
    at 1/PUBLISH_DT_US: ``frames`` (arrival ``time.time()``, pose payload), ``pub_times`` (15, n)
    publish times on the same clock (NaN: not published), ``status`` the suit's status replies;
    ``still``: the first samples were sent without rotation (``still_steps``)."""
    rate_hz = 1e6 / PUBLISH_DT_US
    n = pub_times.shape[1]
    steps = still_steps(n + 10, still)
    yaw = np.cumsum(steps)
    warm = int(2.0 * rate_hz)  # skip the first seconds (filter start, clock estimate)
    # what a frame shows for sample k: the filter reports its state carried forward by
    # `output_lead` sample periods along the rate (estimators.Params), i.e. yaw[k] + lead·step[k]
    from estimators.params import Params

    shown = yaw + Params().output_lead * steps
    docs = [(recv, json.loads(payload)) for recv, payload in frames]
    ticks = np.array([d["time"] for _, d in docs])
    first_frame: dict[tuple[int, int], int] = {}  # (segment, sample) → index of the first frame with it
    with np.errstate(invalid="ignore"):
        newest_pub = np.fmax.accumulate(np.nan_to_num(np.nanmax(np.fmax(pub_times, -np.inf), axis=0), nan=-np.inf))
    for i, (recv, doc) in enumerate(docs):
        newest = int(np.searchsorted(newest_pub, recv)) - 1  # newest sample published before arrival
        if newest < warm:
            continue
        lo = max(0, newest - 40)  # 40 samples turn < 180°: the window is unambiguous
        window = shown[lo:newest + 1]
        for j, seg in enumerate(SEGMENTS):
            w, _x, _y, z = doc["segments"][seg]["orientation"]
            obs = window[-1] + np.angle(np.exp(1j * (2.0 * np.arctan2(z, w) - window[-1])))
            # the newest sample the frame depends on: exact, or the upper end of a slerp (never
            # one published after the frame arrived)
            k = min(newest, lo + int(np.searchsorted(window, obs - np.radians(0.01))))
            for kk in range(max(lo, k - 3), k + 1):  # a frame that shows k also contains k-1, k-2…
                first_frame.setdefault((j, kk), i)
    recv_times = np.array([r for r, _ in docs])
    incl, caught, gap = [], [], []
    for (j, k), i in first_frame.items():
        pub = pub_times[j, k]
        if not np.isfinite(pub):
            continue
        incl.append((recv_times[i] - pub) * 1e3)
        m = int(np.searchsorted(ticks, pub, side="right"))  # the first tick after publishing
        if m < len(ticks):
            gap.append((ticks[m] - pub) * 1e3)
            caught.append(i == m)
    incl, gap, caught = np.array(incl), np.array(gap), np.array(caught)
    # publish → ready for a tick: P(ready within d) = P(caught by the first tick | it came d after
    # publishing); the sliding phase spreads d evenly over the frame period
    edges = np.arange(0.0, 10.25, 0.25)
    centres, frac = [], []
    for a, b in zip(edges[:-1], edges[1:]):
        sel = (gap >= a) & (gap < b)
        if sel.sum() >= 20:
            centres.append((a + b) / 2)
            frac.append(caught[sel].mean())
    cdf = np.maximum.accumulate(np.array(frac)) if frac else np.array([])
    centres = np.array(centres)

    def ready_quantile(q):
        hit = np.flatnonzero(cdf >= q)
        return float(centres[hit[0]]) if len(hit) else float("inf")

    lag = np.array([(recv - d["time"]) * 1e3 for recv, d in docs[warm:]])
    rng = np.random.default_rng(0)
    u = rng.random(100_000)
    ready_draw = np.interp(u, np.concatenate([[0.0], cdf]), np.concatenate([[0.0], centres])) if len(cdf) else u * 0
    ready_draw[u > (cdf[-1] if len(cdf) else 0)] = np.inf
    excl = ready_draw + rng.choice(lag, len(u))
    expected = (n - warm) * len(SEGMENTS)
    fuse = [seg["latency_ms"] for st in status for seg in st["segments"] if seg["latency_ms"] is not None]
    drift = [seg["clock_drift_ppm"] for st in status for seg in st["segments"] if seg["clock_drift_ppm"] is not None]
    return {"traced": len(incl), "expected": expected, "drift_ppm": float(np.median(drift)) if drift else None,
            "ready_p50": ready_quantile(0.5), "ready_p99": ready_quantile(0.99),
            "fuse_median": float(np.median(fuse)) if fuse else float("nan"),
            "lag_p50": pct(lag, 50), "lag_p99": pct(lag, 99), "excl_p50": pct(excl, 50), "excl_p99": pct(excl, 99),
            "incl_p50": pct(incl, 50), "incl_p99": pct(incl, 99)}


LATENCY_ROWS = (("publish → ready for the next tick, p50", "ready_p50", None),
                ("publish → ready for the next tick, p99", "ready_p99", None),
                ("  of which server receive → fused (status median)", "fuse_median", None),
                ("frame tick → frame arrival (assembly + publish), p50", "lag_p50", None),
                ("frame tick → frame arrival (assembly + publish), p99", "lag_p99", None),
                ("excluding frame-period wait: p50", "excl_p50", 2.0),
                ("excluding frame-period wait: p99", "excl_p99", 5.0),
                ("including frame-period wait: p50", "incl_p50", None),
                ("including frame-period wait: p99", "incl_p99", None))


def print_latency(r: dict) -> dict:
    print(f"  samples traced into frames: {r['traced']} of {r['expected']} ({r['traced'] / max(r['expected'], 1):.1%})")
    if r["drift_ppm"] is not None:
        print(f"  server clock estimate: drift median {r['drift_ppm']:.1f} ppm (true: 0)")
    for name, key, target in LATENCY_ROWS:
        line(name, r[key], "ms", target)
    return r


# ------------------------------------------------------------------------------------------------
# scale
# ------------------------------------------------------------------------------------------------
def publisher_main(args) -> int:
    """A publisher process: several simulated suits looping 10 s of pre-simulated walking."""
    import skeleton
    from clients.node.publisher import NodeClock, NodePublisher
    from clients.node.sim import run_paced
    from skeleton.simulate import simulate_suit

    suits = args.pub_suits.split(",")
    model = skeleton.load_preset("full_body")
    chunks = simulate_suit(model, "walk", 10.0, seed=2)
    length = len(chunks["pelvis"].t)
    stop_event = threading.Event()
    signal.signal(signal.SIGTERM, lambda *a: stop_event.set())
    clock = NodeClock(offset_s=100.0, drift_ppm=20.0)
    with zenoh.open(build_config("node", connect=args.endpoint.split(","))) as session:
        nodes = {(s, seg): NodePublisher(session, s, seg) for s in suits for seg in SEGMENTS}
        position = 0

        def publish(k: int) -> int:
            nonlocal position
            rows = np.arange(position, position + k) % length
            t_us = clock.to_us(np.arange(position, position + k) / 100.0)
            for (s, seg), node in nodes.items():
                c = chunks[seg]
                node.send(t_us, c.gyr[rows], c.acc[rows], c.mag[rows])
            position += k
            return k

        print("ready", flush=True)
        sent = run_paced(publish, 100.0, args.batch, stop_event, duration_s=args.duration)
        for node in nodes.values():
            node.close()
    print(json.dumps({"suits": suits, "sent_per_segment": sent}), flush=True)
    return 0


def bench_scale(n_suits: int = 20, duration_s: float = 20.0, batch: int = 10, processes: int = 4,
                servers: int = 1, verbose: bool = True) -> dict:
    if verbose:
        print(f"scale: {n_suits} suits × 15 segments × 100 Hz = {n_suits * 1500} samples/s, batch {batch}, "
              f"{processes} publisher processes, {servers} server process(es) (--suits partitions), "
              f"{duration_s:g} s")
    # server j owns the suits named "p<j>-…" (--suits 'p<j>-$*'); publishers connect to every server
    suits = [f"p{i % servers}-s{i:02d}" for i in range(n_suits)]
    srv = [Server("--suits", f"p{j}-$*") for j in range(servers)]
    groups = [suits[i::processes] for i in range(processes) if suits[i::processes]]
    pubs = []
    frames_per_suit: dict[str, int] = {}
    try:
        time.sleep(1.5)
        with zenoh.open(build_config("client", connect=[x.endpoint for x in srv])) as obs:
            lock = threading.Lock()
            counting = threading.Event()

            def on_frame(smp):
                if counting.is_set():
                    suit = str(smp.key_expr).split("/")[1]
                    with lock:
                        frames_per_suit[suit] = frames_per_suit.get(suit, 0) + 1

            sub = obs.declare_subscriber("bodycap/*/pose", on_frame)
            for g in groups:
                pubs.append(subprocess.Popen(
                    [sys.executable, __file__, "publisher", "--pub-suits", ",".join(g),
                     "--endpoint", ",".join(x.endpoint for x in srv),
                     "--duration", str(duration_s + 4.0), "--batch", str(batch)],
                    stdout=subprocess.PIPE, text=True, cwd=REPO))
            for p in pubs:
                p.stdout.readline()  # "ready"
            time.sleep(3.0)  # warm-up
            cpu0, t0 = sum(cpu_seconds(x.proc.pid) for x in srv), time.time()
            counting.set()
            time.sleep(duration_s)
            counting.clear()
            cpu1, t1 = sum(cpu_seconds(x.proc.pid) for x in srv), time.time()
            results = [json.loads(p.communicate(timeout=60)[0].strip().splitlines()[-1]) for p in pubs]
            time.sleep(1.0)
            replies = [json.loads(r.ok.payload.to_bytes()) for r in obs.get("bodycap/*/status", timeout=10)
                       if r.ok is not None]
            sub.undeclare()
    finally:
        for p in pubs:
            if p.poll() is None:
                p.kill()
        for x in srv:
            x.close()
    sent = sum(r["sent_per_segment"] * len(r["suits"]) * len(SEGMENTS) for r in results)
    fused = sum(seg["samples"] for st in replies for seg in st["segments"])
    drops: dict[str, int] = {}
    for st in replies:
        for seg in st["segments"]:
            for reason, n in seg["drops"].items():
                drops[reason] = drops.get(reason, 0) + n
    cpu = (cpu1 - cpu0) / (t1 - t0)
    rate = n_suits * 1500
    frame_rates = [frames_per_suit.get(s, 0) / (t1 - t0) for s in suits]
    out = {"suits": n_suits, "sent": sent, "fused": fused, "drops": drops, "cpu": cpu,
           "cpu_per_1000": cpu / (rate / 1000), "frame_rate_min": min(frame_rates),
           "frame_rate_mean": float(np.mean(frame_rates)), "status_replies": len(replies)}
    if verbose:
        line("samples published", sent, "")
        line("samples fused (status)", fused, "")
        line("samples lost (published − fused)", sent - fused, "", None)
        print(f"  drops by reason: {drops or 'none'}; suits answering status: {len(replies)} of {n_suits}")
        line("server CPU (cores, all server processes)", cpu, "cores")
        line("server CPU per 1000 samples/s", out["cpu_per_1000"] * 100, "% of a core")
        # target: the frame rate, less one frame per suit for the edges of the counting window
        line("frames per suit per second (mean)", out["frame_rate_mean"], "Hz", 100.0 - 1.0 / (t1 - t0), "higher")
        line("frames per suit per second (worst suit)", out["frame_rate_min"], "Hz", 95.0, "higher")
    return out


def bench_sweep(counts=(6, 8, 10, 12, 14, 16, 20), duration_s: float = 10.0, batch: int = 10) -> None:
    print(f"sweep: largest number of segments sustained at 100 Hz (batch {batch}, {duration_s:g} s each)")
    best = None
    for n in counts:
        r = bench_scale(n, duration_s, batch, verbose=False)
        sustained = r["sent"] == r["fused"] and not r["drops"] and r["frame_rate_min"] >= 95.0
        print(f"  {n:3d} suits = {n * 15:4d} segments: lost {r['sent'] - r['fused']}, drops {r['drops'] or 0}, "
              f"frames/suit/s min {r['frame_rate_min']:.1f}, server CPU {r['cpu']:.2f} cores"
              f" → {'sustained' if sustained else 'NOT sustained'}")
        if not sustained:
            break
        best = n
    if best is not None:
        print(f"  largest sustained: {best * 15} segments ({best} suits) at 100 Hz")


# ------------------------------------------------------------------------------------------------
# lab: recording + HTTP API + one WebSocket client per suit, one sample per message
# ------------------------------------------------------------------------------------------------
C_NODE = REPO / "clients" / "c" / "build" / "bodycap-c-node"
READ_TOKEN = "bench-read-token"


def ws_clients_main(args) -> int:
    """One WebSocket stream client per URL (``--urls``, comma-separated), all in this process:
    connects them all, prints ``counting``, counts the frames each receives for ``--duration``
    seconds, prints ``{"frames": {url: n}, "seconds": s}`` and exits.  Frames are counted, not
    parsed, and every frame is read as it comes (no flow-control messages)."""
    import asyncio

    from websockets.asyncio.client import connect

    urls = args.urls.split(",")
    counts = dict.fromkeys(urls, 0)
    window = {"on": False}

    async def client(url, ready):
        async with connect(url, max_size=1 << 20, compression=None, open_timeout=30) as ws:
            ready.set()
            async for _msg in ws:
                if window["on"]:
                    counts[url] += 1

    async def run():
        events = [asyncio.Event() for _ in urls]
        tasks = [asyncio.create_task(client(u, e)) for u, e in zip(urls, events)]
        await asyncio.wait_for(asyncio.gather(*(e.wait() for e in events)), 60)
        await asyncio.sleep(1.0)  # past the newest frame each gets on connecting
        print("counting", flush=True)
        t0 = time.monotonic()
        window["on"] = True
        await asyncio.sleep(args.duration)
        window["on"] = False
        seconds = time.monotonic() - t0
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        print(json.dumps({"frames": counts, "seconds": seconds}), flush=True)

    asyncio.run(run())
    return 0


def _scrape(ports: list[int]) -> dict[str, float]:
    """Frames the servers' tickers skipped (``bodycap_frames_late_total``) and stream frames not
    sent to a client (``bodycap_stream_frames_dropped_total``, every reason), summed over
    ``ports``' ``/metrics``."""
    import urllib.request

    out = {"frames_late": 0.0, "stream_dropped": 0.0}
    for port in ports:
        req = urllib.request.Request(f"http://127.0.0.1:{port}/metrics",
                                     headers={"Authorization": f"Bearer {READ_TOKEN}"})
        with urllib.request.urlopen(req, timeout=10) as r:
            for row in r.read().decode().splitlines():
                name = row.split("{", 1)[0].split(" ", 1)[0]
                if name == "bodycap_frames_late_total":
                    out["frames_late"] += float(row.rsplit(" ", 1)[1])
                elif name == "bodycap_stream_frames_dropped_total":
                    out["stream_dropped"] += float(row.rsplit(" ", 1)[1])
    return out


def _status_replies(session, key: str = "bodycap/*/status", timeout: float = 10.0) -> list[dict]:
    return [json.loads(r.ok.payload.to_bytes()) for r in session.get(key, timeout=timeout) if r.ok is not None]


def _wait_live(session, suits: list[str], timeout: float) -> str | None:
    """Every suit reports its 15 segments live (ok/uncalibrated) in one status round: None, or
    what was missing at the deadline."""
    deadline = time.monotonic() + timeout
    while True:
        live = {st["suit"]: sum(seg["status"] in ("ok", "uncalibrated") for seg in st["segments"])
                for st in _status_replies(session, timeout=5)}
        missing = {s: live.get(s, 0) for s in suits if live.get(s, 0) != len(SEGMENTS)}
        if not missing:
            return None
        if time.monotonic() > deadline:
            return f"live segments per suit not live: {missing}"
        time.sleep(0.2)  # polling the servers' status


def bench_lab(n_suits: int, duration_s: float = 12.0, servers: int = 1, nodes: str = "c",
              verbose: bool = True, without: frozenset = frozenset()) -> dict:
    """A lab-like run: ``servers`` × ``bodycap serve`` (recording into a temporary directory, the
    HTTP API with a read token) owning the suits by ``--suits`` partitions, ``n_suits`` × 15
    segments × 100 Hz nodes sending one sample per message (``nodes="c"``: one bodycap-c-node
    process per suit, the sim source, like a hub board; ``"python"``: 4 publisher processes of
    ``NodePublisher``), one WebSocket stream client per suit (one process), ``duration_s``
    counted after the warm-up; ``without`` may hold ``record`` (``--no-record``), ``ws`` (no
    WebSocket client; the frames are then counted by a zenoh subscriber) and ``http`` (``--http
    off``, implies ``ws``) to see what each costs.
    Returns the figures (see the module docstring)."""
    if nodes == "c" and not C_NODE.exists():
        raise RuntimeError(f"{C_NODE} not found: run `make c-node` (or use --nodes python)")
    suits = [f"p{i % servers}-s{i:02d}" for i in range(n_suits)]
    owner = {s: int(s[1:s.index("-")]) for s in suits}
    if "http" in without:
        without = without | {"ws"}
    node_seconds = duration_s + 12.0  # warm-up, WebSocket connection, counting, margin
    load0 = os.getloadavg()[0]
    if verbose:
        print(f"lab: {n_suits} suits × 15 segments × 100 Hz = {n_suits * 1500} samples/s, 1 sample per message, "
              f"{nodes} nodes, {servers} server process(es) with recording and HTTP, {n_suits} WebSocket clients, "
              f"{duration_s:g} s counted{'; without ' + ', '.join(sorted(without)) if without else ''}; "
              f"load average {load0:.2f}")
    old_token = os.environ.get("BODYCAP_READ_TOKEN")
    os.environ["BODYCAP_READ_TOKEN"] = READ_TOKEN
    tmp = tempfile.TemporaryDirectory(prefix="bodycap-bench-lab-")
    srv, ports, procs, ws, metrics = [], [], [], None, None
    first_seq: dict[tuple[str, str], int] = {}
    try:
        for j in range(servers):
            ports.append(free_port())
            srv.append(Server("--suits", f"p{j}-$*", "--server-id", f"bench-lab-{j}",
                              http=None if "http" in without else f"127.0.0.1:{ports[j]}",
                              sessions=None if "record" in without else Path(tmp.name) / f"server-{j}"))
        with zenoh.open(build_config("client", connect=[x.endpoint for x in srv])) as obs:
            # the first sequence number each segment's stream reaches the servers with: what a node
            # sent before it (its first messages after connecting) the servers never saw
            lock = threading.Lock()

            def on_raw(smp):
                _, suit, _imu, seg = str(smp.key_expr).split("/")
                seq = int.from_bytes(smp.payload.to_bytes()[12:20], "little")
                with lock:
                    first_seq.setdefault((suit, seg), seq)

            raw = obs.declare_subscriber("bodycap/*/imu/*", on_raw)
            if nodes == "c":
                for s in suits:
                    procs.append(subprocess.Popen(
                        [str(C_NODE), "--suit", s, "--segments", ",".join(SEGMENTS), "--connect", srv[owner[s]].endpoint,
                         "--rate", "100", "--batch", "1", "--duration", str(node_seconds)],
                        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True))
            else:
                for g in (suits[i::4] for i in range(4)):
                    if g:
                        procs.append(subprocess.Popen(
                            [sys.executable, __file__, "publisher", "--pub-suits", ",".join(g),
                             "--endpoint", ",".join(x.endpoint for x in srv), "--duration", str(node_seconds),
                             "--batch", "1"], stdout=subprocess.PIPE, text=True, cwd=REPO))
                for proc in procs:
                    proc.stdout.readline()  # "ready": simulated, connected, publishing
            deadline = time.monotonic() + 30
            # (Python nodes are zenoh peers of the servers: their messages do not reach this client
            # session, and every sample they send counts)
            while nodes == "c" and len(first_seq) < n_suits * len(SEGMENTS) and time.monotonic() < deadline:
                time.sleep(0.1)  # waiting for every segment's first message
            raw.undeclare()
            problem = _wait_live(obs, suits, 30.0)
            if problem:
                print(f"  not every suit came live within 30 s: {problem}", flush=True)
            urls = [f"ws://127.0.0.1:{ports[owner[s]]}/api/v1/suits/{s}/stream?token={READ_TOKEN}" for s in suits]
            pids = [x.proc.pid for x in srv]
            if "ws" in without:
                zcount = dict.fromkeys(suits, 0)
                window = threading.Event()

                def on_frame(smp):
                    if window.is_set():
                        zcount[str(smp.key_expr).split("/")[1]] += 1

                sub = obs.declare_subscriber("bodycap/*/pose", on_frame)
                time.sleep(1.0)  # the subscription reaches the servers
                cpu0, nodes0, t0 = sum(cpu_seconds(p) for p in pids), sum(cpu_seconds(p.pid) for p in procs), time.monotonic()
                window.set()
                time.sleep(duration_s)
                window.clear()
                cpu1, nodes1, t1 = sum(cpu_seconds(p) for p in pids), sum(cpu_seconds(p.pid) for p in procs), time.monotonic()
                sub.undeclare()
                counted = {"frames": {u: zcount[s] for u, s in zip(urls, suits)}, "seconds": t1 - t0}
                ws0 = ws1 = 0.0
            else:
                ws = subprocess.Popen([sys.executable, __file__, "ws-clients", "--urls", ",".join(urls),
                                       "--duration", str(duration_s)], stdout=subprocess.PIPE, text=True, cwd=REPO)
                if ws.stdout.readline().strip() != "counting":
                    raise RuntimeError("the WebSocket clients did not connect")
                cpu0, nodes0, ws0, t0 = (sum(cpu_seconds(p) for p in pids), sum(cpu_seconds(p.pid) for p in procs),
                                         cpu_seconds(ws.pid), time.monotonic())
                m0 = _scrape(ports)
                counted = json.loads(ws.stdout.readline())
                cpu1, nodes1, ws1, t1 = (sum(cpu_seconds(p) for p in pids), sum(cpu_seconds(p.pid) for p in procs),
                                         cpu_seconds(ws.pid), time.monotonic())
                m1 = _scrape(ports)
                metrics = {k: m1[k] - m0[k] for k in m0}
                ws.wait(30)
            load1 = os.getloadavg()[0]
            outs = [p.communicate(timeout=node_seconds + 60)[0] for p in procs]
            # the servers may still hold a backlog: wait until the fused count stops growing
            replies, before, deadline = [], -1, time.monotonic() + 20
            while time.monotonic() < deadline:
                time.sleep(0.5)  # polling the servers' status
                replies = _status_replies(obs)
                now_fused = sum(seg["samples"] for st in replies for seg in st["segments"])
                if now_fused == before:
                    break
                before = now_fused
        files = [f for f in Path(tmp.name).rglob("*") if f.is_file() and f.suffix == ".mcap"]
        recorded_mb = sum(f.stat().st_size for f in files) / 1e6
    finally:
        for p in procs + ([ws] if ws else []):
            if p.poll() is None:
                p.kill()
        for x in srv:
            x.close()
        tmp.cleanup()
        if old_token is None:
            os.environ.pop("BODYCAP_READ_TOKEN", None)
        else:
            os.environ["BODYCAP_READ_TOKEN"] = old_token
    published = None
    if nodes == "c":
        sent, published = 0, 0
        for out in outs:
            fields = dict(kv.split("=") for kv in out.strip().splitlines()[-1].split()[1:])
            sent += int(fields["samples"])
            published += int(fields["batches"])  # one sample per message
    else:
        results = [json.loads(out.strip().splitlines()[-1]) for out in outs]
        sent = sum(r["sent_per_segment"] * len(r["suits"]) * len(SEGMENTS) for r in results)
    unseen_start = sum(first_seq.values())
    fused = sum(seg["samples"] for st in replies for seg in st["segments"] if st["suit"] in owner)
    drops: dict[str, int] = {}
    for st in replies:
        for seg in st["segments"]:
            for reason, n in seg["drops"].items():
                drops[reason] = drops.get(reason, 0) + n
    by_url = counted["frames"]
    seconds = counted["seconds"]
    frame_rates = [by_url[u] / seconds for u in urls]
    lost = sent - unseen_start - fused
    out = {"suits": n_suits, "servers": servers, "sent": sent, "published": published, "fused": fused,
           "unseen_start": unseen_start,
           "lost": lost, "drops": drops, "cpu": (cpu1 - cpu0) / (t1 - t0), "nodes_cpu": (nodes1 - nodes0) / (t1 - t0),
           "ws_cpu": (ws1 - ws0) / (t1 - t0), "frame_rate_min": min(frame_rates),
           "frame_rate_mean": float(np.mean(frame_rates)), "recorded_files": len(files), "recorded_mb": recorded_mb,
           "load": (load0, load1), "status_suits": len({st["suit"] for st in replies}), "metrics": metrics}
    out["sustained"] = lost == 0 and not drops and out["frame_rate_min"] >= 95.0
    if verbose:
        line("samples sampled by the nodes", sent, "")
        if published is not None:
            line("  of which published (a node holds the rest when its link blocks)", published, "")
        line("  of which before a segment's first message seen", unseen_start, "")
        line("samples fused (status)", fused, "")
        # no drop counted and no sequence gap: what is missing was still queued in a server that
        # fell behind (or in flight) when the nodes stopped
        line("samples not fused (sampled − unseen at start − fused)", lost, "", None)
        print(f"  drops by reason: {drops or 'none'}; suits answering status: {out['status_suits']} of {n_suits}")
        line("server CPU (cores, all server processes)", out["cpu"], "cores")
        line("node CPU (cores, all node processes)", out["nodes_cpu"], "cores")
        line("WebSocket client CPU (cores, one process)", out["ws_cpu"], "cores")
        line("WebSocket frames per suit per second (mean)", out["frame_rate_mean"], "Hz", 100.0 - 1.0 / seconds, "higher")
        line("WebSocket frames per suit per second (worst suit)", out["frame_rate_min"], "Hz", 95.0, "higher")
        if metrics is not None:
            print(f"  while counting: frames the servers' tickers skipped {metrics['frames_late']:.0f}, "
                  f"stream frames not sent to a client {metrics['stream_dropped']:.0f}")
        print(f"  recorded: {len(files)} MCAP files, {recorded_mb:.1f} MB; load average {load0:.2f} → {load1:.2f}")
    return out


def _lab_row(r: dict) -> str:
    held = f" ({r['sent'] - r['published']} never published)" if r["published"] is not None and r["lost"] else ""
    return (f"lost {r['lost']}{held}, drops {r['drops'] or 0}, WS frames/suit/s min {r['frame_rate_min']:.1f} "
            f"mean {r['frame_rate_mean']:.1f}, server CPU {r['cpu']:.2f} cores, nodes {r['nodes_cpu']:.2f}, "
            f"WS clients {r['ws_cpu']:.2f}, load {r['load'][0]:.1f}→{r['load'][1]:.1f}"
            + (f", ticks skipped {r['metrics']['frames_late']:.0f}, stream frames dropped "
               f"{r['metrics']['stream_dropped']:.0f}" if r["metrics"] is not None else ""))


def bench_lab_sweep(counts, duration_s: float = 12.0, servers: int = 1, nodes: str = "c",
                    without: frozenset = frozenset()) -> int | None:
    print(f"lab sweep: largest number of segments sustained at 100 Hz with recording, HTTP and one WebSocket "
          f"client per suit, 1 sample per message, {nodes} nodes, {servers} server process(es), "
          f"{duration_s:g} s each{'; without ' + ', '.join(sorted(without)) if without else ''}")
    best = None
    for n in counts:
        r = bench_lab(n, duration_s, servers, nodes, verbose=False, without=without)
        print(f"  {n:3d} suits = {n * 15:4d} segments: {_lab_row(r)} → "
              f"{'sustained' if r['sustained'] else 'NOT sustained'}", flush=True)
        if not r["sustained"]:
            break
        best = n
    if best is not None:
        print(f"  largest sustained: {best * 15} segments ({best} suits) at 100 Hz")
    return best


def bench_lab_scaling(n_suits: int, duration_s: float = 12.0, nodes: str = "c") -> None:
    print(f"lab scaling: the same load ({n_suits} suits × 15 segments, 1 sample per message, {nodes} nodes) on "
          f"one server process, then on two (--suits partitions), {duration_s:g} s each")
    one = bench_lab(n_suits, duration_s, 1, nodes, verbose=False)
    print(f"  1 process : {_lab_row(one)} → {'sustained' if one['sustained'] else 'NOT sustained'}", flush=True)
    two = bench_lab(n_suits, duration_s, 2, nodes, verbose=False)
    print(f"  2 processes: {_lab_row(two)} → {'sustained' if two['sustained'] else 'NOT sustained'}", flush=True)
    print(f"  {'figure':<44} {'1 process':>10} {'2 processes':>12} {'2/1':>6}")
    for name, key in (("WS frames per suit per second, worst suit", "frame_rate_min"),
                      ("WS frames per suit per second, mean", "frame_rate_mean"),
                      ("samples fused", "fused"), ("server CPU (cores)", "cpu")):
        ratio = two[key] / one[key] if one[key] else float("nan")
        print(f"  {name:<44} {one[key]:10.2f} {two[key]:12.2f} {ratio:6.2f}")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("part", nargs="?", default="all",
                   choices=("all", "components", "latency", "scale", "sweep", "lab", "lab-sweep", "lab-scaling",
                            "publisher", "latency-publisher", "ws-clients"))
    p.add_argument("--suits", type=int, default=20)
    p.add_argument("--batch", type=int, default=10)
    p.add_argument("--servers", type=int, default=1, help="scale: server processes sharing the suits")
    p.add_argument("--duration", type=float, default=20.0)
    p.add_argument("--pub-suits", default="")
    p.add_argument("--endpoint", default="")
    p.add_argument("--counts", default="6,8,10,12,14,16,20", help="sweep: suit counts to try, in order")
    p.add_argument("--nodes", choices=("c", "python"), default="c",
                   help="lab: bodycap-c-node per suit (default) or Python NodePublisher processes")
    p.add_argument("--urls", default="")
    p.add_argument("--without", default="", help="lab, lab-sweep: leave out record, ws and/or http "
                                                 "(comma-separated), to see what each costs")
    p.add_argument("--samples", type=int, default=0)
    p.add_argument("--out", default="")
    args = p.parse_args()
    if args.part == "publisher":
        return publisher_main(args)
    if args.part == "latency-publisher":
        return latency_publisher_main(args)
    if args.part == "ws-clients":
        return ws_clients_main(args)
    if args.part in ("all", "components"):
        bench_components()
    if args.part in ("all", "latency"):
        bench_latency(min(args.duration, 15.0))
    if args.part in ("all", "scale"):
        bench_scale(args.suits, args.duration, args.batch, servers=args.servers)
    if args.part in ("all", "sweep"):
        bench_sweep(tuple(int(c) for c in args.counts.split(",")), batch=args.batch)
    lab_s = min(args.duration, 15.0)
    without = frozenset(w for w in args.without.split(",") if w)
    if without - {"record", "ws", "http"}:
        p.error(f"--without: unknown {', '.join(sorted(without - {'record', 'ws', 'http'}))} (record, ws, http)")
    if args.part == "lab":
        bench_lab(args.suits, lab_s, args.servers, args.nodes, without=without)
    if args.part == "lab-sweep":
        bench_lab_sweep(tuple(int(c) for c in args.counts.split(",")), lab_s, args.servers, args.nodes, without)
    if args.part == "lab-scaling":
        bench_lab_scaling(args.suits, lab_s, args.nodes)
    return 0


if __name__ == "__main__":
    sys.exit(main())
