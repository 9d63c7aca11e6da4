"""Benchmark of the recorder: file size per suit and recording cost, per file format, and the
recorder thread's throughput by batch size.

Run: ``.venv/bin/python tests/bench/bench_recorder.py [--seconds 3] [--suit-seconds 20]``.

**One suit** (what a session costs): a simulated 15-segment suit (``full_body``, walk, 100 Hz)
goes through a real ``Runtime`` — its ingest, the filter worker's ``process``, the frame tick
run by hand on simulated time — into a sink that keeps what the runtime records; that stream is
then written by a ``SessionWriter`` on one thread, flushing every ``flush`` seconds of data as
the recorder does every ``flush_interval_s`` of wall-clock time:

- *format 1*: the writer of the format-1 layout (``git show REV:server/session/writer.py``,
  ``--before-rev``, default ``ee537b0``, the last commit before the uniform series) fed what
  the runtime recorded then: every published frame
  (document and JSON; ``/pose``, ``/skeleton``, ``/joints`` at shortest exact digits),
  ``/imu`` per sample and every orientation; flushed every 1 s;
- *format 2*: the writer of ``--format2-rev`` (default ``0db97c3``, the last commit writing one
  ``/raw`` message per payload) fed the recorded series (``GridFrame`` arrays on the 100 Hz grid:
  ``/skeleton``, ``/joints`` fixed-point, ``/status``), no ``/imu``, ``/orientation`` every 4
  samples (25 Hz), zstd level 3, flushed every 1 s;
- *format 3*: this checkout's writer as the recorder runs it: ``/raw`` in raw packs
  (``server.session.rawpack``), ``/orientation`` every ``ORIENTATION_EVERY_SAMPLES`` samples,
  zstd level ``RECORD_ZSTD_LEVEL``, flushed every ``recorder.FLUSH_INTERVAL_S`` (0.2 s); and
  the same flushed every 1 s (what the shorter flush costs).

Printed per node batch size (samples per message): kB/s, MB per minute and GB per hour of one
suit, the writer's CPU per second of recording and per 1 000 samples/s, and the frame thread's
cost per tick of the live frame and of the recorded one.  **Throughput**: pre-encoded batches fed
into a real ``Recorder`` as fast as its queue takes them: samples/s written, the ``raw()`` call
time, bytes per sample.  Prints figures only; asserts nothing.
"""

from __future__ import annotations

import argparse
import importlib.util
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

SUIT = "bench"
BEFORE_REV = "ee537b0"  # the last commit whose recorder wrote /pose, /imu and every orientation
FORMAT2_REV = "0db97c3"  # the last commit whose recorder wrote one /raw message per payload


def throughput(batch: int, seconds: float) -> tuple[float, float, float, int]:
    from server.protocol import wire
    from server.session.recorder import Recorder
    from tests.sessions.helpers import SEGMENTS15, make_payload

    base = [wire.decode_batch(make_payload(i, 0, batch)) for i in range(15)]
    with tempfile.TemporaryDirectory() as tmp:
        rec = Recorder(tmp, max_queue=10**7, min_stream_s=0)
        n_calls, k = 0, 0
        t0 = time.perf_counter()
        put = 0.0
        while time.perf_counter() - t0 < seconds:
            for i, seg in enumerate(SEGMENTS15):
                b = base[i]
                bb = wire.Batch(b.clock_id, k * batch, b.t_us + 10_000 * batch * k, b.gyr, b.acc, b.mag)
                p = bb.encode()
                t = time.perf_counter()
                rec.raw("bench", seg, p, bb, time.time_ns())
                put += time.perf_counter() - t
                n_calls += 1
            k += 1
        rec.close()
        total = time.perf_counter() - t0
        size = sum(f.stat().st_size for f in Path(tmp).glob("*.mcap"))
        dropped = sum(rec.status()["dropped"].values())
    samples = n_calls * batch
    return samples / total, put / n_calls * 1e6, size / samples, dropped


class Keep:
    """A recording sink that keeps every call (what the recorder's queue would carry)."""

    def __init__(self):
        self.items: list[tuple] = []

    def raw(self, suit, segment, payload, batch, recv_time_ns):
        self.items.append(("raw", segment, payload, batch, recv_time_ns))

    def orientations(self, suit, time_s, orientations):
        self.items.append(("orientations", time_s, dict(orientations)))

    def frame(self, frame, json_bytes=None):
        self.items.append(("frame", frame, json_bytes))

    def event(self, suit, kind, data=None, time_ns=None):
        pass

    def set_config(self, suit, config):
        pass


def simulate(batch: int, seconds: float):
    """The runtime's recorded stream of one simulated suit: (kept items, published frames, config,
    samples, ticker)."""
    import skeleton
    from server.live.config import RuntimeConfig
    from server.live.runtime import Runtime
    from server.protocol import wire
    from skeleton.simulate import simulate_suit

    chunks = simulate_suit(skeleton.load_preset("full_body"), "walk", seconds, rate_hz=100.0, seed=1)
    keep = Keep()
    rt = Runtime(None, RuntimeConfig(), recorder=keep)
    names = list(chunks)
    n = len(chunks[names[0]].t)
    t0 = 1_800_000_000.0
    published = []
    for k in range(n):
        if (k + 1) % batch == 0 or k == n - 1:
            lo = k + 1 - batch if (k + 1) % batch == 0 else k - k % batch
            for i, name in enumerate(names):
                c = chunks[name]
                sl = slice(lo, k + 1)
                t_us = np.round(c.t[sl] * 1e6).astype(np.int64) + 3_000_000 * (i + 1)
                p = wire.encode_batch(10 + i, lo, t_us, c.gyr[sl], c.acc[sl], c.mag[sl])
                rt.ingest.handle_payload(f"bodycap/{SUIT}/imu/{name}", p, t0 + c.t[k] + 0.002)
            rt.process(rt.queue.drain(0))
        published.extend(rt.tick(t0 + k / 100.0 + 0.003))
    config = rt.registry.suit_config(rt.registry.suits[SUIT])
    return keep.items, published, config, n * len(names), rt.ticker


def load_writer(rev: str):
    """``SessionWriter`` of ``rev``'s ``server/session/writer.py`` (None when git cannot show it)."""
    try:
        source = subprocess.run(["git", "show", f"{rev}:server/session/writer.py"], cwd=REPO, check=True,
                                capture_output=True, text=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return None
    path = Path(tempfile.mkdtemp()) / "writer_before.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location("bench_writer_before", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.SessionWriter


def write(writer_cls, items, frames, config, seconds: float, flush_s: float = 1.0) -> tuple[int, float]:
    """Write the stream as the recorder thread does (flush every ``flush_s`` of data): (bytes, CPU s).

    ``frames``: None to write the frames among ``items``, else these (frame, JSON) instead."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "s.mcap"
        w = writer_cls(path, suit=SUIT, session_id="s", start_ns=1_800_000_000 * 10**9, config=config)
        frame_iter = iter(frames or ())
        pending_frame = next(frame_iter, None)
        last_flush = None
        c0 = time.process_time()
        for item in items:
            kind = item[0]
            if kind == "raw":
                recv_ns = item[4]
                while pending_frame is not None and pending_frame.frame.time * 1e9 <= recv_ns:
                    w.write_frame(pending_frame.frame, pending_frame.json)
                    pending_frame = next(frame_iter, None)
                w.write_raw(item[1], item[2], item[3], recv_ns)
                if last_flush is None:
                    last_flush = recv_ns
                elif recv_ns - last_flush >= flush_s * 1e9:
                    w.flush()
                    last_flush = recv_ns
            elif kind == "orientations":
                w.write_orientations(item[1], item[2])
            elif kind == "frame" and frames is None:
                w.write_frame(item[1], item[2])
        while pending_frame is not None:
            w.write_frame(pending_frame.frame, pending_frame.json)
            pending_frame = next(frame_iter, None)
        w.close()
        cpu = time.process_time() - c0
        return path.stat().st_size, cpu


def suit_figures(batch: int, seconds: float, before_cls, format2_cls) -> None:
    import functools

    from server.session import layout
    from server.session.recorder import FLUSH_INTERVAL_S
    from server.session.writer import SessionWriter

    items, published, config, samples, ticker = simulate(batch, seconds)
    rate = samples / seconds
    ticks = len(published)
    flush_s = FLUSH_INTERVAL_S
    live = functools.partial(SessionWriter, zstd_level=layout.RECORD_ZSTD_LEVEL)
    rows = []
    if before_cls is not None:
        rows.append(("1", 1.0, *write(before_cls, items, published, config, seconds)))
    if format2_cls is not None:
        rows.append(("2", 1.0, *write(functools.partial(format2_cls, orientation_every=4), items, None, config, seconds)))
    rows.append(("3", flush_s, *write(live, items, None, config, seconds, flush_s)))
    rows.append(("3", 1.0, *write(live, items, None, config, seconds, 1.0)))
    for label, flush, size, cpu in rows:
        kbs = size / seconds / 1e3
        print(f"{batch:5d} {label:>6s} {flush:5.2f} {kbs:8.1f} {kbs * 60 / 1e3:7.2f} {kbs * 3600 / 1e6:6.3f} "
              f"{cpu / seconds * 1e3:9.2f} {cpu / seconds * 1e3 / (rate / 1000):14.2f}")
    print(f"{'':5s} frame thread per tick: live frame {ticker.frame_time_s / ticks * 1e6:6.0f} µs, "
          f"recorded frame {ticker.record_time_s / ticks * 1e6:6.0f} µs "
          f"({ticker.frames_recorded} recorded, {ticks} ticks)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=3.0, help="throughput run per batch size")
    ap.add_argument("--suit-seconds", type=float, default=20.0, help="simulated session length per batch size")
    ap.add_argument("--before-rev", default=BEFORE_REV, help="git revision of the format-1 writer")
    ap.add_argument("--format2-rev", default=FORMAT2_REV, help="git revision of the format-2 writer")
    args = ap.parse_args()
    before = load_writer(args.before_rev)
    format2 = load_writer(args.format2_rev)
    print(f"one 15-segment suit at 100 Hz, {args.suit_seconds:g} s simulated walk "
          f"(format 1: writer of {args.before_rev}{'' if before else ' — not available'}; "
          f"format 2: writer of {args.format2_rev}{'' if format2 else ' — not available'})")
    print(f"{'batch':>5s} {'format':>6s} {'flush':>5s} {'kB/s':>8s} {'MB/min':>7s} {'GB/h':>6s} {'CPU ms/s':>9s} {'ms/s per 1k/s':>14s}")
    for batch in (1, 5, 10):
        suit_figures(batch, args.suit_seconds, before, format2)
    print()
    print("recorder thread throughput (raw batches only)")
    print(f"{'batch':>5s} {'samples/s':>10s} {'vs 30k target':>14s} {'raw() us':>9s} {'bytes/sample':>13s} {'dropped':>8s}")
    for batch in (1, 5, 10):
        rate, call_us, per_sample, dropped = throughput(batch, args.seconds)
        print(f"{batch:5d} {rate:10.0f} {rate / 30000:13.1f}x {call_us:9.1f} {per_sample:13.1f} {dropped:8d}")


if __name__ == "__main__":
    main()
