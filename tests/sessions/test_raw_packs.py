"""Raw packs (``server.session.rawpack``): many wire payloads of one segment in one ``/raw``
message, read back as one message per payload — exact bytes, receive times and sequence numbers —
by every reader, in complete and truncated files, and in receive-time order for replay."""

from __future__ import annotations

import os
import shutil

import numpy as np
import pytest
from mcap.reader import make_reader

from server.protocol import wire
from server.session import layout, load, rawpack, reader
from server.session.writer import SessionWriter
from tests.sessions.helpers import SEGMENTS15, make_payload

T0_NS = 1_800_000_000 * 10**9


def _sent(n_per_segment: int, segments=SEGMENTS15[:4], per_batch: int = 1):
    """Payloads of ``segments`` at 100 Hz in arrival order: [(segment, receive ns, payload)]."""
    rng = np.random.default_rng(3)
    out = []
    for k in range(n_per_segment):
        for i, seg in enumerate(segments):
            t = T0_NS + k * per_batch * 10_000_000 + i * 137_000 + int(rng.integers(0, 900_000))
            out.append((seg, t, make_payload(i, k * per_batch, per_batch)))
    return out


def _write(path, sent, flush_every: int = 0, **kw) -> SessionWriter:
    w = SessionWriter(path, suit="p", session_id="p", start_ns=T0_NS, **kw)
    for n, (seg, t, p) in enumerate(sent):
        w.write_raw(seg, p, wire.decode_batch(p), t)
        if flush_every and (n + 1) % flush_every == 0:
            w.flush()
    return w


def _expected(sent) -> dict[str, list[tuple[int, int, bytes]]]:
    out: dict[str, list] = {}
    for seg, t, p in sent:
        out.setdefault("/raw/" + seg, []).append((t, wire.decode_batch(p).seq & 0xFFFFFFFF, p))
    return out


def _read(path) -> dict[str, list[tuple[int, int, bytes]]]:
    out: dict[str, list] = {}
    for topic, m in reader.iter_messages(path, prefixes=("/raw/",)):
        assert m.publish_time == m.log_time
        out.setdefault(topic, []).append((m.log_time, m.sequence, m.data))
    return out


def test_a_pack_gives_back_every_payload_and_receive_time_exactly():
    payloads = [os.urandom(64) for _ in range(30)]
    times = sorted(T0_NS + int(x) for x in np.random.default_rng(1).integers(0, 249_000_000, 30))
    log_time, publish_time, data = rawpack.pack(times, payloads)
    assert (log_time, publish_time) == (times[-1], times[0])
    assert rawpack.unpack(data, log_time) == list(zip(times, payloads))
    mixed = [os.urandom(n) for n in (64, 28, 0, 2000)]
    log_time, _, data = rawpack.pack(times[:4], mixed)
    assert rawpack.unpack(data, log_time) == list(zip(times[:4], mixed))
    for bad in (b"", data[:-1], data + b"x", b"\x00" * 8, b"\x05\x00\x00\x00\x00\x00\x00\x00"):
        with pytest.raises(ValueError, match="corrupt raw pack"):
            rawpack.unpack(bad, log_time)
    with pytest.raises(ValueError):
        rawpack.pack([2, 1], [b"a", b"b"])  # receive times must run forward


def test_packer_closes_a_pack_at_its_window_its_size_and_when_time_goes_back():
    packer = rawpack.Packer(window_ns=100, max_payloads=3)
    assert packer.add("a", 0, b"0") == [] and packer.add("b", 5, b"x") == []
    assert packer.add("a", 99, b"1") == []
    assert packer.add("a", 100, b"2") == [([0, 99], [b"0", b"1"])]       # window over
    assert packer.add("a", 50, b"3") == [([100], [b"2"])]                # time went back
    assert packer.add("a", 60, b"4") == [] and packer.add("a", 61, b"5") == [([50, 60, 61], [b"3", b"4", b"5"])]
    assert packer.drain() == [("b", [5], [b"x"])] and len(packer) == 0
    with pytest.raises(ValueError):
        rawpack.Packer(window_ns=rawpack.MAX_WINDOW_NS + 1)


def test_a_recording_in_packs_reads_back_every_payload_through_every_reader(tmp_path):
    sent = _sent(300)
    w = _write(tmp_path / "p.mcap", sent, flush_every=77)
    w.close()
    path = tmp_path / "p.mcap"
    expected = _expected(sent)
    assert reader.is_complete(path) and _read(path) == expected   # through the indexes
    # the mcap package's reader sees packs of the new encoding; rawpack.unpack gives the same
    with open(path, "rb") as f:
        packs: dict[str, list] = {}
        for _, channel, m in make_reader(f).iter_messages(log_time_order=False):
            if channel.topic.startswith("/raw/"):
                assert channel.message_encoding == rawpack.ENCODING
                packs.setdefault(channel.topic, []).extend(rawpack.unpack(m.data, m.log_time))
    assert {t: [(r, p) for r, _, p in v] for t, v in expected.items()} == packs
    assert sum(len(v) for v in packs.values()) > 10 * sum(1 for _ in _mcap_messages(path, "/raw/"))
    # load_session decodes every sample
    data = load.load_session(path, frames=False)
    assert {s: len(d.t_us) for s, d in data.segments.items()} == {s: 300 for s in SEGMENTS15[:4]}
    assert reader.read_metadata(path)[layout.META_SESSION]["format_version"] == layout.FORMAT_VERSION


def test_a_killed_recording_keeps_every_payload_up_to_its_last_flush(tmp_path):
    sent = _sent(200)
    w = _write(tmp_path / "live.mcap", sent[:500], flush_every=100)
    w.flush()
    for seg, t, p in sent[500:]:  # after the last flush: in open packs, not in the file
        w.write_raw(seg, p, wire.decode_batch(p), t)
    shutil.copy(tmp_path / "live.mcap", tmp_path / "killed.mcap")  # what a SIGKILL leaves
    w.close()
    killed = tmp_path / "killed.mcap"
    assert not reader.is_complete(killed)
    assert _read(killed) == _expected(sent[:500])  # the record scan


def test_in_time_order_merges_the_packs_by_receive_time_keeping_each_topics_order(tmp_path):
    sent = _sent(120, per_batch=1)
    w = _write(tmp_path / "p.mcap", sent, flush_every=45)
    w.close()
    read = list(reader.iter_messages(tmp_path / "p.mcap", prefixes=("/raw/",)))
    times = [m.log_time for _, m in read]
    assert times != sorted(times)  # file order: a pack lands when its window is over
    ordered = list(reader.in_time_order(read))
    assert [m.log_time for _, m in ordered] == sorted(times)
    assert [(topic[5:], m.log_time, m.data) for topic, m in ordered] == sorted(sent, key=lambda x: x[1])
    # a topic whose time goes back stays in its own order
    back = [("/a", reader.Msg(10, 10, 0, b"1")), ("/a", reader.Msg(5, 5, 0, b"2")), ("/b", reader.Msg(7, 7, 0, b"3"))]
    assert [m.data for _, m in reader.in_time_order(back)] == [b"3", b"1", b"2"]


def test_copying_raw_messages_of_an_old_layout_file_packs_them_with_their_times(tmp_path):
    """Reprocessing copies ``/raw`` through ``copy_messages``: from a file of one message per
    payload (format 2, ``raw_window_ns=0``) into packs, every payload and time kept."""
    sent = _sent(150, per_batch=5)
    old = _write(tmp_path / "old.mcap", sent, raw_window_ns=0)
    old.close()
    with open(tmp_path / "old.mcap", "rb") as f:
        encodings = {c.message_encoding for c in make_reader(f).get_summary().channels.values()}
    assert encodings == {layout.RAW_ENCODING}
    assert reader.read_metadata(tmp_path / "old.mcap")[layout.META_SESSION]["format_version"] == "2"
    assert _read(tmp_path / "old.mcap") == _expected(sent)
    new = SessionWriter(tmp_path / "new.mcap", suit="p", session_id="n", start_ns=T0_NS)
    new.copy_messages(reader.iter_messages(tmp_path / "old.mcap", prefixes=("/raw/",)))
    new.close()
    assert _read(tmp_path / "new.mcap") == _expected(sent)
    assert sum(1 for _ in _mcap_messages(tmp_path / "new.mcap", "/raw/")) < len(sent) / 5


def _mcap_messages(path, prefix: str):
    with open(path, "rb") as f:
        for _, channel, m in make_reader(f).iter_messages(log_time_order=False):
            if channel.topic.startswith(prefix):
                yield m
