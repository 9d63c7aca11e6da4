"""The lean MCAP writer produces files the mcap package reads fully: summary, indexes, metadata."""

from __future__ import annotations

import io
import random
import struct

import zstandard

from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Chunk, MessageIndex
from mcap.stream_reader import StreamReader

from server.session.mcap_writer import LeanWriter


def _write(n: int = 3000, chunk_size: int = 4096, compress_in_thread: bool = False):
    buf = io.BytesIO()
    w = LeanWriter(buf, chunk_size=chunk_size, compress_in_thread=compress_in_thread)
    w.start(profile="bodycap", library="test")
    sid = w.register_schema("s.A", "jsonschema", b'{"type":"object"}')
    chans = [w.register_channel(f"/t{i}", "json", sid, {"k": str(i)}) for i in range(3)]
    raw = w.register_channel("/raw", "bodycap-wire", 0)
    rng = random.Random(1)
    sent = []
    for i in range(n):
        cid = rng.choice(chans + [raw])
        t = 1_000_000_000 + i * 1000 + rng.randint(-3000, 3000)  # slightly out of order
        data = bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 60)))
        w.add_message(cid, t, data, t + 7, i)
        sent.append((cid, t, data, i))
        if i == n // 2:
            w.add_metadata("bodycap.labels", {"subject": "alice"})
            w.flush()
    w.add_metadata("bodycap.labels", {"subject": "bob", "trial": "2"})
    w.finish()
    return buf.getvalue(), sent


def test_summary_statistics_and_metadata_are_read_back():
    data, sent = _write()
    reader = make_reader(io.BytesIO(data))
    summary = reader.get_summary()
    st = summary.statistics
    assert st.message_count == len(sent) and st.schema_count == 1 and st.channel_count == 4
    assert st.message_start_time == min(t for _, t, _, _ in sent)
    assert st.message_end_time == max(t for _, t, _, _ in sent)
    for cid in range(1, 5):
        assert st.channel_message_counts[cid] == sum(1 for c, *_ in sent if c == cid)
    assert {c.topic for c in summary.channels.values()} == {"/t0", "/t1", "/t2", "/raw"}
    assert summary.channels[1].metadata == {"k": "0"} and summary.channels[4].schema_id == 0
    assert len(summary.chunk_indexes) == st.chunk_count > 10
    assert [m.metadata for m in reader.iter_metadata()] == [{"subject": "alice"}, {"subject": "bob", "trial": "2"}]


def test_messages_read_back_in_order_by_index_and_by_stream():
    data, sent = _write()
    reader = make_reader(io.BytesIO(data))
    got = [(c.id, m.log_time, m.data, m.sequence) for _, c, m in reader.iter_messages(log_time_order=False)]
    assert got == sent
    ordered = [m.log_time for _, _, m in make_reader(io.BytesIO(data)).iter_messages()]
    assert ordered == sorted(t for _, t, _, _ in sent)
    only = [m.sequence for _, _, m in make_reader(io.BytesIO(data)).iter_messages(topics=["/raw"], log_time_order=False)]
    assert only == sorted(i for c, _, _, i in sent if c == 4)
    records = list(StreamReader(io.BytesIO(data), validate_crcs=True).records)
    assert sum(type(r).__name__ == "Message" for r in records) == len(sent)
    assert type(records[-1]).__name__ == "Footer"


def test_message_indexes_point_at_their_messages():
    data, sent = _write()
    summary = make_reader(io.BytesIO(data)).get_summary()
    by_time = {}
    for cid, t, _, _ in sent:
        by_time.setdefault(cid, []).append(t)
    seen = {}
    for ci in summary.chunk_indexes:
        assert ci.compression == "zstd" and ci.message_index_length > 0
        for cid, offset in ci.message_index_offsets.items():
            stream = ReadDataStream(io.BytesIO(data[offset + 9:]))
            index = MessageIndex.read(stream)
            assert index.channel_id == cid
            seen.setdefault(cid, []).extend(t for t, _ in index.records)
    assert {c: sorted(v) for c, v in seen.items()} == {c: sorted(v) for c, v in by_time.items()}


def test_chunks_compressed_in_a_worker_thread_give_the_same_file_byte_for_byte():
    plain, _ = _write()
    threaded, _ = _write(compress_in_thread=True)
    assert threaded == plain and len(plain) > 50_000


def test_many_messages_added_at_once_read_back_like_single_ones():
    _, sent = _write()
    buf = io.BytesIO()
    w = LeanWriter(buf, chunk_size=4096)
    w.start(profile="bodycap", library="test")
    sid = w.register_schema("s.A", "jsonschema", b'{"type":"object"}')
    for i in range(3):
        w.register_channel(f"/t{i}", "json", sid, {"k": str(i)})
    w.register_channel("/raw", "bodycap-wire", 0)
    for a, b in ((0, 1), (1, 700), (700, 701), (701, 2999), (2999, 3000)):  # runs spanning many chunks
        part = sent[a:b]
        w.add_messages([c for c, *_ in part], [t for _, t, _, _ in part], [t + 7 for _, t, _, _ in part],
                       [i for *_, i in part], [d for _, _, d, _ in part])
    w.add_message(1, 5, b"{}", 5, 0)
    w.finish()
    data = buf.getvalue()
    reader = make_reader(io.BytesIO(data))
    got = [(c.id, m.log_time, m.data, m.sequence, m.publish_time) for _, c, m in reader.iter_messages(log_time_order=False)]
    assert got == [(c, t, d, i, t + 7) for c, t, d, i in sent] + [(1, 5, b"{}", 0, 5)]
    summary = make_reader(io.BytesIO(data)).get_summary()
    assert summary.statistics.message_count == len(sent) + 1 and len(summary.chunk_indexes) > 10
    assert all(ci.uncompressed_size <= 4096 + 31 + 60 for ci in summary.chunk_indexes)
    for ci in summary.chunk_indexes:  # every index entry points at a message of its channel and time
        chunk = Chunk.read(ReadDataStream(io.BytesIO(data[ci.chunk_start_offset + 9:])))
        records = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
        for cid, offset in ci.message_index_offsets.items():
            index = MessageIndex.read(ReadDataStream(io.BytesIO(data[offset + 9:])))
            assert index.channel_id == cid and index.records
            for t, at in index.records:
                op, _, ch, _, log = struct.unpack_from("<BQHIQ", records, at)
                assert (op, ch, log) == (0x05, cid, t)
    st = summary.statistics
    for cid in range(1, 5):
        assert st.channel_message_counts[cid] == sum(1 for c, *_ in sent if c == cid) + (cid == 1)
