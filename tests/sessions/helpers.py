"""Shared helpers of the sessions tests: synthetic wire batches and file readers."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from server import wire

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
    """topic → [(schema name, message)] from a complete file."""
    out: dict[str, list] = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            out.setdefault(channel.topic, []).append((schema.name if schema else None, message))
    return out


def decoded(path: Path, topic: str) -> list[dict]:
    return [json.loads(m.data) for _, m in messages(path).get(topic, [])]


def wait_for(predicate, timeout_s: float = 10.0, interval_s: float = 0.02):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval_s)
    return predicate()
