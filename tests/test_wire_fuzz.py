"""Fuzz the wire codec: whatever the bytes, decode gives a valid Batch or a WireError — nothing else.

A Batch that comes out is always usable: finite gyroscope/accelerometer, strictly increasing
timestamps, consistent shapes.  The stream checker never raises and never lets time run
backwards within one clock.
"""

from __future__ import annotations

import struct
import zlib

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from server.protocol.wire import MAX_SAMPLES, REASONS, Batch, StreamChecker, WireError, decode_batch, encode_batch

FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])

floats32 = st.floats(width=32, allow_nan=True, allow_infinity=True)


@st.composite
def batch_inputs(draw, max_n=12):
    n = draw(st.integers(1, max_n))
    has_mag = draw(st.booleans())
    start = draw(st.integers(-(2**62), 2**62))
    steps = draw(st.lists(st.integers(1, 10**6), min_size=n, max_size=n))
    t = np.cumsum([start] + steps[1:]).astype(np.int64)
    arr = lambda: np.array(draw(st.lists(st.lists(floats32, min_size=3, max_size=3), min_size=n, max_size=n)))  # noqa: E731
    gyr, acc = arr(), arr()
    mag = arr() if has_mag else None
    return draw(st.integers(0, 2**32 - 1)), draw(st.integers(0, 2**64 - 1)), t, gyr, acc, mag


def assert_decodes_or_rejects(payload) -> Batch | None:
    try:
        batch = decode_batch(payload)
    except WireError as err:
        assert err.reason in REASONS
        return None
    n = len(batch)
    assert 1 <= n <= batch.count <= MAX_SAMPLES and batch.count - n == batch.dropped
    assert (batch.kept is None) == (batch.dropped == 0)
    if batch.kept is not None:
        assert len(batch.kept) == n and np.all(np.diff(batch.kept) > 0) and batch.kept[-1] < batch.count
    assert batch.t_us.shape == (n,) and batch.t_us.dtype == np.int64
    assert np.all(batch.t_us[1:] > batch.t_us[:-1])  # compared, not subtracted: int64 extremes
    assert batch.gyr.shape == batch.acc.shape == (n, 3)
    assert np.isfinite(batch.gyr).all() and np.isfinite(batch.acc).all()
    if batch.mag is not None:
        assert batch.mag.shape == (n, 3)
        assert np.all(np.isfinite(batch.mag).all(axis=1) | np.isnan(batch.mag).all(axis=1))
    return batch


def recrc(payload: bytes) -> bytes:
    body = payload[:-4]
    return body + struct.pack("<I", zlib.crc32(body))


@FUZZ
@given(st.binary(max_size=4096))
def test_random_bytes_never_raise_anything_but_wire_error(data):
    assert_decodes_or_rejects(data)


@FUZZ
@given(st.binary(max_size=600))
def test_random_bytes_behind_a_valid_header_never_raise_anything_but_wire_error(data):
    flags, count = data[:1] or b"\x01", data[1:3] or b"\x02\x00"
    assert_decodes_or_rejects(recrc(b"BCAP\x01" + flags[:1] + count.ljust(2, b"\0") + data[3:] + b"\0\0\0\0"))


@FUZZ
@given(batch_inputs(), st.data())
def test_mutated_valid_payloads_are_decoded_sanely_or_rejected(inputs, data):
    payload = bytearray(encode_batch(*inputs))
    for _ in range(data.draw(st.integers(1, 6))):
        kind = data.draw(st.sampled_from(["flip", "set", "insert", "delete", "truncate"]))
        i = data.draw(st.integers(0, max(len(payload) - 1, 0)))
        if kind == "flip" and payload:
            payload[i] ^= 1 << data.draw(st.integers(0, 7))
        elif kind == "set" and payload:
            payload[i] = data.draw(st.integers(0, 255))
        elif kind == "insert":
            payload[i:i] = data.draw(st.binary(min_size=1, max_size=8))
        elif kind == "delete":
            del payload[i : i + data.draw(st.integers(1, 8))]
        else:
            del payload[i:]
    assert_decodes_or_rejects(bytes(payload))
    if len(payload) >= 4 and data.draw(st.booleans()):  # past the CRC: the deeper checks
        assert_decodes_or_rejects(recrc(bytes(payload)))


@FUZZ
@given(batch_inputs(), st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 255)), min_size=1, max_size=8))
def test_sample_bytes_overwritten_behind_a_valid_crc_are_decoded_sanely_or_rejected(inputs, writes):
    payload = bytearray(encode_batch(*inputs))
    body = len(payload) - 24  # the sample area: after the 20-byte header, before the CRC
    for offset, value in writes:
        payload[20 + offset % body] = value
    assert_decodes_or_rejects(recrc(bytes(payload)))


@FUZZ
@given(batch_inputs())
def test_any_encodable_batch_round_trips_its_finite_samples(inputs):
    clock_id, seq, t, gyr, acc, mag = inputs
    batch = assert_decodes_or_rejects(encode_batch(*inputs))
    good = np.isfinite(gyr).all(axis=1) & np.isfinite(acc).all(axis=1)
    if batch is None:
        assert not good.any()
        return
    assert (batch.clock_id, batch.seq, batch.dropped) == (clock_id, seq, int((~good).sum()))
    np.testing.assert_array_equal(batch.t_us, t[good])
    np.testing.assert_array_equal(batch.gyr, gyr[good].astype(np.float32))
    np.testing.assert_array_equal(batch.acc, acc[good].astype(np.float32))


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 2), st.integers(0, 60), st.integers(0, 400), st.integers(1, 5)), max_size=40))
def test_stream_checker_never_raises_and_accepted_time_only_moves_forward(steps):
    checker = StreamChecker(resync_after=4)
    last: dict[int, int] = {}
    for clock_id, seq, t0, n in steps:
        batch = decode_batch(encode_batch(clock_id, seq, 1000 * t0 + np.arange(n), np.zeros((n, 3)), np.ones((n, 3))))
        problems = checker.check(batch)
        assert set(problems) <= {"seq_repeat", "time_backwards", "seq_gap", "clock_change", "resync", "non_finite"}
        if StreamChecker.should_drop(problems):
            continue
        if clock_id in last and "clock_change" not in problems and "resync" not in problems:
            assert batch.t_us[0] > last[clock_id]
        last = {clock_id: int(batch.t_us[-1])}


def test_a_megabyte_of_random_bytes_from_many_seeds_is_rejected():
    for seed in range(5):
        data = np.random.default_rng(seed).integers(0, 256, 1 << 20, dtype=np.uint8).tobytes()
        assert assert_decodes_or_rejects(data) is None
        assert assert_decodes_or_rejects(b"BCAP\x01\x01" + data) is None
