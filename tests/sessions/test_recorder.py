"""The recorder writes every raw sample and the derived data to valid, Foxglove-readable MCAP."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from mcap.reader import make_reader

from server.session import load, reader
from server.protocol import wire
from server.interface import SessionBusy, SessionLabels, UnknownSession
from server.session.recorder import Recorder
from server.schemas import JointAngles, SegmentPose, SkeletonFrame

from tests.sessions.helpers import SEGMENTS15, decoded, feed, messages, wait_for


def _frame(suit: str, seq: int, t: float) -> SkeletonFrame:
    c, s = np.cos(0.3), np.sin(0.3)
    return SkeletonFrame(
        suit=suit, seq=seq, time=t,
        segments={
            "pelvis": SegmentPose(orientation=[1, 0, 0, 0], position=[0, 0, 1.0], status="ok"),
            "thigh_l": SegmentPose(orientation=[c, s, 0, 0], position=[0.1, 0, 0.9], status="ok"),
            "shank_l": SegmentPose(orientation=[1, 0, 0, 0], position=[0.1, 0, 0.5], status="stale"),
        },
        joints={"knee_l": JointAngles(convention="ZXY", names=["flexion", "abduction", "rotation"],
                                      degrees=[10.0, 1.0, 2.0])},
    )


def test_every_raw_sample_is_recorded_with_its_sequence_number_and_exact_bytes(tmp_path):
    with Recorder(tmp_path, min_stream_s=0, flush_interval_s=0.2) as rec:
        sent_a = feed(rec, "suit-a", SEGMENTS15, batches=20, per_batch=5)
        sent_b = feed(rec, "suit_b", ["pelvis", "thigh_l"], batches=7, per_batch=3)
    files = sorted(tmp_path.glob("*.mcap"))
    assert [f.name.rsplit("_", 1)[0] for f in files] == ["suit-a", "suit_b"]
    for path, sent, per in ((files[0], sent_a, 5), (files[1], sent_b, 3)):
        assert reader.is_complete(path)
        msgs = messages(path)
        for seg in {s for s, _ in sent}:
            raw = [m.data for _, m in msgs[f"/raw/{seg}"]]
            assert raw == [p for s, p in sent if s == seg]  # bit for bit, in order
            samples = load.load_session(path, frames=False, orientations=False).segments[seg]
            n_sent = per * sum(1 for s, _ in sent if s == seg)
            assert samples.seq.tolist() == list(range(n_sent))
            first = wire.decode_batch(raw[0])
            assert samples.t_us[0] == int(first.t_us[0])
            assert samples.gyr[0, 0] == first.gyr[0, 0] and samples.mag[0, 2] == first.mag[0, 2]
            assert (samples.time_s > 0).all()


def test_file_is_named_by_suit_and_utc_start_time(tmp_path):
    with Recorder(tmp_path, min_stream_s=0) as rec:
        feed(rec, "s1", ["pelvis"], batches=1)
        info = wait_for(lambda: rec.list_sessions())[0]
    start = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(info.start_time))
    assert info.id == f"s1_{start}"
    assert (tmp_path / f"s1_{start}.mcap").is_file()


def test_foxglove_channels_have_schema_names_and_required_fields(tmp_path):
    t0 = time.time()
    with Recorder(tmp_path, min_stream_s=0) as rec:
        rec.set_config("s1", {"body_model": "test", "segment_parents": {"pelvis": None, "thigh_l": "pelvis",
                                                                         "shank_l": "thigh_l"}})
        feed(rec, "s1", ["pelvis", "thigh_l"], batches=2)
        for k in range(5):
            rec.orientations("s1", t0 + k / 100, {"pelvis": [1, 0, 0, 0], "thigh_l": [0.6, 0.8, 0, 0]})
            f = _frame("s1", k, t0 + k / 100)
            rec.frame(f, f.model_dump_json().encode())
    path = next(tmp_path.glob("*.mcap"))
    msgs = messages(path)
    assert {n for n, _ in msgs["/orientation/thigh_l"]} == {"foxglove.PoseInFrame"}
    assert {n for n, _ in msgs["/skeleton"]} == {"foxglove.FrameTransforms"}
    assert "/imu/pelvis" not in msgs  # the samples are in /raw only (docs/sessions.md, "File layout")
    pose = json.loads(msgs["/orientation/thigh_l"][0][1].data)
    assert set(pose) >= {"timestamp", "frame_id", "pose"}
    assert pose["pose"]["orientation"] == {"x": 0.8, "y": 0.0, "z": 0.0, "w": 0.6}
    assert set(pose["timestamp"]) == {"sec", "nsec"} and pose["timestamp"]["sec"] == int(t0)
    tf = json.loads(msgs["/skeleton"][0][1].data)["transforms"]
    by_child = {t["child_frame_id"]: t for t in tf}
    for t in tf:
        assert set(t) >= {"timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"}
        assert t["timestamp"]["sec"] == int(t0)
    assert by_child["pelvis"]["parent_frame_id"] == "world"
    assert by_child["pelvis"]["translation"] == {"x": 0.0, "y": 0.0, "z": 1.0}
    assert by_child["thigh_l"]["parent_frame_id"] == "pelvis"
    assert by_child["thigh_l"]["translation"]["x"] == pytest.approx(0.1)
    assert by_child["thigh_l"]["translation"]["z"] == pytest.approx(-0.1)
    # shank in the (rotated) thigh frame: 0.4 m below along earth z, expressed in thigh axes
    c, s = np.cos(0.6), np.sin(0.6)
    assert by_child["shank_l"]["parent_frame_id"] == "thigh_l"
    assert by_child["shank_l"]["translation"]["y"] == pytest.approx(-0.4 * s, abs=1e-9)
    assert by_child["shank_l"]["translation"]["z"] == pytest.approx(-0.4 * c, abs=1e-9)
    # the rotation in the parent frame, composed back, gives the earth orientation
    assert by_child["shank_l"]["rotation"]["x"] == pytest.approx(-np.sin(0.3))
    joints = json.loads(msgs["/joints"][0][1].data)
    assert joints["joints"]["knee_l"]["degrees"] == [10.0, 1.0, 2.0]
    assert json.loads(msgs["/pose"][0][1].data)["segments"]["shank_l"]["status"] == "stale"
    # the schema records themselves are JSON schemas with the foxglove names and required fields
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    schemas = {s.name: json.loads(s.data) for s in summary.schemas.values()}
    assert schemas["foxglove.PoseInFrame"]["required"] == ["timestamp", "frame_id", "pose"]
    assert set(schemas["foxglove.FrameTransforms"]["properties"]["transforms"]["items"]["required"]) == {
        "timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"}
    assert all(s.encoding == "jsonschema" for s in summary.schemas.values())


def test_events_and_configuration_are_recorded(tmp_path):
    with Recorder(tmp_path, min_stream_s=0) as rec:
        rec.event("s1", "node_join", {"segment": "pelvis"})  # before the session: kept for it
        feed(rec, "s1", ["pelvis"], batches=1)
        rec.event("s1", "calibration", {"pose": "n-pose", "window_start": 1.0, "window_end": 3.0})
        rec.set_config("s1", {"body_model": "full_body", "estimator": {"method": "two-stage-ekf", "k_a": 0.5}})
        rec.event("s1", "node_leave", {"segment": "pelvis"})
    path = next(tmp_path.glob("*.mcap"))
    kinds = [e["kind"] for e in decoded(path, "/events")]
    assert kinds == ["session_start", "node_join", "calibration", "node_leave", "session_stop"]
    meta = reader.read_metadata(path)
    assert meta["bodycap.config"]["body_model"] == "full_body"
    assert json.loads(meta["bodycap.config"]["estimator"]) == {"method": "two-stage-ekf", "k_a": 0.5}
    assert meta["bodycap.session"]["suit"] == "s1"
    assert "mcap" in meta["bodycap.session"] and "python" in meta["bodycap.session"]


def test_labels_set_while_recording_and_after_are_kept(tmp_path):
    rec = Recorder(tmp_path, min_stream_s=0, flush_interval_s=0.1)
    try:
        feed(rec, "s1", ["pelvis"], batches=1)
        sid = wait_for(lambda: rec.list_sessions())[0].id
        rec.label_session(sid, SessionLabels(subject="alice", trial="t1"))
        assert rec.get_session(sid).labels.subject == "alice"
        rec.label_session(sid, SessionLabels(notes="windy"))  # other fields keep their value

        def notes_in_file():  # readable from the file while recording (flushed with the data)
            try:
                return reader.read_metadata(tmp_path / f"{sid}.mcap")["bodycap.labels"].get("notes") == "windy"
            except (OSError, KeyError, ValueError):
                return False

        assert wait_for(notes_in_file), "the labels never reached the file"
        rec.stop_session(sid)
        assert wait_for(lambda: rec.get_session(sid).state == "finished")
        info = rec.get_session(sid)
        assert (info.labels.subject, info.labels.trial, info.labels.notes) == ("alice", "t1", "windy")
        rec.label_session(sid, SessionLabels(trial="t2"))  # finished file: rewritten, still valid
        info = rec.get_session(sid)
        assert (info.labels.subject, info.labels.trial) == ("alice", "t2")
        assert reader.is_complete(tmp_path / f"{sid}.mcap")
        assert len(messages(tmp_path / f"{sid}.mcap")["/raw/pelvis"]) == 1
    finally:
        rec.close()


def test_session_ends_after_idle_timeout_and_a_new_one_starts_on_return(tmp_path):
    with Recorder(tmp_path, min_stream_s=0, idle_timeout_s=0.3, flush_interval_s=0.05) as rec:
        feed(rec, "s1", ["pelvis"], batches=2)
        first = wait_for(lambda: rec.list_sessions())[0].id
        assert wait_for(lambda: rec.get_session(first).state == "finished", 5)
        start = rec.get_session(first).start_time
        assert wait_for(lambda: int(time.time()) > int(start), 5)  # next second: a distinct file name
        feed(rec, "s1", ["pelvis"], batches=2)
        assert wait_for(lambda: len(rec.list_sessions()) == 2)
    assert len(list(tmp_path.glob("s1_*.mcap"))) == 2


def test_stop_pauses_the_suit_and_start_opens_a_new_session(tmp_path):
    with Recorder(tmp_path, min_stream_s=0, idle_timeout_s=30, flush_interval_s=0.05) as rec:
        feed(rec, "s1", ["pelvis"], batches=1)
        sid = wait_for(lambda: rec.list_sessions())[0].id
        with pytest.raises(SessionBusy):
            rec.delete_session(sid)
        rec.stop_session(sid)
        assert wait_for(lambda: rec.get_session(sid).state == "finished")
        feed(rec, "s1", ["pelvis"], batches=1)  # paused: not recorded into a new session, counted
        assert wait_for(lambda: rec.status()["paused"] == 1)
        assert [i.id for i in rec.list_sessions()] == [sid]
        new = rec.start_session("s1", SessionLabels(subject="bob"))
        assert new.id != sid and new.state == "recording"
        feed(rec, "s1", ["pelvis"], batches=3)
        assert wait_for(lambda: rec.get_session(new.id).raw_samples == 15)
        rec.delete_session(sid)
        with pytest.raises(UnknownSession):
            rec.get_session(sid)
    assert [p.stem for p in tmp_path.glob("*.mcap")] == [new.id]


@pytest.mark.parametrize("bad", ["../etc/passwd", "..", "a/b", "", ".hidden", "x" * 300, "s1_x.mcap/.."])
def test_invalid_or_traversing_ids_are_unknown_sessions(tmp_path, bad):
    (tmp_path.parent / "passwd.mcap").write_bytes(b"x")
    with Recorder(tmp_path, min_stream_s=0) as rec:
        with pytest.raises(UnknownSession):
            rec.session_path(bad)
        with pytest.raises(UnknownSession):
            rec.get_session(bad)


def test_a_full_queue_drops_loudly_and_never_blocks_the_caller(tmp_path):
    rec = Recorder(tmp_path, min_stream_s=0, max_queue=50)
    try:
        payload = wire.encode_batch(1, 0, np.arange(5), np.zeros((5, 3)), np.ones((5, 3)))
        batch = wire.decode_batch(payload)
        for _ in range(20_000):  # far faster than the writer: a queue that blocked would never drop
            rec.raw("s1", "pelvis", payload, batch, time.time_ns())
        dropped = rec.status()["dropped"].get("raw", 0)
        assert dropped > 0
        assert rec.metrics()["bodycap_recorder_dropped_total"]["raw"] == dropped
    finally:
        rec.close()
    # every call is accounted for: written or counted as dropped (figures of speed: tests/bench/)
    written = sum(len(messages(path).get("/raw/pelvis", [])) for path in tmp_path.glob("s1_*.mcap"))
    assert written + dropped == 20_000, (written, dropped)


def test_unwritable_sessions_directory_is_an_error_in_status_not_an_exception(tmp_path):
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("a file where the sessions directory should be")
    with Recorder(blocker / "sessions", min_stream_s=0) as rec:
        feed(rec, "s1", ["pelvis"], batches=3)
        assert wait_for(lambda: rec.status()["error"])
        st = rec.status()
        assert st["error"] and "cannot create sessions directory" in st["error"]
        assert st["recording"] is False
        assert rec.list_sessions() == []


def test_bad_input_is_counted_and_the_recorder_keeps_recording(tmp_path):
    with Recorder(tmp_path, min_stream_s=0, flush_interval_s=0.05) as rec:
        feed(rec, "s1", ["pelvis"], batches=1)
        rec.raw("s1", "pelvis", b"junk", None, time.time_ns())                   # no batch
        rec.raw("Bad Suit!", "pelvis", b"x", object(), time.time_ns())         # invalid suit name
        rec.orientations("s1", time.time(), {"pelvis": [float("nan")] * 4})    # skipped, never written
        rec.orientations("s1", time.time(), {"pelvis": [1, 2]})                # wrong shape
        rec.event("s1", "calibration", {"oops": object()})                     # not JSON-able: stored as text
        feed(rec, "s1", ["thigh_l"], batches=2)
        assert wait_for(lambda: rec.status()["bad_input"] == 4)
    path = next(tmp_path.glob("s1_*.mcap"))
    msgs = messages(path)
    assert len(msgs["/raw/pelvis"]) == 1 and len(msgs["/raw/thigh_l"]) == 2
    assert "/orientation/pelvis" not in msgs
    assert reader.is_complete(path)
