"""Shared helpers of the sessions tests: synthetic wire batches and file readers."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from server.protocol import wire
from server.session import rawpack
from server.session.reader import Msg
from tests.pipeline_helpers import wait_until

SEGMENTS15 = ["pelvis", "torso", "head", "upper_arm_l", "upper_arm_r", "forearm_l", "forearm_r",
              "hand_l", "hand_r", "thigh_l", "thigh_r", "shank_l", "shank_r", "foot_l", "foot_r"]


def make_payload(segment_index: int, seq: int, n: int, rate_hz: float = 100.0, mag: bool = True,
                 seed: int | None = None) -> bytes:
    rng = np.random.default_rng(seq * 31 + segment_index if seed is None else seed)
    t_us = (np.arange(seq, seq + n) * (1e6 / rate_hz)).astype(np.int64) + 1_000_000 * segment_index
    gyr = rng.normal(0, 0.5, (n, 3))
    acc = rng.normal(0, 0.3, (n, 3)) + [0, 0, 9.81]
    m = rng.normal(0, 0.5, (n, 3)) + [0, 20, -40] if mag else None
    return wire.encode_batch(100 + segment_index, seq, t_us, gyr, acc, m)


def feed(recorder, suit: str, segments: list[str], batches: int, per_batch: int = 5) -> list[tuple[str, bytes]]:
    """Publish ``batches`` batches per segment into the recorder; returns what was published."""
    sent = []
    seqs = {s: 0 for s in segments}
    for _ in range(batches):
        for i, seg in enumerate(segments):
            payload = make_payload(i, seqs[seg], per_batch)
            recorder.raw(suit, seg, payload, wire.decode_batch(payload), time.time_ns())
            seqs[seg] += per_batch
            sent.append((seg, payload))
    return sent


def messages(path: Path) -> dict[str, list]:
    """topic → [(schema name, message)] from a complete file, through the ``mcap`` package's
    reader; a raw pack (``server.session.rawpack``) gives one message per payload."""
    out: dict[str, list] = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            name = schema.name if schema else None
            if channel.message_encoding == rawpack.ENCODING:
                out.setdefault(channel.topic, []).extend(
                    (name, Msg(t, t, rawpack.payload_sequence(p), p)) for t, p in rawpack.unpack(message.data, message.log_time))
            else:
                out.setdefault(channel.topic, []).append((name, message))
    return out


def decoded(path: Path, topic: str) -> list[dict]:
    return [json.loads(m.data) for _, m in messages(path).get(topic, [])]


def wait_for(predicate, timeout_s: float = 10.0, interval_s: float = 0.02):
    return wait_until(predicate, timeout_s, interval_s)


def simulated_session(directory: Path, *, suit: str = "sim", preset: str = "full_body",
                      motion: str = "walk", duration_s: float = 8.0, batch: int = 10,
                      calibrate_at_s: float | None = 2.5, seed: int = 1,
                      events: tuple[tuple[float, str, dict], ...] = (), **simulation) -> Path:
    """Record a simulated suit (skeleton.simulate) through the Recorder as fast as possible, with
    synthetic receive times (batch end + 3 ms); a calibration event at ``calibrate_at_s``, and
    ``events`` ``(time s, kind, data)`` at their times.  ``simulation``: further arguments of
    ``skeleton.simulate.SuitSimulator`` (``speed_m_s``, ``cadence_spm``, ...)."""
    import skeleton
    from skeleton.simulate import simulate_suit

    from server.session.recorder import Recorder

    model = skeleton.load_preset(preset)
    chunks = simulate_suit(model, motion, duration_s, rate_hz=100.0, seed=seed, **simulation)
    t0_ns = time.time_ns()
    names = list(chunks)
    n = len(chunks[names[0]].t)
    with Recorder(directory, flush_interval_s=0.2, idle_timeout_s=600) as rec:
        rec.set_config(suit, {"body_model": preset, "height_m": 1.75, "body": model.to_dict(),
                              "frame_rate_hz": 100.0, "calibration_window_s": 2.0})
        for start in range(0, n, batch):
            for i, seg in enumerate(names):
                c = chunks[seg]
                sl = slice(start, min(n, start + batch))
                t_us = (c.t[sl] * 1e6).astype(np.int64) + 5_000_000 * (i + 1)  # each node its own clock
                p = wire.encode_batch(200 + i, start, t_us, c.gyr[sl], c.acc[sl], c.mag[sl])
                recv = t0_ns + int(c.t[sl][-1] * 1e9) + 3_000_000 + i * 20_000
                rec.raw(suit, seg, p, wire.decode_batch(p), recv)
            if calibrate_at_s is not None and start <= calibrate_at_s * 100 < start + batch:
                rec.event(suit, "calibration", {"pose": "n-pose"}, time_ns=t0_ns + int(calibrate_at_s * 1e9))
            for at_s, kind, data in events:
                if start <= at_s * 100 < start + batch:
                    rec.event(suit, kind, data, time_ns=t0_ns + int(at_s * 1e9))
    return next(Path(directory).glob(f"{suit}_*.mcap"))
