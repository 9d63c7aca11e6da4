"""What a live recording holds, compactly: every raw sample (in raw packs), the full-rate frame
series as fixed-point text (no ``/pose``, no per-sample ``/imu``), orientations at 10 Hz per
segment — within 0.5 GB an hour for one suit, with one sample per message as with ten — and
``load_session`` rebuilds full frames from it, as it reads files recorded before (``/pose``,
``/imu``, one ``/raw`` message per payload)."""

from __future__ import annotations

import numpy as np
import pytest

import skeleton
from server.live.config import RuntimeConfig
from server.live.runtime import Runtime
from server.protocol import wire
from server.schemas import SkeletonFrame
from server.session import layout, load, numbers, rawpack, reader
from server.session.recorder import FLUSH_INTERVAL_S, Recorder
from server.session.writer import SessionWriter
from skeleton.simulate import simulate_suit

T0 = 1_800_000_000.0
SECONDS = 8.0


def record_suit(directory, batch: int, seconds: float = SECONDS, flush_every_s: float | None = None):
    """A simulated 15-segment suit through a real Runtime (ingest, filter, frame tick by hand on
    simulated time) into a real Recorder; returns (file, runtime).  ``flush_every_s``: the
    recorder flushes after every that much simulated time instead of wall-clock time (what its
    own flush interval does to a suit streaming in real time; the simulation runs at its own
    pace)."""
    chunks = simulate_suit(skeleton.load_preset("full_body"), "walk", seconds, rate_hz=100.0, seed=2)
    names = list(chunks)
    n = len(chunks[names[0]].t)
    clock = {"flush_interval_s": 3600.0} if flush_every_s else {}
    with Recorder(directory, min_stream_s=0, idle_timeout_s=600, **clock) as rec:
        rt = Runtime(None, RuntimeConfig(), recorder=rec)
        for k in range(n):
            if (k + 1) % batch == 0:
                for i, name in enumerate(names):
                    c = chunks[name]
                    sl = slice(k + 1 - batch, k + 1)
                    t_us = np.round(c.t[sl] * 1e6).astype(np.int64) + 2_000_000 * (i + 1)
                    p = wire.encode_batch(20 + i, k + 1 - batch, t_us, c.gyr[sl], c.acc[sl], c.mag[sl])
                    assert rt.ingest.handle_payload(f"bodycap/big/imu/{name}", p, T0 + c.t[k] + 0.002)
                rt.process(rt.queue.drain(0))
            rt.tick(T0 + k / 100.0 + 0.003)
            if flush_every_s and (k + 1) % round(flush_every_s * 100) == 0:
                rec.flush()
    (path,) = directory.glob("big_*.mcap")
    return path, rt


@pytest.fixture(scope="module")
def batch5(tmp_path_factory):
    return record_suit(tmp_path_factory.mktemp("b5"), 5)


def _counts(path) -> dict[str, int]:
    out: dict[str, int] = {}
    for topic, _ in reader.iter_messages(path, None, ("/",)):
        out[topic] = out.get(topic, 0) + 1
    return out


def test_a_live_recording_keeps_every_raw_sample_and_frame_without_repeating_channels(batch5):
    path, rt = batch5
    counts = _counts(path)
    assert not [t for t in counts if t.startswith("/imu/") or t == "/pose"]
    data = load.load_session(path)
    assert sum(len(s.t_us) for s in data.segments.values()) == 15 * int(SECONDS * 100)  # every sample
    assert counts["/skeleton"] == counts["/joints"] == len(data.frames) == rt.ticker.frames_recorded
    # /orientation: the first 5-sample batch's, then one once ORIENTATION_EVERY_SAMPLES came
    every_batches = -(-layout.ORIENTATION_EVERY_SAMPLES // 5)
    assert counts["/orientation/pelvis"] == len(range(0, int(SECONDS * 100) // 5, every_batches))


def test_one_sample_messages_keep_every_tenth_orientation(tmp_path):
    path, _ = record_suit(tmp_path, 1, seconds=2.0)
    assert layout.ORIENTATION_EVERY_SAMPLES == 10
    assert _counts(path)["/orientation/pelvis"] == 200 // 10


@pytest.mark.parametrize("batch", [1, 10])
def test_one_suit_records_within_half_a_gigabyte_an_hour(tmp_path, batch):
    """With one sample per message (the simulated node's default) and with ten (a serial node's),
    flushed as often as the recorder does in real time (docs/sessions.md, "File size")."""
    path, _ = record_suit(tmp_path, batch, flush_every_s=FLUSH_INTERVAL_S)
    per_hour = path.stat().st_size / SECONDS * 3600
    print(f"{batch} samples per message: {path.stat().st_size / SECONDS / 1e3:.1f} kB/s, {per_hour / 1e9:.3f} GB/h")
    assert per_hour <= 0.5e9, f"{per_hour / 1e9:.3f} GB/h"
    channels = {c.topic: c.message_encoding for c in _summary(path).channels.values()}
    assert {e for t, e in channels.items() if t.startswith("/raw/")} == {rawpack.ENCODING}
    assert sum(len(s.t_us) for s in load.load_session(path, frames=False).segments.values()) == 15 * int(SECONDS * 100)


def _summary(path):
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return make_reader(f).get_summary()


def test_load_session_rebuilds_full_frames_of_the_recorded_series(batch5):
    path, rt = batch5
    frames = load.load_session(path).frames
    suit = rt.registry.suits["big"]
    assert {len(f["segments"]) for f in frames} == {15}
    last = frames[-1]
    assert set(last["joints"]) == {j.name for j in suit.assembler.kinematics.joints}
    assert all(j["convention"] and len(j["degrees"]) == len(j["names"]) for j in last["joints"].values())
    assert {s["status"] for s in last["segments"].values()} == {"uncalibrated"}
    SkeletonFrame.model_validate(last)
    # orientations to the recorded precision (6 decimals, composed down the chain)
    q = np.array([s["orientation"] for s in last["segments"].values()])
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-5)


def test_files_recorded_before_with_pose_and_imu_still_load(tmp_path):
    """A file in the earlier layout (``/pose`` documents, ``/imu`` per sample) reads as before."""
    w = SessionWriter(tmp_path / "old.mcap", suit="old", session_id="old", start_ns=1, imu=True, raw_window_ns=0,
                      config={"segment_parents": {"pelvis": None, "thigh_l": "pelvis"}})
    payload = wire.encode_batch(1, 0, np.arange(3) * 10_000, np.zeros((3, 3)), np.ones((3, 3)))
    w.write_raw("pelvis", payload, wire.decode_batch(payload), 2_000_000_000)
    for k in range(3):
        frame = SkeletonFrame(suit="old", seq=k, time=2.0 + k / 100, segments={
            "pelvis": {"orientation": [1, 0, 0, 0], "position": [0, 0, 1], "status": "ok"},
            "thigh_l": {"orientation": [1, 0, 0, 0], "position": [0.1, 0, 0.9], "status": "stale"}})
        w.write_frame(frame, frame.model_dump_json().encode())
    w.close()
    counts = _counts(tmp_path / "old.mcap")
    assert counts["/pose"] == 3 and counts["/imu/pelvis"] == 3
    (raw,) = [c for c in _summary(tmp_path / "old.mcap").channels.values() if c.topic == "/raw/pelvis"]
    assert raw.message_encoding == layout.RAW_ENCODING  # one message per payload, as before format 3
    data = load.load_session(tmp_path / "old.mcap")
    assert [f["seq"] for f in data.frames] == [0, 1, 2]
    assert data.frames[1]["segments"]["thigh_l"]["status"] == "stale"
    assert len(data.segments["pelvis"].t_us) == 3


def test_short_fields_are_the_digits_of_percent_f():
    rng = np.random.default_rng(5)
    for decimals, int_digits in ((6, 1), (3, 3), (0, 2), (9, 1)):
        top = 10.0 ** int_digits
        x = np.concatenate([rng.uniform(-top, top, 20_000), rng.normal(0, 10.0 ** -decimals, 2_000),
                            (np.arange(1, 500) + 0.5) / 10.0 ** decimals, [0.0, np.nextafter(top, 0) * 0.9999]])
        x = x[np.abs(np.round(x, decimals)) < top]
        width = 2 + int_digits + decimals
        got = [bytes(r).decode() for r in numbers.short_fields(x, decimals, int_digits)]
        assert got == ["%*.*f" % (width, decimals, v + 0.0) for v in x.tolist()], (decimals, int_digits)
    assert numbers.short_fields([10.0], 6, 1) is None and numbers.short_fields([999.9996], 3, 3) is None
    assert [bytes(r).decode() for r in numbers.short_fields([np.nan, -1.5], 3, 3)] == ["    null", "  -1.500"]
    assert len(numbers.compact_fields([12.5], 6, 1)[0]) == numbers.FLOAT_WIDTH  # out of range: exact digits
