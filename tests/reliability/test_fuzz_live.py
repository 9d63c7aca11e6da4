"""Fuzz on a live server: invalid and hostile wire payloads on the real keys of a streaming suit.

A real ``bodycap serve`` owning suit ``fz`` and a real ``bodycap node sim`` holding ``pelvis``
(motion ``still``).  The test captures a few of the node's own batches from the wire and sends,
from its own process, N payloads (2 000; 100 000 under ``make reliability``) on the suit's real
keys: hypothesis-drawn payloads (random bytes, random headers, well-formed batches with arbitrary
float32 values, NaN and infinity included) and mutations of the captured valid batches — bit
flips, truncation and extension, header field changes with and without a fixed CRC, count/CRC
mismatches and valid-CRC batches of garbage values.  A valid batch that carries the holder's
clock id is sent to a segment nobody holds (a spoofer who knows the holder's clock id is that
node, as far as the wire can tell); on the held segment every valid batch has a foreign clock id.

It checks: the server process is alive; every orientation of every frame is finite; the held
segment's orientation never steps by more than 5° between consecutive frames (no filter reset, no
foreign sample fused); no frame seq is missing; resident memory stays bounded: at most +30 MB
from before the first payload (the state of the segments the payloads create) and, in the full
run, at most +10 MB from 12 s after the first 2 000 payloads (mutations, sent first: the free
segments then exist and have filled their output history) to the last.
"""

from __future__ import annotations

import math
import random
import struct
import zlib

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pipeline_helpers import wait_until
from reliability_helpers import FULL, LiveServer, frame_figures, report, rss_mb
from server.protocol import keys, wire

SUIT = "fz"
HELD = "pelvis"
FREE = ["torso", "head", "thigh_l", "shank_r"]  # body-model segments nobody streams
N = 100_000 if FULL else 2_000
N_HYPOTHESIS = N // 5
JUMP_DEG = 5.0
RSS_BUDGET_MB = 30.0  # from before the first payload: the free segments' state is created then
WARM = 2_000 if FULL else 500  # mutations sent first, then the warm RSS is read
GROWTH_BUDGET_MB = 10.0  # from then to the end: what N payloads may add
CRC = struct.Struct("<I")


def _recrc(body: bytes) -> bytes:
    return body + CRC.pack(zlib.crc32(body))


def _angle_deg(q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
    dot = np.abs(np.sum(q0 * q1, axis=1)) / (np.linalg.norm(q0, axis=1) * np.linalg.norm(q1, axis=1))
    return np.degrees(2 * np.arccos(np.clip(dot, -1.0, 1.0)))


class Sender:
    """Puts payloads on the suit's keys, keeping the held segment free of the holder's identity."""

    def __init__(self, session):
        self.put = session.put
        self.rss_warm = None
        self.sent = 0
        self.valid = 0
        self.rng = random.Random(14)

    def send(self, payload: bytes) -> None:
        key_segment = HELD if self.rng.random() < 0.5 else self.rng.choice(FREE)
        try:
            batch = wire.decode_batch(payload)
        except wire.WireError:
            batch = None
        if batch is not None:
            self.valid += 1
        self.put(keys.imu(SUIT, key_segment), payload)
        self.sent += 1


def _valid_batches(n: int) -> list[bytes]:
    """``n`` valid batches of 10 plausible samples (100 Hz, still, gravity up), each its own clock id."""
    rng = np.random.default_rng(7)
    out = []
    for k in range(n):
        t = 1_000_000 + 100_000 * k + 10_000 * np.arange(10, dtype=np.int64)
        gyr = rng.normal(0.0, 0.01, (10, 3))
        acc = np.array([0.0, 0.0, 9.81]) + rng.normal(0.0, 0.05, (10, 3))
        mag = np.array([20.0, 0.0, -40.0]) + rng.normal(0.0, 0.5, (10, 3)) if k % 2 else None
        out.append(wire.encode_batch(int(rng.integers(1, 2**32)), 10 * k, t, gyr, acc, mag))
    return out


def _mutations(captured: list[bytes], n: int, rng: random.Random):
    """``n`` payloads mutated from the valid ``captured`` batches."""
    h = wire.HEADER_SIZE
    for k in range(n):
        base = bytearray(rng.choice(captured))
        kind = k % 8
        if kind == 0:  # bit flips anywhere
            for _ in range(rng.randint(1, 8)):
                i = rng.randrange(len(base))
                base[i] ^= 1 << rng.randrange(8)
            yield bytes(base)
        elif kind == 1:  # truncated or extended
            yield bytes(base[: rng.randrange(len(base))]) if rng.random() < 0.7 else bytes(base) + rng.randbytes(rng.randint(1, 64))
        elif kind == 2:  # one header field changed, CRC left stale
            field = rng.choice([(4, "B"), (5, "B"), (6, "H"), (8, "I"), (12, "Q")])
            struct.pack_into("<" + field[1], base, field[0], rng.getrandbits(8 * struct.calcsize(field[1])))
            yield bytes(base)
        elif kind == 3:  # one header field changed, CRC fixed
            field = rng.choice([(4, "B"), (5, "B"), (6, "H"), (8, "I"), (12, "Q")])
            struct.pack_into("<" + field[1], base, field[0], rng.getrandbits(8 * struct.calcsize(field[1])))
            yield _recrc(bytes(base[:-4]))
        elif kind == 4:  # count that does not match the body, CRC fixed
            count = struct.unpack_from("<H", base, 6)[0]
            struct.pack_into("<H", base, 6, max(0, count + rng.choice([-2, -1, 1, 2, 100])) & 0xFFFF)
            yield _recrc(bytes(base[:-4]))
        elif kind == 5:  # CRC wrong by one bit
            base[-1 - rng.randrange(4)] ^= 1 << rng.randrange(8)
            yield bytes(base)
        elif kind == 6:  # valid CRC, garbage float32 values (finite, huge, NaN, inf), foreign clock
            body = bytearray(base[:-4])
            struct.pack_into("<I", body, 8, rng.getrandbits(32))
            for off in range(h, len(body) - 3, 4):
                if rng.random() < 0.3:
                    struct.pack_into("<f", body, off, rng.choice([math.nan, math.inf, -math.inf, 1e30, -1e30,
                                                                    rng.uniform(-1e6, 1e6), 0.0]))
            yield _recrc(bytes(body))
        else:  # valid CRC, random bytes after the header
            body = bytearray(base[:-4])
            body[h:] = rng.randbytes(len(body) - h)
            yield _recrc(bytes(body))


floats32 = st.floats(width=32, allow_nan=True, allow_infinity=True)


@st.composite
def _drawn_payload(draw):
    kind = draw(st.integers(0, 2))
    if kind == 0:
        return draw(st.binary(max_size=200))
    if kind == 1:  # a header of any values over a body of any bytes, CRC right or wrong
        head = wire.HEADER.pack(draw(st.sampled_from([wire.MAGIC, b"XXXX"])),
                                draw(st.integers(0, 255)), draw(st.integers(0, 255)), draw(st.integers(0, 2**16 - 1)),
                                draw(st.integers(0, 2**32 - 1)), draw(st.integers(0, 2**64 - 1)))
        body = head + draw(st.binary(max_size=300))
        return _recrc(body) if draw(st.booleans()) else body + draw(st.binary(min_size=4, max_size=4))
    n = draw(st.integers(1, 8))
    start = draw(st.integers(0, 2**50))
    steps = draw(st.lists(st.integers(1, 10**6), min_size=n, max_size=n))
    t = np.cumsum([start] + steps[1:]).astype(np.int64)
    arr = lambda: np.array(draw(st.lists(st.lists(floats32, min_size=3, max_size=3), min_size=n, max_size=n)))  # noqa: E731
    gyr, acc = arr(), arr()
    mag = arr() if draw(st.booleans()) else None
    return wire.encode_batch(draw(st.integers(0, 2**32 - 1)), draw(st.integers(0, 2**64 - 1)), t, gyr, acc, mag)


def test_fuzzed_payloads_on_real_keys_crash_nothing_and_never_move_the_held_segment(tmp_path):
    live = LiveServer(tmp_path, "--suits", SUIT)
    frames = live.frames(SUIT)
    try:
        live.node("holder", "--suit", SUIT, "--segments", HELD, "--motion", "still", "--seed", "3")

        def held():
            s = live.status(SUIT)
            return s is not None and any(g.name == HELD and g.sample_rate_hz > 90 for g in s.segments)

        assert wait_until(held, 30.0), "the holder does not stream:\n" + live.log()
        assert frames.wait_for(lambda d: d["segments"][HELD]["status"] != "missing", 10.0) is not None
        captured = _valid_batches(20)
        rss0 = live.rss_mb()
        first = frames.latest()["seq"]
        sender = Sender(live.session)

        @settings(max_examples=N_HYPOTHESIS, deadline=None, database=None,
                  suppress_health_check=list(HealthCheck))
        @given(_drawn_payload())
        def hypothesis_payloads(payload):
            sender.send(payload)

        rng = random.Random(2026)
        mutations = _mutations(captured, N - N_HYPOTHESIS, rng)
        for _ in range(WARM):  # the first mutations create the free segments' state
            sender.send(next(mutations))
        if FULL:  # the segments created by then fill their output history (1 024 frames) first
            settled = frames.latest()["time"] + 12.0
            assert frames.wait_for(lambda d: d["time"] >= settled, 30.0) is not None, live.log()
        sender.rss_warm = rss_mb(live.proc.pid)
        hypothesis_payloads()
        n_hyp = sender.sent - WARM
        for payload in mutations:
            sender.send(payload)
        assert live.proc.poll() is None, "the server died:\n" + live.log()
        # frames after the last payload: 2 s of them, judged by the frames' own times
        after = frames.latest()["time"] + 2.0
        end = frames.wait_for(lambda d: d["time"] >= after, 15.0)
        assert end is not None, live.log()
        window = [(t, d) for t, d in frames.since(0.0) if first <= d["seq"] <= end[1]["seq"]]
        orientations = [seg["orientation"] for _, d in window for seg in d["segments"].values()
                        if seg.get("orientation") is not None]
        finite = all(all(math.isfinite(v) for v in q) for q in orientations)
        q = np.array([d["segments"][HELD]["orientation"] for _, d in window])
        steps = _angle_deg(q[:-1], q[1:])
        fig = frame_figures(window, 100.0)
        status = live.status(SUIT)
        rss1 = live.rss_mb()
        report("fuzz", payloads=sender.sent, hypothesis=n_hyp, decoded_valid=sender.valid, frames=len(window),
               frames_missing=fig["missing"], orientations_checked=len(orientations), all_finite=finite,
               max_step_deg=round(float(steps.max()), 3), jumps=int((steps > JUMP_DEG).sum()),
               rss_before_mb=round(rss0, 1), rss_warm_mb=round(sender.rss_warm, 1), rss_after_mb=round(rss1, 1),
               held_status=next(g.status for g in status.segments if g.name == HELD),
               rejected=dict(status.rejected))
        assert live.proc.poll() is None, "the server died:\n" + live.log()
        assert finite, "a frame carries a non-finite orientation"
        assert (steps > JUMP_DEG).sum() == 0, f"{(steps > JUMP_DEG).sum()} jumps, largest {steps.max():.1f}°"
        assert fig["missing"] == 0, fig
        assert rss1 - rss0 <= RSS_BUDGET_MB, (rss0, rss1)
        if FULL:
            assert rss1 - sender.rss_warm <= GROWTH_BUDGET_MB, (sender.rss_warm, rss1)
    finally:
        frames.close()
        live.close()
