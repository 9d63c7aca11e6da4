"""Batch encoding (offline writers): fixed-point numbers, the per-frame documents, indexed blocks, one read.

The block writers (``SessionWriter.write_orientation_series`` / ``write_frame_series``, used by
``bodycap reprocess``) must produce the documents of the per-frame path the live recorder uses,
with the offline layout's differences only (docs/sessions.md, "Files written offline"): numbers
as fixed-point text within its stated error, no ``/pose`` (``/skeleton`` and ``/joints`` hold
its content, ``/status`` the statuses), conventions in the ``/joints`` channel metadata — and
``load.load_session`` must give the same frames from both, in files the ``mcap`` package
reads fully.
"""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
from mcap.reader import make_reader

from server.offline import reprocess
from server.session import load, numbers, writer
from server.session import reader as session_reader
from server.session.mcap_writer import LeanWriter, message_block
from tests.sessions.helpers import messages, simulated_session


def _rows(fields: np.ndarray) -> list[str]:
    return [bytes(r).decode() for r in fields]


def test_float_fields_parse_back_to_the_very_same_float64():
    rng = np.random.default_rng(7)
    bits = rng.integers(0, 2**63, 200_000, dtype=np.uint64) | (rng.integers(0, 2, 200_000, dtype=np.uint64) << np.uint64(63))
    x = bits.view(np.float64)
    x = np.concatenate([x[np.isfinite(x)], rng.normal(0, 1, 50_000), rng.uniform(-1, 1, 50_000),
                        [0.0, -0.0, 1.0, -1.0, 0.1, 1e16, 1e17, 9.999999999999999e16, 5e-324,
                         2.2250738585072014e-308, 1.7976931348623157e308, 0.30000000000000004]])
    text = _rows(numbers.float_fields(x))
    assert all(len(t) == numbers.FLOAT_WIDTH for t in text)
    back = np.array(json.loads("[" + ",".join(text) + "]"), dtype=np.float64)
    assert np.array_equal(back.view(np.uint64), x.view(np.uint64))  # -0.0 stays -0.0 too
    assert _rows(numbers.float_fields([np.nan, np.inf, -np.inf])) == ["null".rjust(numbers.FLOAT_WIDTH)] * 3


def test_fixed_fields_are_json_numbers_within_their_stated_error():
    rng = np.random.default_rng(11)
    unit = np.concatenate([rng.uniform(-1, 1, 100_000), rng.uniform(-9.9999, 9.9999, 10_000),
                           [0.0, -0.0, 1.0, -1.0, 5e-10, -4.9e-10, 9.9999999994, 1e-300]])
    angle = np.concatenate([rng.uniform(-999.9, 999.9, 100_000), [0.0, -0.0, 180.0, -180.0, -5e-9, 999.99999994]])
    for x, decimals, bound in ((unit, numbers.UNIT_DECIMALS, 5e-10), (angle, numbers.ANGLE_DECIMALS, 5e-8)):
        text = _rows(numbers.fixed_fields(x, decimals))
        assert all(len(t) == numbers.FIXED_WIDTH for t in text)
        back = np.array(json.loads("[" + ",".join(text) + "]"), dtype=np.float64)
        assert np.max(np.abs(back - x)) <= bound * (1 + 1e-6)
    assert _rows(numbers.fixed_fields([np.nan, np.inf, -np.inf, 0.5])) == \
        ["null".rjust(numbers.FIXED_WIDTH)] * 3 + [" 0.500000000"]
    assert _rows(numbers.fixed_fields([-12.5, 7.0], numbers.ANGLE_DECIMALS)) == [" -12.5000000", "   7.0000000"]
    # out of range: None, and compact_fields writes the exact 24-byte text instead
    assert numbers.fixed_fields([0.5, 10.0]) is None and numbers.fixed_fields([1000.0], numbers.ANGLE_DECIMALS) is None
    wide = numbers.compact_fields([0.5, 12.25])
    assert wide.shape == (2, numbers.FLOAT_WIDTH) and json.loads("[" + ",".join(_rows(wide)) + "]") == [0.5, 12.25]


def test_int_and_string_fields_are_padded_json_values():
    assert _rows(numbers.int_fields([0, 7, 123456789], 9)) == ["        0", "        7", "123456789"]
    assert [json.loads(t) for t in _rows(numbers.int_fields([5, 1234]))] == [5, 1234]
    with pytest.raises(ValueError):
        numbers.int_fields([-1])
    with pytest.raises(ValueError):
        numbers.int_fields([1000], 3)
    s = _rows(numbers.string_fields(np.array(["ok", "uncalibrated", 'a"b'], dtype=object)))
    assert len({len(t) for t in s}) == 1 and [json.loads(t) for t in s] == ["ok", "uncalibrated", 'a"b']


def _unit(rng, n):
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


class _Seg:
    def __init__(self, orientation, position):
        self.orientation, self.position = orientation, position


def test_block_writer_gives_the_documents_of_the_per_frame_writer(tmp_path):
    rng = np.random.default_rng(3)
    T, names = 37, ["pelvis", "thigh_l", "shank_l", "loose"]
    parents = {"pelvis": None, "thigh_l": "pelvis", "shank_l": "thigh_l", "loose": "absent"}
    config = {"segment_parents": parents}
    t_s = 1_800_000_000.0 + np.arange(T) * 0.01 + 0.0012345
    q_sensor = {s: _unit(rng, T) for s in names}
    q_seg = {s: _unit(rng, T) for s in names}
    pos = {s: rng.normal(size=(T, 3)) for s in names}
    pos["loose"][5] = np.nan  # non-finite numbers are null in both
    status = {s: np.array(rng.choice(["ok", "stale", "uncalibrated"], T), dtype=object) for s in names}
    joints = [("knee_l", 'knee "convention"', ["flexion", "adduction", "rotation"], rng.normal(0, 40, (T, 3))),
              ("hip_l", "hip", ["flexion"], rng.normal(0, 40, (T, 1)))]

    a = writer.SessionWriter(tmp_path / "a.mcap", suit="s", session_id="a", start_ns=1, config=config,
                             orientation_every=0)  # every orientation (the recorder's: every 4 samples)
    for k in range(T):
        a.write_orientations(t_s[k], {s: q_sensor[s][k] for s in names})
        segs = {s: _Seg(q_seg[s][k].tolist(), pos[s][k].tolist()) for s in names}
        jd = {j: {"convention": c, "names": n, "degrees": d[k].tolist()} for j, c, n, d in joints}
        doc = {"suit": "s", "seq": k, "time": float(t_s[k]),
               "segments": {s: {"orientation": q_seg[s][k].tolist(), "position": [writer._finite(v) for v in pos[s][k]],
                                "status": status[s][k]} for s in names},
               "joints": jd}
        a.write_frame_parts(t_s[k], k, segs, jd, json.dumps(doc).encode())
    a.close()

    b = writer.SessionWriter(tmp_path / "b.mcap", suit="s", session_id="b", start_ns=1, config=config,
                          chunk_size=8192)  # the blocks span several chunks
    t_ns = np.rint(t_s * 1e9).astype(np.int64)
    b.write_orientation_series(t_ns, q_sensor)
    b.write_frame_series(t_s, np.arange(T), {s: (q_seg[s], pos[s], status[s]) for s in names}, joints)
    b.close()
    ma, mb = messages(tmp_path / "a.mcap"), messages(tmp_path / "b.mcap")
    assert set(ma) - {"/pose"} == set(mb) - {"/status"} and "/skeleton" in ma and "/orientation/loose" in ma
    for topic in set(ma) - {"/pose"}:
        assert [s for s, _ in ma[topic]] == [s for s, _ in mb[topic]], topic  # same schemas
        ra, rb = ma[topic], mb[topic]
        assert [(m.log_time, m.publish_time, m.sequence) for _, m in ra] == \
               [(m.log_time, m.publish_time, m.sequence) for _, m in rb], topic
        da = [json.loads(m.data) for _, m in ra]
        db = [json.loads(m.data) for _, m in rb]
        if topic == "/joints":  # the conventions are in the channel metadata only
            da = [{**d, "joints": {j: {k: v for k, v in a.items() if k != "convention"}
                                   for j, a in d["joints"].items()}} for d in da]
        _assert_close(da, db, topic, 5e-10)
    # /status: every segment's status from a frame on, written when one changes
    changes = [json.loads(m.data) for _, m in mb["/status"]]
    at = np.searchsorted([c["seq"] for c in changes], np.arange(T), side="right") - 1
    assert [changes[i]["segments"] for i in at] == [{s: status[s][k] for s in names} for k in range(T)]
    assert len(changes) == 1 + sum(any(status[s][k] != status[s][k - 1] for s in names) for k in range(1, T))
    with open(tmp_path / "b.mcap", "rb") as f:
        chans = {c.topic: c for c in make_reader(f).get_summary().channels.values()}
    assert json.loads(chans["/joints"].metadata["conventions"]) == {j: c for j, c, _, _ in joints}
    # read back: the same frames (segments composed from /skeleton), joint angles and conventions included
    fa = load.load_session(tmp_path / "a.mcap", orientations=False).frames
    fb = load.load_session(tmp_path / "b.mcap", orientations=False).frames
    assert len(fa) == len(fb) == T and fb[3]["joints"]["knee_l"]["convention"] == 'knee "convention"'
    assert fb[5]["segments"]["loose"]["position"] == [None, None, None]
    _assert_close(fa, fb, "frames", 1e-8, time=1e-6)
    tf = json.loads(mb["/skeleton"][0][1].data)["transforms"]
    assert {t["child_frame_id"]: t["parent_frame_id"] for t in tf} == \
           {"pelvis": "world", "thigh_l": "pelvis", "shank_l": "thigh_l", "loose": "world"}
    with open(tmp_path / "b.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary.statistics.message_count == b.messages and summary.statistics.chunk_count > 3


def _assert_close(a, b, where: str, bound: float, key: str = "", **bounds: float) -> None:
    """Equal documents but for the offline fixed-point numbers: within ``bound`` (``degrees``
    within 5e-8, other keys as given in ``bounds``)."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and list(a) == list(b), (where, key)
        for k in a:
            _assert_close(a[k], b[k], where, bound, k if key != "degrees" else key, **bounds)
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), (where, key)
        for x, y in zip(a, b):
            _assert_close(x, y, where, bound, key, **bounds)
    elif isinstance(a, float) and not isinstance(b, bool) and isinstance(b, (int, float)):
        limit = 5e-8 if key == "degrees" else bounds.get(key, bound)
        assert abs(a - b) <= limit * (1 + 1e-6), (where, key, a, b)
    else:
        assert a == b, (where, key, a, b)


def test_a_non_finite_orientation_is_refused_and_the_other_segments_written(tmp_path):
    w = writer.SessionWriter(tmp_path / "n.mcap", suit="s", session_id="n", start_ns=1)
    q = np.tile([1.0, 0.0, 0.0, 0.0], (4, 1))
    bad = q.copy()
    bad[2, 1] = np.nan
    with pytest.raises(ValueError, match="non-finite orientation of bad"):
        w.write_orientation_series(np.arange(4) * 10_000_000, {"good": q, "bad": bad})
    w.close()
    got = messages(tmp_path / "n.mcap")
    assert len(got["/orientation/good"]) == 4 and "/orientation/bad" not in got


def test_message_blocks_mixed_with_single_messages_are_indexed_and_read_back():
    buf = io.BytesIO()
    w = LeanWriter(buf, chunk_size=2048)
    w.start(profile="bodycap", library="test")
    sid = w.register_schema("s.A", "jsonschema", b'{"type":"object"}')
    a, b = w.register_channel("/a", "json", sid), w.register_channel("/b", "json", sid)
    sent = []
    for rep in range(3):
        n = 150
        block, data = message_block(n, 12)
        data[:] = np.frombuffer(b'{"v":      }', np.uint8)
        data[:, 6:11] = numbers.int_fields(np.arange(n) + rep * 1000, 5)
        times = 1_000_000 + rep * 10_000_000 + np.arange(n) * 1000
        w.add_block(a, block, times, times + 5, np.arange(n) + rep * n)
        sent += [(a, int(times[i]), int(times[i]) + 5, i + rep * n, bytes(data[i])) for i in range(n)]
        w.add_message(b, 1_000_000 + rep * 10_000_000 + 500, b'{"single":1}', 7, rep)
        sent.append((b, 1_000_000 + rep * 10_000_000 + 500, 7, rep, b'{"single":1}'))
    w.finish()
    reader = make_reader(io.BytesIO(buf.getvalue()))
    got = sorted((c.id, m.log_time, m.publish_time, m.sequence, m.data) for _, c, m in reader.iter_messages())
    assert got == sorted(sent)
    st = make_reader(io.BytesIO(buf.getvalue())).get_summary().statistics
    assert st.message_count == len(sent) and st.channel_message_counts == {a: 450, b: 3} and st.chunk_count > 5
    assert [json.loads(d)["v"] for c, *_, d in sent if c == a][-1] == 2149


def test_load_session_keep_raw_reads_the_same_and_the_raw_messages_in_one_pass(tmp_path):
    path = simulated_session(tmp_path, suit="arm", preset="arm", duration_s=2.0)
    data = load.load_session(path, frames=False, orientations=False, keep_raw=True)
    raw = data.raw_messages
    ref = load.load_session(path, frames=False, orientations=False)
    assert data.metadata == ref.metadata and data.events == ref.events and data.complete == ref.complete
    assert set(data.segments) == set(ref.segments)
    for seg, s in ref.segments.items():
        d = data.segments[seg]
        for field in ("t_us", "seq", "time_s", "gyr", "acc", "mag"):
            assert np.array_equal(getattr(d, field), getattr(s, field), equal_nan=True), (seg, field)
        assert (d.batches, d.bad_batches) == (s.batches, s.bad_batches)
    assert [(t, m.data) for t, m in raw] == [(t, m.data) for t, m in session_reader.iter_messages(path, prefixes=("/raw/",))]
    with_imu = load.load_session(path, frames=False, orientations=False, keep_raw=True,
                                     keep_imu=True).raw_messages
    assert [(t, m.data) for t, m in with_imu] == [(t, m.data) for t, m in raw]  # recorded without /imu
    assert len(raw) == sum(s.batches for s in ref.segments.values())
