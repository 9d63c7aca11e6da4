"""Listing sessions reads each finished file once per version and never a file being written.

The count of file reads (``server.session.store.info_reads``) is what is asserted: a listing
that does not read a file costs a ``stat`` of it, whatever its size.
"""

from __future__ import annotations

import shutil

from server.interface import SessionLabels
from server.session import store
from server.session.recorder import Recorder

from tests.sessions.helpers import SEGMENTS15, feed, wait_for


def test_a_growing_session_is_listed_from_the_recorder_without_reading_its_file(tmp_path):
    with Recorder(tmp_path, min_stream_s=0, flush_interval_s=0.05, idle_timeout_s=60) as rec:
        feed(rec, "long", SEGMENTS15, batches=20, per_batch=10)
        sid = wait_for(lambda: rec.list_sessions())[0].id
        before = store.info_reads()
        for k in range(1, 6):  # the file grows between listings
            feed(rec, "long", SEGMENTS15, batches=20, per_batch=10)
            want = (k + 1) * 20 * 10 * len(SEGMENTS15)
            assert wait_for(lambda: rec.list_sessions()[0].raw_samples == want)
            (info,) = rec.list_sessions()
            assert info.id == sid and info.state == "recording" and info.size_bytes > 0
            assert rec.get_session(sid).raw_samples == want
        assert store.info_reads() == before, "the active file was read for the listing"
        rec.stop_session(sid)
        assert wait_for(lambda: rec.list_sessions()[0].state == "finished")
        after_stop = store.info_reads()
        assert after_stop == before  # the recorder handed over what it counted: no read at all
        on_disk = store._scan_info(rec.session_path(sid), rec.session_path(sid).stat().st_size)
        # what a read of the file gives (the sample count where the layout has per-sample channels)
        mine = rec.list_sessions()[0].model_dump()
        assert on_disk.raw_samples in (0, mine["raw_samples"])
        assert {**on_disk.model_dump(), "raw_samples": mine["raw_samples"]} == mine
        for _ in range(10):
            assert rec.list_sessions()[0].raw_samples == 6 * 20 * 10 * len(SEGMENTS15)
        assert store.info_reads() == after_stop


def test_many_finished_files_are_each_read_once_per_version(tmp_path):
    source = tmp_path / "src"
    with Recorder(source, min_stream_s=0) as rec:
        feed(rec, "s1", ["pelvis"], batches=3)
    (recorded,) = source.glob("*.mcap")
    sessions = tmp_path / "sessions"
    sessions.mkdir()
    for n in range(300):
        shutil.copy(recorded, sessions / f"s1_20200101T{n // 60:02d}{n % 60:02d}00Z.mcap")
    (sessions / "junk_20200101T000000Z.mcap").write_bytes(b"not an mcap file")

    before = store.info_reads()
    listed = store.list_sessions(sessions)
    assert len(listed) == 301 and store.info_reads() - before == 301
    assert [i.state for i in listed].count("finished") == 300
    for _ in range(20):
        assert len(store.list_sessions(sessions)) == 301
    assert store.info_reads() - before == 301

    with Recorder(sessions, min_stream_s=0) as rec:  # a changed file is read again, once
        rec.label_session("s1_20200101T000100Z", SessionLabels(subject="eve"))
        mid = store.info_reads()
        listed = {i.id: i for i in rec.list_sessions()}
        assert listed["s1_20200101T000100Z"].labels.subject == "eve"
        assert store.info_reads() - mid <= 1
        rec.list_sessions()
        assert store.info_reads() - mid <= 1


def test_a_listing_that_skips_a_just_finished_file_keeps_its_cached_info(tmp_path):
    """The race of a listing that still saw the session as recording (and so skipped its file)
    with the recorder handing the finished file's info to the cache: the info must stay cached."""
    with Recorder(tmp_path, min_stream_s=0, flush_interval_s=0.05, idle_timeout_s=60) as rec:
        feed(rec, "done", SEGMENTS15, batches=5, per_batch=10)
        sid = wait_for(lambda: rec.list_sessions())[0].id
        rec.stop_session(sid)
        assert wait_for(lambda: rec.list_sessions()[0].state == "finished")
    path = tmp_path / f"{sid}.mcap"
    info = store.read_session_info(path)
    store.remember_info(path, info)
    before = store.info_reads()
    store.list_sessions(tmp_path, skip={sid})  # a listing that takes the session as still recording
    assert store.read_session_info(path) == info
    assert store.info_reads() == before, "the cached info of the skipped file was dropped"
