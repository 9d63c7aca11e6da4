"""``wire.decode_batches`` (many payloads at once) against ``wire.decode_batch`` one by one, and
``load.load_session`` segments against a per-batch reference assembly."""

from __future__ import annotations

import numpy as np

from server.session import load, reader, writer
from server.protocol import wire
from tests.sessions.helpers import simulated_session


def _payloads():
    rng = np.random.default_rng(6)
    out, seq, t = [], 0, 1_000_000
    for i in range(60):
        n = (10, 10, 10, 7, 1)[i % 5]
        mag = None if i % 4 == 3 else rng.normal(size=(n, 3))
        gyr, acc = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
        if i == 11:
            gyr[2, 1] = np.nan          # one non-finite sample: dropped, others kept
        if i == 12:
            acc[:, 0] = np.inf          # every sample non-finite: the batch is an error
        if i == 13 and mag is not None:
            mag[4] = [np.inf, 0.0, 1.0]  # an invalid mag row: blanked
        times = t + 10_000 * np.arange(n)
        if i == 16:
            times[3] = times[2]         # time backwards
        p = wire.encode_batch(3, seq, times, gyr, acc, mag)
        if i == 20:
            p = p[:-1] + bytes([p[-1] ^ 0xFF])  # bad CRC
        if i == 21:
            p = p[:30]                  # truncated
        if i == 22:
            p = b"XCAP" + p[4:]         # bad magic
        if i == 23:
            p = b""                     # empty
        out.append(p)
        seq += n
        t += 10_000 * n
    out.append(bytearray(out[0]))       # not bytes: the per-payload path, same result
    return out


def test_decode_batches_equals_decode_batch_one_by_one_bad_payloads_counted_and_dropped_the_same():
    payloads = _payloads()
    dec = wire.decode_batches(payloads)
    ref_t, ref_seq, ref_g, ref_a, ref_m, ref_b, ref_err = [], [], [], [], [], [], []
    for i, p in enumerate(payloads):
        try:
            b = wire.decode_batch(p)
        except wire.WireError as err:
            ref_err.append((i, err.reason, str(err)))
            continue
        n = len(b.t_us)
        ref_t.append(b.t_us)
        ref_seq.append(writer.sample_seqs(b, bytes(p)))
        ref_g.append(b.gyr)
        ref_a.append(b.acc)
        ref_m.append(np.full((n, 3), np.nan) if b.mag is None else b.mag)
        ref_b.append(np.full(n, i))
    assert [(i, e.reason, str(e)) for i, e in dec.errors] == ref_err
    assert {r for _, r, _ in ref_err} == {"bad_crc", "truncated", "bad_magic", "time_backwards", "non_finite"}
    assert dec.good.tolist() == [i not in {j for j, *_ in ref_err} for i in range(len(payloads))]
    for got, ref in ((dec.t_us, ref_t), (dec.sample_seq, ref_seq), (dec.gyr, ref_g), (dec.acc, ref_a),
                     (dec.mag, ref_m), (dec.batch, ref_b)):
        ref = np.concatenate(ref)
        assert got.dtype == ref.dtype and np.array_equal(got, ref, equal_nan=True)
    assert len(dec.t_us) == sum(dec.counts) and np.isnan(dec.mag[dec.batch == 13]).all(axis=1).sum() == 1
    assert np.isnan(dec.mag[dec.batch == 3]).all()  # a batch without magnetometer


def test_decode_batches_of_nothing_is_empty():
    dec = wire.decode_batches([])
    assert len(dec.t_us) == 0 and dec.gyr.shape == (0, 3) and dec.errors == []


def test_load_session_segments_equal_the_batches_decoded_one_by_one(tmp_path):
    path = simulated_session(tmp_path, suit="arm", preset="arm", duration_s=2.0)
    data = load.load_session(path, frames=False, orientations=False)
    per_seg: dict[str, list] = {}
    for topic, msg in reader.iter_messages(path, prefixes=("/raw/",)):
        per_seg.setdefault(topic[5:], []).append((msg.log_time, wire.decode_batch(msg.data), msg.data))
    assert set(per_seg) == set(data.segments)
    for seg, batches in per_seg.items():
        s = data.segments[seg]
        t = np.concatenate([b.t_us for _, b, _ in batches])
        ts = np.concatenate([(r - (int(b.t_us[-1]) - b.t_us) * 1000) / 1e9 for r, b, _ in batches])
        seq = np.concatenate([writer.sample_seqs(b, p) for _, b, p in batches])
        gyr = np.concatenate([b.gyr for _, b, _ in batches])
        assert np.array_equal(s.t_us, t) and np.array_equal(s.time_s, ts) and np.array_equal(s.seq, seq)
        assert np.array_equal(s.gyr, gyr) and (s.batches, s.bad_batches) == (len(batches), 0)


def test_decode_batches_equals_decode_batch_on_randomly_damaged_payloads():
    rng = np.random.default_rng(61)
    good = _payloads()[:10]
    payloads: list = [None, 7, "text"]  # not bytes-like: bad_type, as decode_batch says
    for _ in range(300):
        p = bytearray(good[int(rng.integers(len(good)))])
        for _ in range(int(rng.integers(0, 3))):
            p[int(rng.integers(len(p)))] ^= 1 << int(rng.integers(8))
        if rng.random() < 0.1:
            p = p[: int(rng.integers(len(p)))]
        payloads.append(bytes(p))
    dec = wire.decode_batches(payloads)
    ref = []
    for i, p in enumerate(payloads):
        try:
            ref.append((i, len(wire.decode_batch(p).t_us), None))
        except wire.WireError as err:
            ref.append((i, 0, err.reason))
    errors = dict((i, e.reason) for i, e in dec.errors)
    assert [(i, int(dec.counts[i]), errors.get(i)) for i in range(len(payloads))] == ref
    assert any(r for *_, r in ref) and not all(r for *_, r in ref)
