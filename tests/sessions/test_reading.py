"""Reading session files: ``reader.iter_messages`` through the indexes gives what the record scan gives.

A complete file is read through its summary's chunk indexes and the message indexes; whatever
those do not account for (no summary, messages outside chunks, no message indexes) is scanned
record by record.  Both must give the same messages, in the same order, with the same
metadata and channel metadata.
"""

from __future__ import annotations

import json

import pytest
from mcap.writer import CompressionType, IndexType, Writer

from server.offline import reprocess
from server.session import reader
from server.session import store as sessions
from tests.sessions.helpers import simulated_session


def _both(path, topics=None, prefixes=()):
    """(messages, metadata, channels, complete) of iter_messages and of the record scan."""
    out = []
    for read in ("auto", "scan"):
        meta, chans, result = {}, {}, reader.ScanResult()
        if read == "auto":
            got = list(reader.iter_messages(path, topics, prefixes, metadata=meta, result=result, channels=chans))
        else:
            def want(t):
                return (topics is None and not prefixes) or bool(topics and t in topics) or \
                    bool(prefixes and t.startswith(prefixes))
            got = list(reader._scan_messages(path, want, meta, result, chans))
        out.append((got, meta, {t: m for t, m in chans.items() if any(t == g for g, _ in got)}, result.complete))
    return out


def _uses_indexes(path):
    plan = reader._indexed_plan(path, lambda t: True)
    assert plan is not None
    plan.close()


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    return simulated_session(tmp_path_factory.mktemp("rec"), suit="arm", preset="arm", duration_s=3.0)


def test_a_recorded_file_is_read_through_its_indexes_with_the_scans_result(recorded):
    _uses_indexes(recorded)
    indexed, scanned = _both(recorded, {"/events"}, ("/raw/",))
    assert indexed == scanned and indexed[3] is True
    assert sum(t.startswith("/raw/") for t, _ in indexed[0]) > 100 and "bodycap.config" in indexed[1]
    assert _both(recorded, None)[0] == _both(recorded, None)[1]  # every channel


def test_a_reprocessed_file_reads_alike_and_keeps_its_channel_metadata(recorded, tmp_path):
    out = tmp_path / "re.mcap"
    reprocess.run(recorded, out)
    indexed, scanned = _both(out, {"/skeleton", "/status", "/joints", "/events"}, ("/raw/", "/orientation/"))
    assert indexed == scanned
    assert "intrinsic" in json.loads(indexed[2]["/joints"]["conventions"])["elbow_r"]


def test_files_the_indexes_do_not_cover_fall_back_to_the_scan(recorded, tmp_path):
    messages = list(reader.iter_messages(recorded))
    cases = {"unchunked": dict(use_chunking=False), "no message indexes": dict(index_types=IndexType.CHUNK),
             "no summary": dict(use_statistics=False, index_types=IndexType.NONE)}
    for name, options in cases.items():
        path = tmp_path / f"{name.replace(' ', '_')}.mcap"
        with open(path, "wb") as f:
            w = Writer(f, compression=CompressionType.ZSTD, chunk_size=4096, **options)
            w.start(profile="bodycap", library="test")
            sid = w.register_schema("bodycap.Event", "jsonschema", b"{}")
            cids = {}
            for topic, msg in messages:
                if topic not in cids:
                    cids[topic] = w.register_channel(topic, "json", sid, {"n": topic})
                w.add_message(cids[topic], msg.log_time, msg.data, msg.publish_time, msg.sequence)
            w.add_metadata("bodycap.labels", {"subject": "x"})
            w.finish()
        assert reader._indexed_plan(path, lambda t: True) is None, name  # then it is scanned
        meta = {}
        got = [(t, m.data) for t, m in reader.iter_messages(path, metadata=meta)]
        assert got == [(t, m.data) for t, m in messages] and meta["bodycap.labels"] == {"subject": "x"}, name


def test_a_recovered_file_written_by_the_mcap_package_is_read_through_its_indexes(recorded, tmp_path):
    cut = tmp_path / recorded.name
    data = recorded.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.7)])
    fixed = sessions.recover(cut).output
    _uses_indexes(fixed)
    indexed, scanned = _both(fixed, {"/events"}, ("/raw/",))
    assert indexed == scanned and len(indexed[0]) > 30  # the first of the file's raw chunks at least
