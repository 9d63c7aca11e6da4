"""Short link dropouts keep a segment's filter; a node restart or a long silence resets it.

A real :class:`server.live.runtime.Runtime` is fed through its ingest (wire payloads, as zenoh
would hand them over) with a simulated suit standing still; the same stream with a 0.8 s
dropout is compared with the stream without one.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

import skeleton
from estimators import quaternion as qt
from server.live.config import BRIDGE_GAP_S, RuntimeConfig
from server.live.runtime import Runtime
from server.protocol import wire
from skeleton.simulate import simulate_suit

SEGMENT = "forearm_r"
GAP = (6.0, 6.8)  # s of the recording without samples


@pytest.fixture(scope="module")
def chunk():
    return simulate_suit(skeleton.load_preset("arm"), "still", 10.0, seed=3)[SEGMENT]


T0 = time.time()


def _feed(chunk, keep, clock=1, rt=None, late_s=0.0):
    """Each kept sample as its own payload through the ingest (received ``late_s`` after its
    time), fused at once; per sample the segment's output and bias after it."""
    rt = rt or Runtime(None, RuntimeConfig(preset="arm"))
    t_us = np.round(chunk.t * 1e6).astype(np.int64) + 5_000_000
    t0 = T0 + late_s
    out = {}
    for k in np.flatnonzero(keep):
        payload = wire.encode_batch(clock, int(k), t_us[k:k + 1], chunk.gyr[k:k + 1], chunk.acc[k:k + 1],
                                    chunk.mag[k:k + 1])
        assert rt.ingest.handle_payload(f"bodycap/s1/imu/{SEGMENT}", payload, t0 + chunk.t[k])
        rt.process(rt.queue.drain(0.0))
        seg = rt.registry.require("s1").segments[SEGMENT]
        out[int(k)] = (seg.history.latest.copy(), rt.bank.bias[seg.index].copy())
    return rt, out


def _heading_deg(qa, qb):
    """The rotation about earth z between two sensor-to-earth orientations, degrees."""
    d = qt.multiply(qa, qt.conjugate(qb))
    return abs((np.degrees(2.0 * np.arctan2(d[3], d[0])) + 180.0) % 360.0 - 180.0)


def test_a_dropout_of_0_8_s_keeps_heading_within_a_degree_and_the_gyro_bias(chunk):
    everything = np.ones(len(chunk.t), dtype=bool)
    dropout = ~((chunk.t >= GAP[0]) & (chunk.t < GAP[1]))
    _, ref = _feed(chunk, everything)
    rt, got = _feed(chunk, dropout)
    seg = rt.registry.require("s1").segments[SEGMENT]
    assert rt.worker.filter_resets == 0 and rt.worker.gaps_bridged == 1
    before = int(np.flatnonzero(chunk.t < GAP[0])[-1])
    after = [k for k in got if chunk.t[k] >= GAP[1]]
    assert after[0] == before + 81
    worst = max(_heading_deg(got[k][0], ref[k][0]) for k in after)
    assert worst < 1.0
    # across the gap the output moves no more than the reference does
    assert _heading_deg(got[after[0]][0], got[before][0]) < 1.0
    # the bias estimate survives (a reset would start it from zero)
    assert np.linalg.norm(got[before][1]) > 1e-3
    np.testing.assert_allclose(got[after[0]][1], got[before][1], atol=1e-5)
    assert rt.bank.initialized[seg.index] and seg.samples == int(dropout.sum())


def test_a_clock_id_change_or_a_silence_beyond_the_bridgeable_limit_still_resets(chunk):
    first = chunk.t < 3.0
    rt, got = _feed(chunk, first)
    seg = rt.registry.require("s1").segments[SEGMENT]
    aligner = seg.aligner
    assert np.linalg.norm(rt.bank.bias[seg.index]) > 1e-3
    # the node restarts (another clock id; the old stream silent for longer than the stale
    # time, so the new one takes the segment over): filter and clock estimate start over
    nxt = (chunk.t >= 3.0) & (chunk.t < 3.01)
    late = rt.config.stale_after_s + 0.5
    _feed(chunk, nxt, clock=2, rt=rt, late_s=late)
    assert rt.worker.filter_resets == 1 and seg.aligner is not aligner
    np.testing.assert_array_equal(rt.bank.bias[seg.index], 0.0)  # initialised again from one sample
    # a silence longer than BRIDGE_GAP_S (same clock id) resets too
    more = (chunk.t >= 3.01) & (chunk.t < 5.0)
    _feed(chunk, more, clock=2, rt=rt, late_s=late)
    assert np.linalg.norm(rt.bank.bias[seg.index]) > 0.0
    after = (chunk.t >= 5.0 + BRIDGE_GAP_S + 0.5) & (chunk.t < 5.0 + BRIDGE_GAP_S + 0.51)
    _feed(chunk, after, clock=2, rt=rt, late_s=late)
    assert rt.worker.filter_resets == 2 and rt.worker.gaps_bridged == 0
    np.testing.assert_array_equal(rt.bank.bias[seg.index], 0.0)
