"""Wire format: golden vectors, every rejection reason, non-finite handling and stream checks."""

from __future__ import annotations

import json
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest

from server.protocol.wire import (
    HEADER_SIZE,
    MAX_PAYLOAD,
    MAX_SAMPLES,
    REASONS,
    StreamChecker,
    WireError,
    decode_batch,
    encode_batch,
)

VECTORS = Path(__file__).resolve().parent / "vectors"
VECTOR_NAMES = sorted(p.stem for p in VECTORS.glob("*.json"))


def load_vector(name: str) -> dict:
    doc = json.loads((VECTORS / f"{name}.json").read_text())
    for key in ("gyr", "acc", "mag"):
        if doc[key] is not None:
            doc[key] = np.array([[float(v) for v in row] for row in doc[key]])
    return doc


def encode_vector(doc: dict) -> bytes:
    return encode_batch(doc["clock_id"], doc["seq"], doc["t_us"], doc["gyr"], doc["acc"], doc["mag"])


def recrc(payload: bytes) -> bytes:
    """Replace the CRC trailer so a deliberately altered payload passes the CRC check."""
    body = payload[:-4]
    return body + struct.pack("<I", zlib.crc32(body))


def make(n=4, mag=True, t0=0, dt=10_000, seq=0, clock_id=9):
    t = t0 + dt * np.arange(n)
    gyr = np.tile([0.1, 0.2, 0.3], (n, 1))
    acc = np.tile([0.0, 0.0, 9.81], (n, 1))
    m = np.tile([20.0, 0.0, -40.0], (n, 1)) if mag else None
    return clock_id, seq, t, gyr, acc, m


def reason_of(payload) -> str:
    with pytest.raises(WireError) as info:
        decode_batch(payload)
    assert info.value.reason in REASONS
    return info.value.reason


# --- golden vectors -------------------------------------------------------------------------


def test_vector_set_covers_one_many_max_with_and_without_mag():
    docs = [load_vector(n) for n in VECTOR_NAMES]
    counts = {len(d["t_us"]) for d in docs}
    assert {1, MAX_SAMPLES} <= counts and any(1 < c < MAX_SAMPLES for c in counts)
    assert any(d["mag"] is None for d in docs) and any(d["mag"] is not None for d in docs)


@pytest.mark.parametrize("name", VECTOR_NAMES)
def test_json_hex_is_the_bin_file(name):
    doc = json.loads((VECTORS / f"{name}.json").read_text())
    data = (VECTORS / f"{name}.bin").read_bytes()
    assert bytes.fromhex(doc["hex"]) == data and doc["size"] == len(data)


@pytest.mark.parametrize("name", VECTOR_NAMES)
def test_python_encoder_reproduces_golden_vector_byte_for_byte(name):
    assert encode_vector(load_vector(name)) == (VECTORS / f"{name}.bin").read_bytes()


@pytest.mark.parametrize("name", VECTOR_NAMES)
def test_golden_vector_decodes_back_to_its_inputs(name):
    doc = load_vector(name)
    batch = decode_batch((VECTORS / f"{name}.bin").read_bytes())
    assert (batch.clock_id, batch.seq, batch.count, batch.dropped) == (doc["clock_id"], doc["seq"], len(doc["t_us"]), 0)
    assert batch.t_us.dtype == np.int64 and batch.t_us.tolist() == doc["t_us"]
    np.testing.assert_array_equal(batch.gyr, doc["gyr"])
    np.testing.assert_array_equal(batch.acc, doc["acc"])
    if doc["mag"] is None:
        assert batch.mag is None
    else:
        np.testing.assert_array_equal(batch.mag, doc["mag"])  # NaN rows compare equal here
    assert batch.gyr.dtype == np.float64 and batch.gyr.shape == (len(doc["t_us"]), 3)


def test_negative_zero_survives_the_round_trip():
    batch = decode_batch((VECTORS / "edge_values_mag.bin").read_bytes())
    assert np.signbit(batch.gyr[0, 0]) and not np.signbit(batch.gyr[0, 1])


def test_batch_encode_round_trips_to_the_same_bytes():
    payload = (VECTORS / "walk_100_mag.bin").read_bytes()
    assert decode_batch(payload).encode() == payload


def test_decode_accepts_bytearray_and_memoryview():
    payload = (VECTORS / "one_sample_mag.bin").read_bytes()
    assert decode_batch(bytearray(payload)).seq == decode_batch(memoryview(payload)).seq == 0


# --- rejections -----------------------------------------------------------------------------


def test_every_truncation_of_a_valid_payload_is_rejected():
    payload = encode_batch(*make(3))
    for cut in range(len(payload)):
        assert reason_of(payload[:cut]) == "truncated"


def test_wrong_magic_is_rejected():
    payload = encode_batch(*make())
    assert reason_of(recrc(b"XCAP" + payload[4:])) == "bad_magic"


def test_unknown_version_is_rejected():
    payload = bytearray(encode_batch(*make()))
    payload[4] = 2
    assert reason_of(recrc(bytes(payload))) == "bad_version"


def test_reserved_flag_bit_is_rejected():
    payload = bytearray(encode_batch(*make()))
    payload[5] |= 0x80
    assert reason_of(recrc(bytes(payload))) == "bad_flags"


def test_zero_count_is_rejected():
    header = struct.pack("<4sBBHIQ", b"BCAP", 1, 0, 0, 1, 0)
    assert reason_of(header + struct.pack("<I", zlib.crc32(header))) == "bad_count"


def test_count_above_maximum_is_too_large():
    header = struct.pack("<4sBBHIQ", b"BCAP", 1, 1, MAX_SAMPLES + 1, 1, 0)
    body = header + bytes(44 * (MAX_SAMPLES + 1))
    assert reason_of(body + struct.pack("<I", zlib.crc32(body))) == "too_large"


def test_count_larger_than_the_bytes_present_is_truncated():
    payload = bytearray(encode_batch(*make(4)))
    struct.pack_into("<H", payload, 6, 5)
    assert reason_of(recrc(bytes(payload))) == "truncated"


def test_count_smaller_than_the_bytes_present_is_bad_count():
    payload = bytearray(encode_batch(*make(4)))
    struct.pack_into("<H", payload, 6, 3)
    assert reason_of(recrc(bytes(payload))) == "bad_count"


def test_trailing_bytes_are_bad_count():
    assert reason_of(encode_batch(*make(2)) + b"\0") == "bad_count"


def test_mag_flag_cleared_on_a_mag_payload_is_rejected():
    payload = bytearray(encode_batch(*make(4, mag=True)))
    payload[5] = 0
    assert reason_of(recrc(bytes(payload))) == "bad_count"


def test_a_flipped_bit_anywhere_after_the_header_checks_is_bad_crc():
    payload = encode_batch(*make(2))
    for i in range(8, len(payload)):  # count/magic/version/flags bytes give their own reasons
        flipped = bytearray(payload)
        flipped[i] ^= 0x10
        assert reason_of(bytes(flipped)) == "bad_crc", i


@pytest.mark.parametrize("t", [[0, 10, 10], [0, 10, 5], [5, 4]])
def test_timestamps_not_strictly_increasing_within_a_batch_are_rejected(t):
    n = len(t)
    assert reason_of(encode_batch(1, 0, t, np.zeros((n, 3)), np.ones((n, 3)))) == "time_backwards"


def test_non_bytes_payloads_are_bad_type():
    for payload in (None, "BCAP", 42, 3.5, object()):
        assert reason_of(payload) == "bad_type"


def test_a_megabyte_of_random_bytes_is_rejected():
    rng = np.random.default_rng(1)
    assert reason_of(rng.integers(0, 256, 1 << 20, dtype=np.uint8).tobytes()) in REASONS
    # longer than the largest batch: refused on its size before its header is read
    assert reason_of(b"BCAP\x01\x01\x00\x04" + bytes(1 << 20)) == "too_large"
    largest = MAX_PAYLOAD
    assert reason_of(b"BCAP\x01\x01\x00\x04" + bytes(largest - 8)) != "too_large"  # at the limit: read
    assert reason_of(b"BCAP\x01\x01\x00\x04" + bytes(largest - 7)) == "too_large"


# --- non-finite values ----------------------------------------------------------------------


@pytest.mark.parametrize("field,value", [("gyr", np.nan), ("acc", np.inf), ("gyr", -np.inf), ("acc", 1e39)])
def test_a_non_finite_gyr_or_acc_drops_only_that_sample(field, value):
    clock_id, seq, t, gyr, acc, mag = make(5)
    {"gyr": gyr, "acc": acc}[field][2, 1] = value
    batch = decode_batch(encode_batch(clock_id, seq, t, gyr, acc, mag))
    assert (batch.count, batch.dropped, len(batch)) == (5, 1, 4)
    assert batch.t_us.tolist() == [t[0], t[1], t[3], t[4]]
    assert np.isfinite(batch.gyr).all() and np.isfinite(batch.acc).all()
    assert batch.mag.shape == (4, 3) and batch.next_seq == 5
    assert batch.kept.tolist() == [0, 1, 3, 4]


def test_nothing_dropped_means_kept_is_none():
    assert decode_batch(encode_batch(*make(3))).kept is None


def test_sample_dtypes_name_every_field_of_the_layout():
    from server.protocol.wire import DTYPE_MAG, DTYPE_NO_MAG

    assert (DTYPE_MAG.itemsize, DTYPE_NO_MAG.itemsize) == (44, 32) and "mag" not in DTYPE_NO_MAG.names
    payload = encode_batch(*make(2))
    samples = np.frombuffer(payload, dtype=DTYPE_MAG, count=2, offset=HEADER_SIZE)
    np.testing.assert_array_equal(samples["acc"], np.float32([[0, 0, 9.81]] * 2))
    np.testing.assert_array_equal(samples["mag"], samples["values"][:, 6:9])


def test_a_batch_with_no_finite_sample_is_rejected():
    clock_id, seq, t, gyr, acc, mag = make(3)
    gyr[:, 0] = np.nan
    assert reason_of(encode_batch(clock_id, seq, t, gyr, acc, mag)) == "non_finite"


def test_an_invalid_mag_row_is_blanked_and_counted_but_the_sample_kept():
    clock_id, seq, t, gyr, acc, mag = make(4)
    mag[1, 2] = np.nan  # partial NaN: corrupt
    mag[2, 0] = np.inf
    mag[3, :] = np.nan  # all-NaN: a legitimate "no reading"
    batch = decode_batch(encode_batch(clock_id, seq, t, gyr, acc, mag))
    assert (len(batch), batch.dropped, batch.mag_blanked) == (4, 0, 2)
    assert np.isnan(batch.mag[1:]).all() and np.isfinite(batch.mag[0]).all()


# --- encoder refusals -----------------------------------------------------------------------


@pytest.mark.parametrize(
    "args",
    [
        (1, 0, [], np.zeros((0, 3)), np.zeros((0, 3))),
        (1, 0, np.arange(MAX_SAMPLES + 1), np.zeros((MAX_SAMPLES + 1, 3)), np.zeros((MAX_SAMPLES + 1, 3))),
        (1, 0, [0, 1], np.zeros((2, 3)), np.zeros((3, 3))),
        (1, 0, [0, 1], np.zeros((2, 4)), np.zeros((2, 3))),
        (1, 0, [0, 1], np.zeros((2, 3)), np.zeros((2, 3)), np.zeros((1, 3))),
        (2**32, 0, [0], np.zeros((1, 3)), np.zeros((1, 3))),
        (-1, 0, [0], np.zeros((1, 3)), np.zeros((1, 3))),
        (1, 2**64, [0], np.zeros((1, 3)), np.zeros((1, 3))),
        (1, 0, [2**63], np.zeros((1, 3)), np.zeros((1, 3))),
        (1, 0, [-(2**63) - 1], np.zeros((1, 3)), np.zeros((1, 3))),
        (1, 0, [0.5], np.zeros((1, 3)), np.zeros((1, 3))),
        (1, 0, ["7"], np.zeros((1, 3)), np.zeros((1, 3))),
        (1, 0, [[0]], np.zeros((1, 3)), np.zeros((1, 3))),
    ],
)
def test_encoder_refuses_what_the_format_cannot_carry(args):
    with pytest.raises(ValueError):
        encode_batch(*args)


def test_mag_absent_batch_is_smaller_and_decodes_with_mag_none():
    with_mag, without = encode_batch(*make(10, mag=True)), encode_batch(*make(10, mag=False))
    assert len(with_mag) - HEADER_SIZE - 4 == 440 and len(without) - HEADER_SIZE - 4 == 320
    assert decode_batch(without).mag is None


# --- stream checks --------------------------------------------------------------------------


def batch(seq, t0, n=4, clock_id=9, dt=10_000):
    return decode_batch(encode_batch(*make(n, t0=t0, seq=seq, clock_id=clock_id, dt=dt)))


def test_contiguous_batches_have_no_problems():
    checker = StreamChecker()
    assert [checker.check(batch(4 * i, 40_000 * i)) for i in range(5)] == [[]] * 5


def test_a_forward_sequence_gap_is_counted_and_the_batch_kept():
    checker = StreamChecker()
    checker.check(batch(0, 0))
    problems = checker.check(batch(10, 100_000))
    assert problems == ["seq_gap"] and not StreamChecker.should_drop(problems)
    assert checker.gap_samples == 6 and checker.next_seq == 14


def test_a_repeated_batch_is_dropped_and_leaves_the_state_alone():
    checker = StreamChecker()
    first, second = batch(0, 0), batch(4, 40_000)
    checker.check(first)
    checker.check(second)
    assert checker.check(second) == ["seq_repeat"]
    assert checker.check(first) == ["seq_repeat"]
    assert checker.check(batch(8, 80_000)) == []
    assert checker.counts == {"seq_repeat": 2}


def test_time_going_backwards_across_batches_is_dropped():
    checker = StreamChecker()
    checker.check(batch(0, 100_000))
    problems = checker.check(batch(4, 120_000))  # seq fine, but starts before the last sample
    assert problems == ["time_backwards"] and StreamChecker.should_drop(problems)
    assert checker.check(batch(4, 130_000 + 10_000)) == []


def test_an_equal_timestamp_across_batches_counts_as_backwards():
    checker = StreamChecker()
    checker.check(batch(0, 0))
    assert checker.check(batch(4, 30_000)) == ["time_backwards"]


def test_a_new_clock_id_restarts_the_stream():
    checker = StreamChecker()
    checker.check(batch(500, 9_000_000))
    assert checker.check(batch(0, 0, clock_id=10)) == ["clock_change"]
    assert checker.check(batch(4, 40_000, clock_id=10)) == []


def test_sequence_numbers_wrap_modulo_2_to_the_64():
    checker = StreamChecker()
    checker.check(batch(2**64 - 2, 0))
    assert checker.check(batch(2, 40_000)) == []


def test_dropped_samples_are_reported_as_non_finite_and_the_batch_kept():
    clock_id, seq, t, gyr, acc, mag = make(4)
    gyr[0, 0] = np.nan
    checker = StreamChecker()
    assert checker.check(decode_batch(encode_batch(clock_id, seq, t, gyr, acc, mag))) == ["non_finite"]
    assert checker.check(batch(4, 40_000)) == []  # the wire count, not the kept count, sets next_seq


def test_a_node_restarted_without_new_clock_id_is_adopted_after_ten_dropped_batches():
    checker = StreamChecker(resync_after=10)
    checker.check(batch(1000, 50_000_000))
    results = [checker.check(batch(4 * i, 40_000 * i)) for i in range(11)]
    assert results[:9] == [["seq_repeat"]] * 9 and results[9] == ["resync"] and results[10] == []


def test_isolated_duplicates_never_trigger_a_resync():
    checker = StreamChecker(resync_after=3)
    old = batch(0, 0)
    checker.check(old)
    for i in range(1, 20):
        checker.check(batch(4 * i, 40_000 * i))
        assert checker.check(old) == ["seq_repeat"]
