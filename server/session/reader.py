"""Reading MCAP session files record by record, robust to truncation, and through their indexes.

:func:`iter_records` yields every complete record of a (possibly truncated) file;
:func:`iter_messages` yields the messages of the channels asked for (a raw pack's payloads one
by one), through the summary's chunk and message indexes when the file is complete, else by
scanning; :func:`in_time_order` puts them in receive-time order; :func:`read_metadata` gives
the last record of every metadata name.  Reading never modifies a file.  This module must never talk
to zenoh or import the API.
"""

from __future__ import annotations

import io
import os
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, NamedTuple

import numpy as np
import zstandard
from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from server.session import rawpack

MAGIC = b"\x89MCAP0\r\n"

def is_complete(path: Path) -> bool:
    """True when the file ends with the MCAP magic (has a footer and summary)."""
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            if f.tell() < 2 * len(MAGIC):
                return False
            f.seek(-len(MAGIC), os.SEEK_END)
            return f.read(len(MAGIC)) == MAGIC
    except OSError:
        return False


# ------------------------------------------------------------------------------------------
# Records, robust to truncation
# ------------------------------------------------------------------------------------------

@dataclass
class ScanResult:
    complete: bool = False
    error: str | None = None
    good_bytes: int = 0  # offset after the last complete record read


def iter_records(path: Path, result: ScanResult | None = None, *, emit_chunks: bool = False) -> Iterator[Any]:
    """Every complete record of a (possibly truncated) MCAP file, in file order.

    Stops quietly at the first incomplete or corrupt record; ``result`` tells how it ended.
    """
    result = result if result is not None else ScanResult()
    with open(path, "rb") as f:
        reader = StreamReader(f, emit_chunks=emit_chunks, validate_crcs=False)
        it = reader.records
        while True:
            try:
                record = next(it)
            except StopIteration:
                result.complete = True
                return
            except Exception as exc:  # noqa: BLE001 — truncated or corrupt tail: stop here
                result.error = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
                return
            result.good_bytes = f.tell()
            yield record
            if isinstance(record, Footer):
                result.complete = True


class Msg(NamedTuple):
    log_time: int
    publish_time: int
    sequence: int
    data: bytes


def _unpacked(topic: str, log_time: int, data: bytes) -> Iterator[tuple[str, Msg]]:
    """The payloads of a raw pack (``server.session.rawpack``), one message each."""
    for t_ns, payload in rawpack.unpack(data, log_time):
        yield topic, Msg(t_ns, t_ns, rawpack.payload_sequence(payload), payload)


_MSG_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_REC_HEAD = struct.Struct("<BQH")   # opcode, record length, then a message's channel id
_MSG_FULL = struct.Struct("<BQHIQQ")  # a message record's opcode, length, channel id, sequence, times


def _chunk_bytes(chunk) -> bytes:
    if chunk.compression == "zstd":
        return zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
    if chunk.compression == "lz4":
        import lz4.frame  # type: ignore

        return lz4.frame.decompress(chunk.data)
    if chunk.compression == "":
        return bytes(chunk.data)
    raise ValueError(f"unsupported chunk compression {chunk.compression!r}")


_TOP_HEAD = struct.Struct("<BQ")
_PARSED = {0x03: Schema, 0x04: Channel, 0x05: Message, 0x0C: Metadata}


@dataclass
class _RawChunk:
    compression: str
    data: bytes
    uncompressed_size: int


def _iter_top(path: Path, result: ScanResult | None) -> Iterator[Any]:
    """Top-level records of an MCAP file, parsing only chunks, schemas, channels, messages and
    metadata (indexes and summary records are skipped by seeking); stops at a torn record."""
    from mcap.data_stream import ReadDataStream

    result = result if result is not None else ScanResult()
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        if f.read(len(MAGIC)) != MAGIC:
            result.error = "not an MCAP file (bad magic)"
            return
        pos = len(MAGIC)
        while True:
            head = f.read(9)
            if len(head) < 9:
                result.error = None if not head else "torn record header"
                return
            op, length = _TOP_HEAD.unpack(head)
            if pos + 9 + length > size:
                result.error = f"record at offset {pos} runs past the end of the file"
                return
            if op == 0x06:
                body = f.read(length)
                start = 8 + 8 + 8 + 4
                uncompressed = int.from_bytes(body[16:24], "little")
                clen = int.from_bytes(body[start:start + 4], "little")
                compression = body[start + 4:start + 4 + clen].decode()
                rstart = start + 4 + clen + 8
                yield _RawChunk(compression, body[rstart:], uncompressed)
            elif op in _PARSED:
                body = f.read(length)
                stream = ReadDataStream(io.BytesIO(body))
                yield _PARSED[op].read(stream, length) if op == 0x05 else _PARSED[op].read(stream)
            elif op == 0x02:  # footer: the file is complete
                result.complete = True
                result.good_bytes = size
                return
            else:
                f.seek(length, os.SEEK_CUR)
            pos += 9 + length
            result.good_bytes = pos


def iter_messages(path: Path, topics: set[str] | None = None, prefixes: tuple[str, ...] = (), *,
                  metadata: dict | None = None, result: ScanResult | None = None,
                  channels: dict | None = None) -> Iterator[tuple[str, Msg]]:
    """``(topic, Msg)`` in file order (= arrival order), for complete or truncated files.

    Reads chunks itself (one decompression each), never decoding the messages of other
    channels: several times faster than the generic reader on sessions dominated by ``/imu``
    samples.  A complete file is read through its indexes (the summary's chunk indexes, then
    each chunk's message indexes point at the wanted messages; chunks without any are not even
    decompressed); anything else, or a complete file whose indexes do not account for every
    wanted message, is scanned record by record (:func:`_scan_messages`).  ``metadata`` (if
    given) is filled with the metadata records (last one wins), ``channels`` with topic →
    channel metadata of the wanted channels.  A raw pack (channel encoding
    ``rawpack.ENCODING``) gives one message per payload: its receive time as ``log_time`` and
    ``publish_time``, its first sample number mod 2**32 as ``sequence`` (what a file of one
    message per payload holds); ValueError for a malformed pack.
    """
    def want(topic: str) -> bool:
        return (topics is None and not prefixes) or bool(topics and topic in topics) or \
            bool(prefixes and topic.startswith(prefixes))

    indexed = _indexed_plan(Path(path), want) if is_complete(path) else None
    if indexed is not None:
        yield from _iter_indexed(indexed, metadata, result, channels)
    else:
        yield from _scan_messages(Path(path), want, metadata, result, channels)


def _scan_messages(path: Path, want, metadata: dict | None, result: ScanResult | None,
                   channels: dict | None) -> Iterator[tuple[str, Msg]]:
    """:func:`iter_messages` by reading every record (a ``struct`` header per record in a chunk);
    stops at a torn or corrupt record."""
    topic_of: dict[int, str] = {}
    wanted: dict[int, bool] = {}
    packed: set[int] = set()  # channels of raw packs
    for record in _iter_top(path, result):
        if isinstance(record, _RawChunk):
            try:
                data = _chunk_bytes(record)
            except Exception:  # noqa: BLE001 — a corrupt chunk: stop like a truncation
                if result is not None:
                    result.complete, result.error = False, "corrupt chunk"
                return
            view = memoryview(data)
            pos, end = 0, len(data)
            # one unpack reads a record's opcode, length and (for a message) channel id; the
            # messages of unwanted channels are passed over with nothing else done (a record
            # shorter than 2 bytes at the very end of a chunk holds no message or channel)
            last = end - 11
            while pos <= last:
                op, length, cid = _REC_HEAD.unpack_from(data, pos)
                body = pos + 9
                if op == 0x05:
                    if wanted.get(cid):
                        _, seq, log_time, publish_time = _MSG_HEAD.unpack_from(data, body)
                        if cid in packed:
                            yield from _unpacked(topic_of[cid], log_time, view[body + 22:body + length])
                        else:
                            yield topic_of[cid], Msg(log_time, publish_time, seq, bytes(view[body + 22:body + length]))
                elif op == 0x04:
                    cid = int.from_bytes(view[body:body + 2], "little")  # then schema id (u16)
                    tl = int.from_bytes(view[body + 4:body + 8], "little")
                    topic = bytes(view[body + 8:body + 8 + tl]).decode("utf-8", "replace")
                    topic_of[cid], wanted[cid] = topic, want(topic)
                    if _channel_encoding(view, body + 8 + tl) == rawpack.ENCODING:
                        packed.add(cid)
                    if channels is not None and wanted[cid]:
                        channels[topic] = _channel_metadata(view, body + 8 + tl)
                pos = body + length
        elif isinstance(record, Channel):
            topic_of[record.id], wanted[record.id] = record.topic, want(record.topic)
            if record.message_encoding == rawpack.ENCODING:
                packed.add(record.id)
            if channels is not None and wanted[record.id]:
                channels[record.topic] = dict(record.metadata)
        elif isinstance(record, Message):
            if wanted.get(record.channel_id):
                if record.channel_id in packed:
                    yield from _unpacked(topic_of[record.channel_id], record.log_time, record.data)
                else:
                    yield topic_of[record.channel_id], Msg(record.log_time, record.publish_time,
                                                           record.sequence, record.data)
        elif isinstance(record, Metadata) and metadata is not None:
            metadata[record.name] = dict(record.metadata)


# --- complete files: the summary's chunk indexes and the message indexes lead to the messages --

_STATS_HEAD = struct.Struct("<QHIIIIQQ")
_CHUNK_INDEX_HEAD = struct.Struct("<QQQQI")
_MSG_INDEX_HEAD = struct.Struct("<BQHI")
_CID_OFFSET = np.dtype([("cid", "<u2"), ("off", "<u8")])


@dataclass
class _IndexedPlan:
    buf: Any                                  # the file, memory-mapped
    topics: dict[int, str]                    # wanted channel id → topic
    channel_meta: dict[str, dict[str, str]]   # wanted topic → channel metadata
    packed: set[int]                          # wanted channel ids of raw packs
    chunks: list[tuple[int, list[int]]]       # (chunk offset, offsets of the wanted messages in it, in order)
    metadata: list[int]                       # offsets of the metadata records, in file order
    keep: Any = None                          # the open file behind ``buf``

    def close(self) -> None:
        self.buf.close()
        self.keep.close()


def _indexed_plan(path: Path, want) -> _IndexedPlan | None:
    """How to read the wanted channels of a complete file through its indexes, or None when the
    file lacks what that needs (no summary, statistics, chunk or message indexes, or messages
    of a wanted channel the indexes do not account for): then it is scanned record by record."""
    import mmap

    try:
        f = open(path, "rb")
    except OSError:
        return None
    try:
        buf = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
    except (OSError, ValueError):
        f.close()
        return None
    try:
        plan = _read_plan(buf, want)
    except (struct.error, ValueError, IndexError, UnicodeDecodeError):
        plan = None
    if plan is None:
        buf.close()
        f.close()
        return None
    plan.keep = f
    return plan


def _read_plan(buf, want) -> _IndexedPlan | None:
    size = len(buf)
    footer = size - len(MAGIC) - 29
    if footer < len(MAGIC) or buf[:len(MAGIC)] != MAGIC:
        return None
    op, length = _TOP_HEAD.unpack_from(buf, footer)
    if op != 0x02 or length != 20:
        return None
    summary_start = int.from_bytes(buf[footer + 9:footer + 17], "little")
    if not len(MAGIC) < summary_start < footer:
        return None
    topics: dict[int, str] = {}
    channel_meta: dict[str, dict[str, str]] = {}
    packed: set[int] = set()
    chunks: list[tuple[int, np.ndarray]] = []  # (chunk offset, its (channel id, message index offset) pairs)
    metadata: list[int] = []
    counts: dict[int, int] | None = None
    n_chunks = n_meta = -1
    pos = summary_start
    while pos < footer:
        op, length = _TOP_HEAD.unpack_from(buf, pos)
        body = pos + 9
        if op == 0x04:  # channel: id, schema id, topic, message encoding, metadata
            cid = int.from_bytes(buf[body:body + 2], "little")
            tl = int.from_bytes(buf[body + 4:body + 8], "little")
            topic = bytes(buf[body + 8:body + 8 + tl]).decode("utf-8")
            if want(topic):
                topics[cid] = topic
                channel_meta[topic] = _channel_metadata(memoryview(buf), body + 8 + tl)
                if _channel_encoding(memoryview(buf), body + 8 + tl) == rawpack.ENCODING:
                    packed.add(cid)
        elif op == 0x08:  # chunk index: ..., chunk offset, ..., message index offsets (channel id → offset)
            _, _, chunk_offset, _, map_len = _CHUNK_INDEX_HEAD.unpack_from(buf, body)
            chunks.append((chunk_offset, np.frombuffer(buf, dtype=_CID_OFFSET, count=map_len // 10,
                                                       offset=body + _CHUNK_INDEX_HEAD.size)))
        elif op == 0x0D:  # metadata index: offset, length, name
            metadata.append(int.from_bytes(buf[body:body + 8], "little"))
        elif op == 0x0B:  # statistics
            _, _, _, _, n_meta, n_chunks, _, _ = _STATS_HEAD.unpack_from(buf, body)
            at = body + _STATS_HEAD.size
            map_len = int.from_bytes(buf[at:at + 4], "little")
            pairs = np.frombuffer(buf, dtype=np.dtype([("cid", "<u2"), ("n", "<u8")]), count=map_len // 10, offset=at + 4)
            counts = dict(zip(pairs["cid"].tolist(), pairs["n"].tolist()))
        pos = body + length
    if counts is None or n_chunks != len(chunks) or n_meta != len(metadata):
        return None
    chunks.sort(key=lambda c: c[0])
    metadata.sort()
    plan_chunks: list[tuple[int, list[int]]] = []
    wanted = np.array(sorted(topics), dtype=np.uint16)
    if chunks and len(wanted):
        # every wanted channel's message index record, with its chunk's number
        pairs = np.concatenate([c[1] for c in chunks])
        rec_chunk = np.repeat(np.arange(len(chunks)), [len(c[1]) for c in chunks])
        mine = np.isin(pairs["cid"], wanted)
        rec_off, rec_chunk, rec_cid = pairs["off"][mine].astype(np.int64), rec_chunk[mine], pairs["cid"][mine]
        u8 = np.frombuffer(buf, dtype=np.uint8)
        if len(rec_off) and (rec_off.max() + _MSG_INDEX_HEAD.size > size
                             or (u8[rec_off] != 0x07).any() or (_gather(u8, rec_off + 9, "<u2") != rec_cid).any()):
            return None
        n = _gather(u8, rec_off + 11, "<u4").astype(np.int64) // 16  # (log time, offset) pairs per record
        found = np.bincount(rec_cid, weights=n, minlength=int(wanted.max()) + 1)
        if any(counts.get(int(cid), 0) != int(found[cid]) for cid in wanted):
            return None  # e.g. messages outside chunks, or a writer that indexes only some channels
        first = np.cumsum(n) - n
        entry = np.arange(int(n.sum())) - np.repeat(first, n)
        at = _gather(u8, np.repeat(rec_off + _MSG_INDEX_HEAD.size + 8, n) + 16 * entry, "<u8").astype(np.int64)
        in_chunk = np.repeat(rec_chunk, n)
        order = np.lexsort((at, in_chunk))   # by chunk, then by place in it (= file order)
        at, in_chunk = at[order], in_chunk[order]
        bounds = np.searchsorted(in_chunk, np.arange(len(chunks) + 1))
        at_list = at.tolist()
        plan_chunks = [(chunks[k][0], at_list[bounds[k]:bounds[k + 1]]) for k in range(len(chunks))
                       if bounds[k + 1] > bounds[k]]
    elif any(counts.get(cid, 0) for cid in topics):
        return None
    return _IndexedPlan(buf, topics, channel_meta, packed, plan_chunks, metadata)


def _gather(u8: np.ndarray, at: np.ndarray, dtype: str) -> np.ndarray:
    """The little-endian values of ``dtype`` starting at byte offsets ``at`` of ``u8``."""
    width = np.dtype(dtype).itemsize
    return np.ascontiguousarray(u8[at[:, None] + np.arange(width)]).view(dtype).reshape(len(at))


def _iter_indexed(plan: _IndexedPlan, metadata: dict | None, result: ScanResult | None,
                  channels: dict | None) -> Iterator[tuple[str, Msg]]:
    from mcap.data_stream import ReadDataStream

    buf = plan.buf
    try:
        if metadata is not None:
            for off in plan.metadata:
                op, length = _TOP_HEAD.unpack_from(buf, off)
                record = Metadata.read(ReadDataStream(io.BytesIO(buf[off + 9:off + 9 + length])))
                metadata[record.name] = dict(record.metadata)
        if channels is not None:
            channels.update(plan.channel_meta)
        topics, packed = plan.topics, plan.packed
        unzstd = zstandard.ZstdDecompressor()
        for chunk_offset, offsets in plan.chunks:
            _, length = _TOP_HEAD.unpack_from(buf, chunk_offset)
            body = chunk_offset + 9
            uncompressed = int.from_bytes(buf[body + 16:body + 24], "little")
            clen = int.from_bytes(buf[body + 28:body + 32], "little")
            compression = bytes(buf[body + 32:body + 32 + clen]).decode()
            start = body + 32 + clen + 8
            if compression == "zstd":
                with memoryview(buf) as whole, whole[start:body + length] as compressed:
                    data = unzstd.decompress(compressed, max_output_size=uncompressed)
            else:
                data = _chunk_bytes(_RawChunk(compression, buf[start:body + length], uncompressed))
            view = memoryview(data)
            for pos in offsets:
                _, length, cid, seq, log_time, publish_time = _MSG_FULL.unpack_from(data, pos)
                if cid in packed:
                    yield from _unpacked(topics[cid], log_time, view[pos + 31:pos + 9 + length])
                else:
                    yield topics[cid], Msg(log_time, publish_time, seq, bytes(view[pos + 31:pos + 9 + length]))
        if result is not None:
            result.complete, result.error, result.good_bytes = True, None, len(buf)
    finally:
        plan.close()


def _channel_encoding(view: memoryview, pos: int) -> str:
    """The message encoding of a channel record, which starts at ``pos``."""
    n = int.from_bytes(view[pos:pos + 4], "little")
    return bytes(view[pos + 4:pos + 4 + n]).decode("utf-8", "replace")


def _channel_metadata(view: memoryview, pos: int) -> dict[str, str]:
    """The metadata map of a channel record whose message encoding starts at ``pos``."""
    def text(at: int) -> tuple[str, int]:
        n = int.from_bytes(view[at:at + 4], "little")
        return bytes(view[at + 4:at + 4 + n]).decode("utf-8", "replace"), at + 4 + n

    _, pos = text(pos)  # message encoding
    end = pos + 4 + int.from_bytes(view[pos:pos + 4], "little")
    pos += 4
    out = {}
    while pos < end:
        key, pos = text(pos)
        out[key], pos = text(pos)
    return out


TIME_ORDER_HORIZON_NS = 3_000_000_000  # > rawpack.MAX_WINDOW_NS + a flush interval + the queue's latency


def in_time_order(messages, horizon_ns: int = TIME_ORDER_HORIZON_NS) -> Iterator[tuple[str, Msg]]:
    """``(topic, Msg)`` of ``messages`` (file order) by ``log_time``, holding at most
    ``horizon_ns`` of messages back.

    A file holds its messages in the order they were written: a raw pack lands when its window
    is over, so one segment's payloads of the last ≤ 0.25 s come after another's later ones.
    Messages are released once one more than ``horizon_ns`` newer was read (and all at the end);
    each topic keeps its own order (a message whose time goes back within its topic stays after
    its predecessor), ties keep file order.
    """
    import heapq

    heap: list = []
    last: dict[str, int] = {}
    newest = None
    for n, (topic, msg) in enumerate(messages):
        key = max(msg.log_time, last.get(topic, msg.log_time))
        last[topic] = key
        heapq.heappush(heap, (key, n, topic, msg))
        newest = key if newest is None or key > newest else newest
        while heap[0][0] <= newest - horizon_ns:
            _, _, t, m = heapq.heappop(heap)
            yield t, m
    while heap:
        _, _, t, m = heapq.heappop(heap)
        yield t, m


def read_metadata(path: Path) -> dict[str, dict[str, str]]:
    """Metadata name → record; when a name was written several times the last one wins."""
    out: dict[str, dict[str, str]] = {}
    for record in _iter_top(Path(path), None):
        if isinstance(record, Metadata):
            out[record.name] = dict(record.metadata)
    return out
