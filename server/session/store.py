"""Reading the sessions directory: list, inspect, relabel, recover and load session files.

Works on files the recorder (``server.session.recorder``) finished, on files still being written and on
files a crash left without a summary ("truncated").  Reading never modifies a file in place:
``relabel`` and ``recover`` write a complete new file and only then replace or place it.
This module must never talk to zenoh or import the API.
"""

from __future__ import annotations

import io
import json
import os
import struct
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Mapping, NamedTuple

import numpy as np
import zstandard
from mcap.records import Attachment, Channel, Chunk, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from server.session import layout as fmt
from server.interface import SessionInfo, SessionLabels, UnknownSession

MAGIC = b"\x89MCAP0\r\n"


# ------------------------------------------------------------------------------------------
# Paths and ids
# ------------------------------------------------------------------------------------------

def session_path(sessions_dir: Path, session_id: str) -> Path:
    """The file of ``session_id`` inside ``sessions_dir``; UnknownSession for anything else."""
    if not fmt.valid_session_id(session_id):
        raise UnknownSession(f"invalid session id {session_id!r}")
    root = Path(sessions_dir).resolve()
    path = (root / f"{session_id}.mcap").resolve()
    if path.parent != root or not path.is_file():
        raise UnknownSession(f"no session {session_id!r} in {sessions_dir}")
    return path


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
    channel metadata of the wanted channels.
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
                        yield topic_of[cid], Msg(log_time, publish_time, seq, bytes(view[body + 22:body + length]))
                elif op == 0x04:
                    cid = int.from_bytes(view[body:body + 2], "little")  # then schema id (u16)
                    tl = int.from_bytes(view[body + 4:body + 8], "little")
                    topic = bytes(view[body + 8:body + 8 + tl]).decode("utf-8", "replace")
                    topic_of[cid], wanted[cid] = topic, want(topic)
                    if channels is not None and wanted[cid]:
                        channels[topic] = _channel_metadata(view, body + 8 + tl)
                pos = body + length
        elif isinstance(record, Channel):
            topic_of[record.id], wanted[record.id] = record.topic, want(record.topic)
            if channels is not None and wanted[record.id]:
                channels[record.topic] = dict(record.metadata)
        elif isinstance(record, Message):
            if wanted.get(record.channel_id):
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
    return _IndexedPlan(buf, topics, channel_meta, plan_chunks, metadata)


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
        topics = plan.topics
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
                yield topics[cid], Msg(log_time, publish_time, seq, bytes(view[pos + 31:pos + 9 + length]))
        if result is not None:
            result.complete, result.error, result.good_bytes = True, None, len(buf)
    finally:
        plan.close()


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


def read_metadata(path: Path) -> dict[str, dict[str, str]]:
    """Metadata name → record; when a name was written several times the last one wins."""
    out: dict[str, dict[str, str]] = {}
    for record in _iter_top(Path(path), None):
        if isinstance(record, Metadata):
            out[record.name] = dict(record.metadata)
    return out


# ------------------------------------------------------------------------------------------
# Session info (cached by file size and mtime)
# ------------------------------------------------------------------------------------------

class FileVersionCache:
    """Values computed from a file, kept per file version (size, mtime); thread-safe."""

    def __init__(self) -> None:
        self._values: dict[Path, tuple[tuple[int, int], Any]] = {}
        self._lock = threading.Lock()

    def get(self, path: Path, compute):
        """The cached value for this version of ``path``, else ``compute(path, size)`` stored."""
        path = Path(path)
        st = path.stat()
        key = (st.st_size, st.st_mtime_ns)
        with self._lock:
            hit = self._values.get(path)
            if hit and hit[0] == key:
                return hit[1]
        value = compute(path, st.st_size)
        with self._lock:
            self._values[path] = (key, value)
        return value


_info_cache = FileVersionCache()


def read_session_info(path: Path) -> SessionInfo:
    return _info_cache.get(path, _scan_info).model_copy(deep=True)


def _scan_info(path: Path, size: int) -> SessionInfo:
    complete = is_complete(path)
    meta: dict[str, dict[str, str]] = {}
    topics: dict[int, str] = {}
    counts: dict[int, int] = {}
    start_ns = end_ns = None
    result = ScanResult()
    if complete:
        from mcap.reader import make_reader

        with open(path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            for m in reader.iter_metadata():
                meta[m.name] = dict(m.metadata)
        if summary is not None:
            topics = {cid: ch.topic for cid, ch in summary.channels.items()}
            if summary.statistics is not None:
                counts = dict(summary.statistics.channel_message_counts)
                if summary.statistics.message_count:
                    start_ns = summary.statistics.message_start_time
                    end_ns = summary.statistics.message_end_time
    else:
        for record in iter_records(path, result, emit_chunks=True):
            if isinstance(record, Metadata):
                meta[record.name] = dict(record.metadata)
            elif isinstance(record, Channel):
                topics[record.id] = record.topic
            elif isinstance(record, Chunk):
                if record.message_end_time:
                    end_ns = max(end_ns or 0, record.message_end_time)
                    start_ns = record.message_start_time if start_ns is None else min(start_ns, record.message_start_time)
    session = meta.get(fmt.META_SESSION, {})
    stem = path.stem
    suit = session.get("suit") or stem.rsplit("_", 1)[0]
    try:
        t0 = int(session["start_time_ns"])
    except (KeyError, ValueError):
        t0 = start_ns if start_ns is not None else int(path.stat().st_mtime * 1e9)
    labels = meta.get(fmt.META_LABELS, {})
    segments = sorted({t.split("/", 2)[2] for t in topics.values() if t.startswith("/raw/")})
    messages = sum(counts.values())
    raw_samples = sum(n for cid, n in counts.items() if topics.get(cid, "").startswith("/imu/"))
    return SessionInfo(
        id=stem, suit=suit, state="finished" if complete else "truncated", start_time=t0 / 1e9,
        end_time=None if end_ns is None else end_ns / 1e9,
        duration_s=0.0 if end_ns is None else max(0.0, (end_ns - t0) / 1e9),
        size_bytes=size, messages=messages, raw_samples=raw_samples, segments=segments,
        labels=SessionLabels(**{k: labels.get(k) for k in fmt.LABEL_KEYS}),
        error=None if complete else "no summary (recording interrupted): run `bodycap sessions recover`",
    )


def list_sessions(sessions_dir: Path) -> list[SessionInfo]:
    """Every ``*.mcap`` in the directory whose stem is a valid id, newest first; unreadable skipped."""
    d = Path(sessions_dir)
    if not d.is_dir():
        return []
    out = []
    for path in d.glob("*.mcap"):
        if not fmt.valid_session_id(path.stem):
            continue
        try:
            out.append(read_session_info(path))
        except Exception:  # noqa: BLE001 — e.g. not an MCAP file at all; listed as unreadable
            out.append(SessionInfo(id=path.stem, suit=path.stem.rsplit("_", 1)[0], state="truncated",
                                   start_time=path.stat().st_mtime, size_bytes=path.stat().st_size,
                                   error="not a readable MCAP file"))
    return sorted(out, key=lambda i: i.start_time, reverse=True)


# ------------------------------------------------------------------------------------------
# Copy: recover and relabel
# ------------------------------------------------------------------------------------------

@dataclass
class CopyReport:
    source: str
    output: str
    source_complete: bool
    messages: int = 0
    topics: dict[str, int] = field(default_factory=dict)
    metadata: list[str] = field(default_factory=list)
    attachments: int = 0
    orphan_messages: int = 0
    bytes_lost: int = 0
    stopped_at: str | None = None

    def text(self) -> str:
        lines = [f"{self.source} → {self.output}",
                 f"  source {'complete' if self.source_complete else 'truncated'}; "
                 f"{self.messages} messages on {len(self.topics)} channels copied"
                 + (f"; {self.bytes_lost} trailing bytes not readable ({self.stopped_at})"
                    if self.bytes_lost else "")]
        for topic, n in sorted(self.topics.items()):
            lines.append(f"  {topic:32s} {n}")
        if self.orphan_messages:
            lines.append(f"  {self.orphan_messages} messages without a channel record were skipped")
        lines.append(f"  metadata: {', '.join(self.metadata) or '-'}")
        return "\n".join(lines)


def copy_session(src: Path, dst: Path, *, metadata_override: Mapping[str, Mapping[str, str]] | None = None,
                 chunk_size: int = 1024 * 1024) -> CopyReport:
    """Copy every complete record of ``src`` into a new valid, indexed file ``dst``.

    Metadata is collapsed to the last record of each name (then ``metadata_override`` merged
    in, key by key) and written after the messages.  ``dst`` must not exist.
    """
    src, dst = Path(src), Path(dst)
    result = ScanResult()
    report = CopyReport(source=str(src), output=str(dst), source_complete=False)
    meta: dict[str, dict[str, str]] = {}
    schema_map: dict[int, int] = {}
    channel_map: dict[int, int] = {}
    channel_topic: dict[int, str] = {}
    with open(dst, "xb") as out:
        writer = None
        try:
            for record in iter_records(src, result):
                if writer is None:
                    writer = Writer(out, chunk_size=chunk_size, compression=CompressionType.ZSTD)
                    profile = record.profile if isinstance(record, Header) else fmt.PROFILE
                    writer.start(profile=profile, library=f"bodycap {fmt._version()} (copy)")
                if isinstance(record, Schema):
                    if record.id not in schema_map:
                        schema_map[record.id] = writer.register_schema(record.name, record.encoding, record.data)
                elif isinstance(record, Channel):
                    if record.id not in channel_map:
                        sid = schema_map.get(record.schema_id, 0) if record.schema_id else 0
                        channel_map[record.id] = writer.register_channel(
                            record.topic, record.message_encoding, sid, dict(record.metadata))
                        channel_topic[record.id] = record.topic
                elif isinstance(record, Message):
                    cid = channel_map.get(record.channel_id)
                    if cid is None:
                        report.orphan_messages += 1
                        continue
                    writer.add_message(cid, record.log_time, record.data, record.publish_time, record.sequence)
                    topic = channel_topic[record.channel_id]
                    report.topics[topic] = report.topics.get(topic, 0) + 1
                    report.messages += 1
                elif isinstance(record, Metadata):
                    meta[record.name] = dict(record.metadata)
                elif isinstance(record, Attachment):
                    writer.add_attachment(record.create_time, record.log_time, record.name,
                                          record.media_type, record.data)
                    report.attachments += 1
            if writer is None:
                raise ValueError(f"{src} holds no readable MCAP record ({result.error or 'empty'})")
            for name, data in (metadata_override or {}).items():
                meta[name] = {**meta.get(name, {}), **dict(data)}
            for name, data in meta.items():
                writer.add_metadata(name, data)
            report.metadata = sorted(meta)
            writer.finish()
        except BaseException:
            out.close()
            dst.unlink(missing_ok=True)
            raise
    report.source_complete = result.complete
    if not result.complete:
        report.bytes_lost = max(0, src.stat().st_size - result.good_bytes)
        report.stopped_at = result.error
    return report


def default_recovered_path(src: Path) -> Path:
    src = Path(src)
    return src.with_name(f"{src.stem}.recovered.mcap")


def recover(src: Path, dst: Path | None = None) -> CopyReport:
    """Rewrite a (possibly truncated) session into a valid, indexed file with a summary."""
    src = Path(src)
    dst = default_recovered_path(src) if dst is None else Path(dst)
    if dst.exists():
        raise FileExistsError(f"{dst} exists: choose another output with -o or remove it")
    return copy_session(src, dst)


def relabel(path: Path, labels: Mapping[str, Any]) -> None:
    """Set labels of a finished session: write a new copy beside it, then replace atomically."""
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.relabel.tmp")
    tmp.unlink(missing_ok=True)
    clean = {k: str(v) for k, v in labels.items() if k in fmt.LABEL_KEYS and v is not None}
    copy_session(path, tmp, metadata_override={fmt.META_LABELS: clean})
    os.replace(tmp, path)


# ------------------------------------------------------------------------------------------
# Loading a session for offline work (replay, reprocess, analyze, export)
# ------------------------------------------------------------------------------------------

@dataclass
class SegmentData:
    """Raw samples of one segment, concatenated in arrival order."""

    t_us: np.ndarray            # (n,) node µs
    seq: np.ndarray             # (n,) sample sequence numbers
    time_s: np.ndarray          # (n,) estimated server time of each sample, s
    gyr: np.ndarray
    acc: np.ndarray
    mag: np.ndarray             # NaN rows where absent
    batches: int = 0
    bad_batches: int = 0


@dataclass
class SessionData:
    path: Path
    metadata: dict[str, dict[str, str]]
    segments: dict[str, SegmentData]
    frames: list[dict]                      # /pose JSON frames
    events: list[dict]                      # /events messages (with log time)
    orientations: dict[str, tuple[np.ndarray, np.ndarray]]  # segment → (time_s (n,), q (n,4))
    complete: bool = True
    read_error: str | None = None
    raw_messages: list | None = None        # (topic, Msg) of /raw (and /imu), with load_session(keep_raw=True)

    @property
    def suit(self) -> str:
        return self.metadata.get(fmt.META_SESSION, {}).get("suit") or self.path.stem.rsplit("_", 1)[0]

    @property
    def config(self) -> dict[str, Any]:
        return decode_meta(self.metadata.get(fmt.META_CONFIG, {}))


def decode_meta(strings: Mapping[str, str]) -> dict[str, Any]:
    """Inverse of ``session_format.meta_strings``: JSON values back to objects where they parse."""
    out: dict[str, Any] = {}
    for k, v in strings.items():
        try:
            out[k] = json.loads(v)
        except ValueError:
            out[k] = v
    return out


def load_session(path: Path, *, frames: bool = True, orientations: bool = True, keep_raw: bool = False,
                 keep_imu: bool = False) -> SessionData:
    """Read raw samples (decoded from the exact wire bytes), frames, events and orientations.

    ``keep_raw``: also keep the ``/raw`` messages themselves (and the ``/imu`` ones with
    ``keep_imu``), in file order, in ``raw_messages``: reprocessing copies them into its output
    from this one pass instead of reading the file again.
    """
    from server.protocol import wire

    path = Path(path)
    result = ScanResult()
    metadata: dict[str, dict[str, str]] = {}
    raw: dict[str, tuple[list, list]] = {}
    frame_list: list[dict] = []
    events: list[dict] = []
    ors: dict[str, list] = {}
    kept: list | None = [] if keep_raw else None
    topics = {"/events"} | ({"/pose"} if frames else set())
    prefixes = ("/raw/",) + (("/orientation/",) if orientations else ()) + (("/imu/",) if keep_raw and keep_imu else ())
    raw_of: dict[str, tuple[list, list]] = {}  # topic → its segment's (times, payloads)
    for topic, msg in iter_messages(path, topics, prefixes, metadata=metadata, result=result):
        lists = raw_of.get(topic)
        if lists is None and topic.startswith("/raw/"):
            lists = raw_of[topic] = raw.setdefault(topic[5:], ([], []))
        if lists is not None:
            lists[0].append(msg.log_time)
            lists[1].append(msg.data)
            if kept is not None:
                kept.append((topic, msg))
        elif topic.startswith("/imu/"):
            kept.append((topic, msg))  # only asked for with keep_raw and keep_imu
        elif topic == "/pose":
            frame_list.append(json.loads(msg.data))
        elif topic == "/events":
            ev = json.loads(msg.data)
            ev["log_time_ns"] = msg.log_time
            events.append(ev)
        elif topic.startswith("/orientation/"):
            m = json.loads(msg.data)
            o = m["pose"]["orientation"]
            ors.setdefault(topic[13:], []).append((msg.log_time / 1e9, o["w"], o["x"], o["y"], o["z"]))
    if frames and (not frame_list or not all(f.get("joints") for f in frame_list)):
        frame_list = _offline_frames(path, frame_list, metadata)
    segments = {seg: _segment(wire.decode_batches(payloads), times) for seg, (times, payloads) in raw.items()}
    orient = {}
    for seg, rows in ors.items():
        a = np.asarray(rows, dtype=float)
        orient[seg] = (a[:, 0], a[:, 1:5])
    return SessionData(path=path, metadata=metadata, segments=segments, frames=frame_list,
                       events=events, orientations=orient, complete=result.complete,
                       read_error=result.error, raw_messages=kept)


def _offline_frames(path: Path, frames: list[dict], metadata: Mapping[str, Mapping[str, str]]) -> list[dict]:
    """The frames of a file whose ``/pose`` frames lack joint angles or that has no ``/pose``
    (files written offline, docs/sessions.md "Files written offline"): rebuilt from
    ``/skeleton`` and ``/status`` when there is no ``/pose``, joint angles from ``/joints``.
    A second read of the file, for those channels only."""
    joint_msgs: dict[int, bytes] = {}
    skeleton: list[tuple[int, int, bytes]] = []
    status: list[tuple[int, bytes]] = []
    channels: dict[str, dict[str, str]] = {}
    topics = {"/joints"} | (set() if frames else {"/skeleton", "/status"})
    for topic, msg in iter_messages(path, topics, channels=channels):
        if topic == "/joints":
            joint_msgs[msg.sequence] = msg.data
        elif topic == "/skeleton":
            skeleton.append((msg.sequence, msg.log_time, msg.data))
        else:
            status.append((msg.sequence, msg.data))
    if not frames and skeleton:
        suit = metadata.get(fmt.META_SESSION, {}).get("suit") or path.stem.rsplit("_", 1)[0]
        frames = _frames_from_skeleton(suit, skeleton, status)
    if joint_msgs:
        _joints_into_frames(frames, joint_msgs, channels.get("/joints", {}))
    return frames


def _frames_from_skeleton(suit: str, skeleton: list[tuple[int, int, bytes]], status: list[tuple[int, bytes]]) -> list[dict]:
    """Frames (the ``/pose`` documents, without joints) from ``/skeleton`` transforms — each
    segment's world orientation and position composed down its parents' chain — and the
    statuses of ``/status`` (a segment without one: ``uncalibrated``)."""
    from estimators import quaternion as quat

    skeleton.sort(key=lambda m: m[0])
    status_seq = sorted((seq, json.loads(data).get("segments") or {}) for seq, data in status)
    frames: list[dict] = []
    # consecutive frames with the same transform tree are composed together
    k = 0
    while k < len(skeleton):
        docs = []
        tree = None
        while k < len(skeleton):
            tf = json.loads(skeleton[k][2]).get("transforms") or []
            key = tuple((t["parent_frame_id"], t["child_frame_id"]) for t in tf)
            if tree is not None and key != tree:
                break
            tree = key
            docs.append((skeleton[k][0], skeleton[k][1], tf))
            k += 1
        n, names = len(docs), [c for _, c in tree]
        rot = np.array([[[_num(t["rotation"][a]) for a in "wxyz"] for t in tf] for _, _, tf in docs]).reshape(n, len(names), 4)
        tr = np.array([[[_num(t["translation"][a]) for a in "xyz"] for t in tf] for _, _, tf in docs]).reshape(n, len(names), 3)
        q, pos = np.empty_like(rot), np.empty_like(tr)
        done: dict[str, int] = {}
        parents = {c: p for p, c in tree}
        while len(done) < len(names):  # parents before children
            progress = False
            for i, name in enumerate(names):
                if name in done:
                    continue
                parent = parents[name]
                if parent not in parents:  # hangs from the world frame
                    q[:, i], pos[:, i] = rot[:, i], tr[:, i]
                elif parent in done:
                    j = done[parent]
                    q[:, i] = quat.multiply(q[:, j], rot[:, i])
                    pos[:, i] = pos[:, j] + quat.rotate(q[:, j], tr[:, i])
                else:
                    continue
                done[name] = i
                progress = True
            if not progress:  # a cycle: cannot happen in files written here
                raise ValueError("the /skeleton transforms do not form a tree")
        q_list, p_list = q.tolist(), pos.tolist()
        at = np.searchsorted([s for s, _ in status_seq], [d[0] for d in docs], side="right") - 1
        for f, (seq, log_ns, _) in enumerate(docs):
            st = status_seq[at[f]][1] if at[f] >= 0 else {}
            frames.append({"suit": suit, "seq": seq, "time": log_ns / 1e9, "segments": {
                name: {"orientation": _nulls(q_list[f][i]), "position": _nulls(p_list[f][i]),
                       "status": st.get(name, "uncalibrated")} for i, name in enumerate(names)}, "joints": {}})
    return frames


def _num(v) -> float:
    return float("nan") if v is None else float(v)


def _nulls(values: list[float]) -> list:
    return [v if v == v else None for v in values]


def _joints_into_frames(frames: list[dict], joint_msgs: Mapping[int, bytes], channel_meta: Mapping[str, str]) -> None:
    """Give each ``/pose`` frame without joint angles those of the ``/joints`` message of its
    ``seq``, with each joint's convention from the message or else the channel's ``conventions``
    metadata (files written offline keep both out of the messages, docs/sessions.md)."""
    try:
        conventions = json.loads(channel_meta.get("conventions", "{}"))
    except ValueError:
        conventions = {}
    if not isinstance(conventions, dict):
        conventions = {}
    for frame in frames:
        if frame.get("joints"):
            continue
        seq = frame.get("seq")
        data = joint_msgs.get(seq & 0xFFFFFFFF) if isinstance(seq, int) else None
        if data is None:
            continue
        joints = json.loads(data).get("joints") or {}
        for name, joint in joints.items():
            joint.setdefault("convention", str(conventions.get(name, "")))
        frame["joints"] = {name: {"convention": j["convention"], "names": j.get("names", []),
                                  "degrees": j.get("degrees", [])} for name, j in joints.items()}


def _segment(dec, recv_ns: list[int]) -> SegmentData:
    """One segment's samples from its decoded payloads (``wire.decode_batches``) and their
    receive times; a payload that did not decode is counted in ``bad_batches`` (never expected
    for recorded data)."""
    n = dec.counts[dec.good]
    if len(dec.t_us):
        # server time of a sample: its batch's receive time minus how much earlier than the
        # batch's last sample it was taken (node clock)
        last = np.cumsum(dec.counts) - 1
        last_t = np.repeat(dec.t_us[last[dec.good & (dec.counts > 0)]], n[n > 0])
        recv = np.repeat(np.asarray(recv_ns, dtype=np.int64)[dec.good & (dec.counts > 0)], n[n > 0])
        time_s = (recv - (last_t - dec.t_us) * 1000) / 1e9
    else:
        time_s = np.zeros(0)
    return SegmentData(dec.t_us, dec.sample_seq, time_s, dec.gyr, dec.acc, dec.mag, int(dec.good.sum()),
                       len(dec.errors))
