"""Benchmark of the live pipeline: latency (node publish → pose frame) and scale (suits × segments).

Not a test: run ``.venv/bin/python tests/bench/bench_live.py [components|latency|scale|sweep|all]``.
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
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import signal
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
    def __init__(self, *extra: str):
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.log = Path(tempfile.gettempdir()) / f"bodycap-bench-serve-{os.getpid()}-{time.time():.0f}.log"
        self.proc = spawn("serve", "--zenoh-listen", self.endpoint, "--http", "off", "--no-record", *extra,
                          log=self.log)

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


def bench_latency(duration_s: float = 15.0) -> dict:
    """See the module docstring; returns the figures printed."""
    rate_hz = 1e6 / PUBLISH_DT_US
    print(f"latency: 1 suit × 15 segments × {rate_hz:.2f} Hz, 1 sample per message, frames at 100 Hz, "
          f"{duration_s:g} s; nodes, server and this subscriber in three processes")
    server = Server()
    n = int(duration_s * rate_hz)
    yaw, steps = yaw_sequence(n + 10)
    frames: list[tuple[float, bytes]] = []
    out = Path(tempfile.gettempdir()) / f"bodycap-bench-latency-{os.getpid()}.npy"
    try:
        with zenoh.open(build_config("client", connect=[server.endpoint])) as session:
            sub = session.declare_subscriber("bodycap/lat/pose", lambda smp: frames.append(
                (time.time(), smp.payload.to_bytes())))
            nodes = subprocess.run([sys.executable, __file__, "latency-publisher", "--endpoint", server.endpoint,
                                    "--samples", str(n), "--out", str(out)], cwd=REPO, timeout=duration_s + 60,
                                   stdout=subprocess.DEVNULL)
            if nodes.returncode != 0:
                raise RuntimeError(f"latency publisher failed ({nodes.returncode})")
            status = [json.loads(r.ok.payload.to_bytes()) for r in session.get("bodycap/lat/status", timeout=5)
                      if r.ok is not None]
            sub.undeclare()
        pub_times = np.load(out)
    finally:
        server.close()
        out.unlink(missing_ok=True)

    warm = int(2.0 * rate_hz)  # skip the first seconds (filter start, clock estimate)
    # what a frame shows for sample k: the filter reports its state carried forward by
    # `output_lead` sample periods along the rate (estimators.Params), i.e. yaw[k] + lead·step[k]
    from estimators.params import Params

    shown = yaw + Params().output_lead * steps
    docs = [(recv, json.loads(payload)) for recv, payload in frames]
    ticks = np.array([d["time"] for _, d in docs])
    first_frame: dict[tuple[int, int], int] = {}  # (segment, sample) → index of the first frame with it
    newest_pub = np.nanmax(pub_times, axis=0)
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
    print(f"  samples traced into frames: {len(incl)} of {expected} ({len(incl) / max(expected, 1):.1%})")
    drift = [seg["clock_drift_ppm"] for st in status for seg in st["segments"] if seg["clock_drift_ppm"] is not None]
    if drift:
        print(f"  server clock estimate: drift median {np.median(drift):.1f} ppm (true: 0)")
    line("publish → ready for the next tick, p50", ready_quantile(0.5), "ms")
    line("publish → ready for the next tick, p99", ready_quantile(0.99), "ms")
    line("  of which server receive → fused (status median)", float(np.median(fuse)) if fuse else np.nan, "ms")
    line("frame tick → frame arrival (assembly + publish), p50", pct(lag, 50), "ms")
    line("frame tick → frame arrival (assembly + publish), p99", pct(lag, 99), "ms")
    line("excluding frame-period wait: p50", pct(excl, 50), "ms", 2.0)
    line("excluding frame-period wait: p99", pct(excl, 99), "ms", 5.0)
    line("including frame-period wait: p50", pct(incl, 50), "ms")
    line("including frame-period wait: p99", pct(incl, 99), "ms")
    return {"incl_p50": pct(incl, 50), "incl_p99": pct(incl, 99), "excl_p50": pct(excl, 50),
            "excl_p99": pct(excl, 99)}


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


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("part", nargs="?", default="all", choices=("all", "components", "latency", "scale", "sweep",
                                                               "publisher", "latency-publisher"))
    p.add_argument("--suits", type=int, default=20)
    p.add_argument("--batch", type=int, default=10)
    p.add_argument("--servers", type=int, default=1, help="scale: server processes sharing the suits")
    p.add_argument("--duration", type=float, default=20.0)
    p.add_argument("--pub-suits", default="")
    p.add_argument("--endpoint", default="")
    p.add_argument("--counts", default="6,8,10,12,14,16,20", help="sweep: suit counts to try, in order")
    p.add_argument("--samples", type=int, default=0)
    p.add_argument("--out", default="")
    args = p.parse_args()
    if args.part == "publisher":
        return publisher_main(args)
    if args.part == "latency-publisher":
        return latency_publisher_main(args)
    if args.part in ("all", "components"):
        bench_components()
    if args.part in ("all", "latency"):
        bench_latency(min(args.duration, 15.0))
    if args.part in ("all", "scale"):
        bench_scale(args.suits, args.duration, args.batch, servers=args.servers)
    if args.part in ("all", "sweep"):
        bench_sweep(tuple(int(c) for c in args.counts.split(",")), batch=args.batch)
    return 0


if __name__ == "__main__":
    sys.exit(main())
