"""A lean MCAP writer (chunked, zstd, indexed) for the recorder's hot loop.

Same file format and the same calls as ``mcap.writer.Writer`` (start, register_schema,
register_channel, add_message, add_metadata, flush, finish), written for speed: a message is one
``struct.pack`` into a ``bytearray`` and one packed index entry, about 6× cheaper than the
generic writer (offline writers may compress chunks in a worker thread: ``compress_in_thread``), which matters at tens of thousands of samples per second.  Files are read by the
``mcap`` package (every test reads them with it).  It writes no attachments and no CRCs (a CRC of
0 means "not computed" in the MCAP spec).  It must never be used from two threads at once (its own compression worker aside).

Many messages of one channel whose data have one length (fixed-width JSON rows, see
``server.session.numbers``) are added at once with :func:`message_block` + :meth:`LeanWriter.add_block`:
the records are one numpy buffer (header fields through a structured view), appended to the chunk
with one copy, and their index entries are built with numpy, so no Python object per message.
"""

from __future__ import annotations

import struct
from typing import IO, Mapping

import numpy as np
import zstandard

MAGIC = b"\x89MCAP0\r\n"

OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
OP_MESSAGE_INDEX, OP_CHUNK_INDEX, OP_STATISTICS, OP_METADATA = 0x07, 0x08, 0x0B, 0x0C
OP_METADATA_INDEX, OP_SUMMARY_OFFSET, OP_DATA_END = 0x0D, 0x0E, 0x0F

_MSG = struct.Struct("<BQHIQQ")     # opcode, length, channel id, sequence, log time, publish time
_IDX = struct.Struct("<QQ")         # log time, offset in the chunk
_REC = struct.Struct("<BQ")         # opcode, length


def _str(s: str) -> bytes:
    b = s.encode()
    return struct.pack("<I", len(b)) + b


def _map_str(m: Mapping[str, str]) -> bytes:
    body = b"".join(_str(k) + _str(v) for k, v in m.items())
    return struct.pack("<I", len(body)) + body


MESSAGE_HEADER = _MSG.size  # 31 bytes before a message's data


def message_block(n: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """A buffer for ``n`` message records of ``width`` data bytes each: ``(buffer, data view)``.

    Fill the data view (``(n, width)`` uint8), then hand the buffer to :meth:`LeanWriter.add_block`.
    """
    buf = np.empty((n, MESSAGE_HEADER + width), np.uint8)
    return buf, buf[:, MESSAGE_HEADER:]


def _block_dtype(width: int) -> np.dtype:
    return np.dtype({"names": ["op", "len", "ch", "seq", "log", "pub"],
                     "formats": ["u1", "<u8", "<u2", "<u4", "<u8", "<u8"],
                     "offsets": [0, 1, 9, 11, 15, 23], "itemsize": MESSAGE_HEADER + width})


def _head_dtype() -> np.dtype:
    """The 31 header bytes of a message record, packed."""
    return np.dtype({"names": ["op", "len", "ch", "seq", "log", "pub"],
                     "formats": ["u1", "<u8", "<u2", "<u4", "<u8", "<u8"],
                     "offsets": [0, 1, 9, 11, 15, 23], "itemsize": MESSAGE_HEADER})


def _record(op: int, body: bytes) -> bytes:
    return _REC.pack(op, len(body)) + body


class LeanWriter:
    """Writes MCAP to a binary stream; ``chunk_size`` bytes (uncompressed) per chunk."""

    def __init__(self, stream: IO[bytes], chunk_size: int = 64 * 1024, zstd_level: int = 3,
                 compress_in_thread: bool = False, zstd_params: Mapping[str, int] | None = None):
        self._out = stream
        # compress_in_thread: chunks are compressed by one worker thread (zstandard releases the
        # GIL) while the caller fills the next one; written in order when done (offline writes)
        self._pool = None
        self._pending: list = []
        if compress_in_thread:
            from concurrent.futures import ThreadPoolExecutor

            self._pool = ThreadPoolExecutor(1, thread_name_prefix="mcap-zstd")
        self._pos = 0
        self._chunk_size = int(chunk_size)
        # zstd_params: zstandard.ZstdCompressionParameters fields overriding those of zstd_level
        self._zstd = zstandard.ZstdCompressor(level=zstd_level) if not zstd_params else zstandard.ZstdCompressor(
            compression_params=zstandard.ZstdCompressionParameters.from_level(zstd_level, **zstd_params))
        self._schemas: dict[int, bytes] = {}    # id → record
        self._channels: dict[int, bytes] = {}
        self._chunk = bytearray()
        self._chunk_msgs = 0
        self._chunk_start = self._chunk_end = 0
        self._chunk_index_entries: dict[int, bytearray] = {}
        self._chunk_indexes: list[bytes] = []
        self._metadata_indexes: list[bytes] = []
        self._message_count = 0
        self._channel_counts: dict[int, int] = {}
        self._start = self._end = 0
        self._metadata_count = 0
        self._chunk_count = 0

    # -- low level ---------------------------------------------------------------------------
    def _write(self, data: bytes) -> None:
        self._out.write(data)
        self._pos += len(data)

    # -- API (as mcap.writer.Writer) ---------------------------------------------------------
    def start(self, profile: str = "", library: str = "") -> None:
        self._write(MAGIC)
        self._write(_record(OP_HEADER, _str(profile) + _str(library)))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        sid = len(self._schemas) + 1
        rec = _record(OP_SCHEMA, struct.pack("<H", sid) + _str(name) + _str(encoding)
                      + struct.pack("<I", len(data)) + bytes(data))
        self._schemas[sid] = rec
        self._chunk += rec
        return sid

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: Mapping[str, str] | None = None) -> int:
        cid = len(self._channels) + 1
        rec = _record(OP_CHANNEL, struct.pack("<HH", cid, schema_id) + _str(topic) + _str(message_encoding)
                      + _map_str(metadata or {}))
        self._channels[cid] = rec
        self._chunk += rec
        return cid

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int,
                    sequence: int = 0) -> None:
        chunk = self._chunk
        entries = self._chunk_index_entries.get(channel_id)
        if entries is None:
            entries = self._chunk_index_entries[channel_id] = bytearray()
        entries += _IDX.pack(log_time, len(chunk))
        chunk += _MSG.pack(OP_MESSAGE, 22 + len(data), channel_id, sequence, log_time, publish_time)
        chunk += data
        if self._chunk_msgs == 0:
            self._chunk_start = self._chunk_end = log_time
        elif log_time < self._chunk_start:
            self._chunk_start = log_time
        elif log_time > self._chunk_end:
            self._chunk_end = log_time
        self._chunk_msgs += 1
        self._channel_counts[channel_id] = self._channel_counts.get(channel_id, 0) + 1
        if len(chunk) > self._chunk_size:
            self._finish_chunk()

    def add_messages(self, channel_ids, log_times, publish_times, sequences, datas) -> None:
        """Add many messages of any channels and lengths, in the given order (a copy of recorded
        messages): the records of ``datas`` (bytes) with one header array, index entries with
        numpy, split across chunks so a chunk stays near ``chunk_size``."""
        n = len(datas)
        if n == 0:
            return
        cids = np.asarray(channel_ids, dtype=np.int64).reshape(n)
        log = np.asarray(log_times, dtype=np.uint64).reshape(n)
        head = np.empty(n, _head_dtype())
        lengths = np.fromiter(map(len, datas), dtype=np.int64, count=n)
        head["op"] = OP_MESSAGE
        head["len"] = lengths + 22
        head["ch"] = cids
        head["seq"] = np.asarray(sequences, dtype=np.int64).reshape(n) & 0xFFFFFFFF
        head["log"] = log
        head["pub"] = np.asarray(publish_times, dtype=np.uint64).reshape(n)
        heads = head.tobytes()
        size = lengths + MESSAGE_HEADER
        ends = np.cumsum(size)
        starts = ends - size
        i = 0
        while i < n:
            chunk = self._chunk
            room = self._chunk_size - len(chunk)
            j = min(n, max(i + 1, int(np.searchsorted(ends, starts[i] + room, side="right"))))
            parts: list = [None] * (2 * (j - i))
            parts[0::2] = [heads[k:k + MESSAGE_HEADER] for k in range(i * MESSAGE_HEADER, j * MESSAGE_HEADER, MESSAGE_HEADER)]
            parts[1::2] = datas[i:j]
            offsets = (starts[i:j] - starts[i] + len(chunk)).astype(np.uint64)
            chunk += b"".join(parts)
            c, lg = cids[i:j], log[i:j]
            for cid in np.flatnonzero(np.bincount(c)).tolist():  # (np.unique imports numpy.ma: 12 ms)
                sel = c == cid
                idx = np.empty((int(sel.sum()), 2), "<u8")
                idx[:, 0], idx[:, 1] = lg[sel], offsets[sel]
                entries = self._chunk_index_entries.get(cid)
                if entries is None:
                    entries = self._chunk_index_entries[cid] = bytearray()
                entries += idx.tobytes()
                self._channel_counts[cid] = self._channel_counts.get(cid, 0) + len(idx)
            lo, hi = int(lg.min()), int(lg.max())
            if self._chunk_msgs == 0:
                self._chunk_start, self._chunk_end = lo, hi
            else:
                self._chunk_start, self._chunk_end = min(self._chunk_start, lo), max(self._chunk_end, hi)
            self._chunk_msgs += j - i
            if len(chunk) >= self._chunk_size:
                self._finish_chunk()
            i = j

    def add_block(self, channel_id: int, buf: np.ndarray, log_times, publish_times=None,
                  sequences=None) -> None:
        """Add ``len(buf)`` messages of one channel from a :func:`message_block` buffer.

        ``log_times`` (ns, ≥ 0) one per message, in time order within the channel; ``publish_times``
        default to them; ``sequences`` (mod 2**32) default to 0.  The block is split across chunks
        so a chunk stays near ``chunk_size``.
        """
        n, rec_size = buf.shape
        if n == 0:
            return
        if rec_size <= MESSAGE_HEADER:
            raise ValueError("a message block needs at least one data byte per message")
        log = np.asarray(log_times, dtype=np.uint64).reshape(n)
        head = buf.view(_block_dtype(rec_size - MESSAGE_HEADER)).reshape(n)
        head["op"] = OP_MESSAGE
        head["len"] = rec_size - 9
        head["ch"] = channel_id
        head["seq"] = 0 if sequences is None else (np.asarray(sequences, dtype=np.int64) & 0xFFFFFFFF)
        head["log"] = log
        head["pub"] = log if publish_times is None else np.asarray(publish_times, dtype=np.uint64)
        i = 0
        while i < n:
            room = max(1, (self._chunk_size - len(self._chunk)) // rec_size)
            j = min(n, i + room)
            chunk = self._chunk
            entries = self._chunk_index_entries.get(channel_id)
            if entries is None:
                entries = self._chunk_index_entries[channel_id] = bytearray()
            idx = np.empty((j - i, 2), "<u8")
            idx[:, 0] = log[i:j]
            idx[:, 1] = np.arange(len(chunk), len(chunk) + (j - i) * rec_size, rec_size, dtype=np.uint64)
            entries += idx.tobytes()
            chunk += buf[i:j].data
            lo, hi = int(log[i:j].min()), int(log[i:j].max())
            if self._chunk_msgs == 0:
                self._chunk_start, self._chunk_end = lo, hi
            else:
                self._chunk_start, self._chunk_end = min(self._chunk_start, lo), max(self._chunk_end, hi)
            self._chunk_msgs += j - i
            self._channel_counts[channel_id] = self._channel_counts.get(channel_id, 0) + (j - i)
            if len(chunk) >= self._chunk_size:
                self._finish_chunk()
            i = j

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        self._drain()
        rec = _record(OP_METADATA, _str(name) + _map_str(data))
        offset = self._pos
        self._write(rec)
        self._metadata_indexes.append(_record(OP_METADATA_INDEX, struct.pack("<QQ", offset, len(rec)) + _str(name)))
        self._metadata_count += 1

    def flush(self) -> None:
        """Close the open chunk and flush the stream (no fsync)."""
        self._finish_chunk()
        self._drain()
        self._out.flush()

    def finish(self) -> None:
        """Write the summary and footer (does not close the stream)."""
        self._finish_chunk()
        self._drain()
        self.close_worker()
        self._write(_record(OP_DATA_END, struct.pack("<I", 0)))
        summary_start = self._pos
        offsets = []

        def group(op: int, records: list[bytes]) -> None:
            if not records:
                return
            start = self._pos
            for r in records:
                self._write(r)
            offsets.append(_record(OP_SUMMARY_OFFSET, struct.pack("<BQQ", op, start, self._pos - start)))

        group(OP_SCHEMA, list(self._schemas.values()))
        group(OP_CHANNEL, list(self._channels.values()))
        counts = b"".join(struct.pack("<HQ", cid, n) for cid, n in self._channel_counts.items())
        stats = struct.pack("<QHIIIIQQ", self._message_count, len(self._schemas), len(self._channels), 0,
                            self._metadata_count, self._chunk_count, self._start, self._end)
        group(OP_STATISTICS, [_record(OP_STATISTICS, stats + struct.pack("<I", len(counts)) + counts)])
        group(OP_CHUNK_INDEX, self._chunk_indexes)
        group(OP_METADATA_INDEX, self._metadata_indexes)
        offset_start = self._pos
        for r in offsets:
            self._write(r)
        self._write(_record(OP_FOOTER, struct.pack("<QQI", summary_start, offset_start, 0)))
        self._write(MAGIC)
        self._out.flush()

    # -- chunks ------------------------------------------------------------------------------
    def _finish_chunk(self) -> None:
        if self._chunk_msgs == 0:
            return  # schema/channel records wait for the chunk of their first message
        raw, start, end, entries = self._chunk, self._chunk_start, self._chunk_end, self._chunk_index_entries
        if self._message_count == 0:
            self._start, self._end = start, end
        else:
            self._start, self._end = min(self._start, start), max(self._end, end)
        self._message_count += self._chunk_msgs
        self._chunk_count += 1
        self._chunk = bytearray()  # the old one is never touched again: a worker may read it
        self._chunk_msgs = 0
        self._chunk_index_entries = {}
        if self._pool is None:
            self._write_chunk(raw, self._zstd.compress(raw), start, end, entries)
            return
        while len(self._pending) >= 2:  # bounded: at most two chunks waiting to be written
            self._write_pending(self._pending.pop(0))
        self._pending.append((raw, self._pool.submit(self._zstd.compress, raw), start, end, entries))

    def _write_pending(self, item) -> None:
        raw, future, start, end, entries = item
        self._write_chunk(raw, future.result(), start, end, entries)

    def _drain(self) -> None:
        """Write every chunk still being compressed (in order) before anything else is written."""
        while self._pending:
            self._write_pending(self._pending.pop(0))

    def _write_chunk(self, raw, compressed: bytes, start: int, end: int, entries: dict[int, bytearray]) -> None:
        body = (struct.pack("<QQQI", start, end, len(raw), 0) + _str("zstd")
                + struct.pack("<Q", len(compressed)))
        chunk_offset = self._pos
        head = _REC.pack(OP_CHUNK, len(body) + len(compressed))
        self._write(head + body)
        self._write(compressed)
        chunk_length = self._pos - chunk_offset
        index_offsets = []
        index_start = self._pos
        for cid, ent in entries.items():
            index_offsets.append(struct.pack("<HQ", cid, self._pos))
            self._write(_record(OP_MESSAGE_INDEX, struct.pack("<HI", cid, len(ent)) + bytes(ent)))
        offsets_map = b"".join(index_offsets)
        self._chunk_indexes.append(_record(OP_CHUNK_INDEX, struct.pack("<QQQQ", start, end, chunk_offset, chunk_length)
                                           + struct.pack("<I", len(offsets_map)) + offsets_map
                                           + struct.pack("<Q", self._pos - index_start) + _str("zstd")
                                           + struct.pack("<QQ", len(compressed), len(raw))))

    def close_worker(self) -> None:
        """Stop the compression thread (after :meth:`finish`, or to abandon the file)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
            self._pending = []
