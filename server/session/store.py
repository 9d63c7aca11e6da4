"""The sessions directory: paths of session ids, session info, listing, recover and relabel.

Works on files the recorder (``server.session.recorder``) finished, on files still being written
and on files a crash left without a summary ("truncated").  Session info is read once per file
version (:class:`FileVersionCache`: a finished file's summary, a truncated file's records) and
served from that cache after; the recorder describes the files it is writing itself, so
:func:`list_sessions` skips them and never rescans a growing file.  ``relabel`` and ``recover`` write a complete new file and
only then replace or place it; nothing modifies a file in place.  Loading a session's data for
offline work is ``server.session.load``.  This module must never talk to zenoh or import the API.
"""

from __future__ import annotations

import os
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from mcap.records import Attachment, Channel, Chunk, Header, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer

from server.interface import SessionInfo, SessionLabels, UnknownSession
from server.session import layout
from server.session.ids import valid_session_id
from server.session.reader import ScanResult, is_complete, iter_records
from server.session.writer import writer_version

# ------------------------------------------------------------------------------------------
# Paths and ids
# ------------------------------------------------------------------------------------------

def session_path(sessions_dir: Path, session_id: str) -> Path:
    """The file of ``session_id`` inside ``sessions_dir``; UnknownSession for anything else."""
    if not valid_session_id(session_id):
        raise UnknownSession(f"invalid session id {session_id!r}")
    root = Path(sessions_dir).resolve()
    path = (root / f"{session_id}.mcap").resolve()
    if path.parent != root or not path.is_file():
        raise UnknownSession(f"no session {session_id!r} in {sessions_dir}")
    return path


# ------------------------------------------------------------------------------------------
# Session info (cached by file size and mtime)
# ------------------------------------------------------------------------------------------

class FileVersionCache:
    """Values computed from a file, kept per file version (size, mtime); thread-safe.

    ``computed`` counts the values computed (each one a read of the file);
    :meth:`forget_others` drops the files no longer listed.
    """

    def __init__(self) -> None:
        self._values: dict[Path, tuple[tuple[int, int], Any]] = {}
        self._lock = threading.Lock()
        self.computed = 0

    def get(self, path: Path, compute):
        """The cached value for this version of ``path``, else ``compute(path, size)`` stored."""
        path = Path(path)
        st = path.stat()
        key = (st.st_size, st.st_mtime_ns)
        with self._lock:
            hit = self._values.get(path)
            if hit and hit[0] == key:
                return hit[1]
            self.computed += 1
        value = compute(path, st.st_size)
        with self._lock:
            self._values[path] = (key, value)
        return value

    @staticmethod
    def version(path: Path) -> tuple[int, int]:
        """The version of ``path`` now: (size, mtime in ns)."""
        st = Path(path).stat()
        return (st.st_size, st.st_mtime_ns)

    def peek(self, path: Path, version: tuple[int, int]) -> tuple[bool, Any]:
        """``(True, value)`` when a value of this version of ``path`` is cached, else ``(False, None)``."""
        with self._lock:
            hit = self._values.get(Path(path))
        return (True, hit[1]) if hit and hit[0] == version else (False, None)

    def put(self, path: Path, version: tuple[int, int], value: Any) -> None:
        """Keep ``value`` for that version of ``path`` (computed elsewhere)."""
        with self._lock:
            self._values[Path(path)] = (version, value)

    def forget_others(self, directory: Path, keep) -> None:
        """Drop the entries of files in ``directory`` that are not in ``keep`` (deleted ones)."""
        directory = Path(directory)
        parents = {directory, directory.resolve()}
        names = {Path(p).name for p in keep}
        with self._lock:
            for path in [p for p in self._values if p.parent in parents and p.name not in names]:
                del self._values[path]


_info_cache = FileVersionCache()


def read_session_info(path: Path) -> SessionInfo:
    """The info of a session file, read once per file version (then from the cache)."""
    return _info_cache.get(path, _scan_info).model_copy(deep=True)


def remember_info(path: Path, info: SessionInfo) -> None:
    """Keep ``info`` as the info of the current version of ``path`` (what the recorder knows of
    a file it has just finished: no read of it needed)."""
    path = Path(path)
    _info_cache.put(path, _info_cache.version(path), info.model_copy(deep=True))


def info_reads() -> int:
    """How many times a session file has been read for its info (cache misses) in this process."""
    return _info_cache.computed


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
    session = meta.get(layout.META_SESSION, {})
    stem = path.stem
    suit = session.get("suit") or stem.rsplit("_", 1)[0]
    try:
        t0 = int(session["start_time_ns"])
    except (KeyError, ValueError):
        t0 = start_ns if start_ns is not None else int(path.stat().st_mtime * 1e9)
    labels = meta.get(layout.META_LABELS, {})
    segments = sorted({t.split("/", 2)[2] for t in topics.values() if t.startswith("/raw/")})
    messages = sum(counts.values())
    if any(t.startswith("/imu/") for t in topics.values()):
        raw_samples = sum(n for cid, n in counts.items() if topics.get(cid, "").startswith("/imu/"))
    elif "raw_samples" in session:
        raw_samples = int(session["raw_samples"])
    else:  # a layout without per-sample messages: the batches' own counts
        raw_samples = _raw_sample_count(path)
    return SessionInfo(
        id=stem, suit=suit, state="finished" if complete else "truncated", start_time=t0 / 1e9,
        end_time=None if end_ns is None else end_ns / 1e9,
        duration_s=0.0 if end_ns is None else max(0.0, (end_ns - t0) / 1e9),
        size_bytes=size, messages=messages, raw_samples=raw_samples, segments=segments,
        labels=SessionLabels(**{k: labels.get(k) for k in layout.LABEL_KEYS}),
        error=None if complete else "no summary (recording interrupted): run `bodycap sessions recover`",
    )


def _raw_sample_count(path: Path) -> int:
    """Samples in the ``/raw`` wire batches of a file (each batch header's count)."""
    from server.protocol import wire
    from server.session.reader import iter_messages

    total = 0
    for _topic, msg in iter_messages(path, prefixes=("/raw/",)):
        if len(msg.data) >= wire.HEADER_SIZE:
            total += wire.HEADER.unpack_from(msg.data, 0)[3]
    return total


def list_sessions(sessions_dir: Path, skip: set[str] | frozenset[str] = frozenset()) -> list[SessionInfo]:
    """Every ``*.mcap`` in the directory whose stem is a valid id, newest first; unreadable ones
    listed as such.  Ids in ``skip`` (sessions being written, which the recorder describes
    itself) are not opened at all; every other file is read once per version
    (:func:`read_session_info`)."""
    d = Path(sessions_dir)
    if not d.is_dir():
        return []
    out = []
    seen = []
    for path in d.glob("*.mcap"):
        if not valid_session_id(path.stem):
            continue
        seen.append(path)  # skipped ones too: a finished session's info may just have been cached
        if path.stem in skip:
            continue
        try:
            out.append(read_session_info(path))
        except FileNotFoundError:  # removed while listing
            continue
        except Exception:  # noqa: BLE001 — e.g. not an MCAP file at all; listed as unreadable
            try:
                st = path.stat()
            except OSError:
                continue
            out.append(SessionInfo(id=path.stem, suit=path.stem.rsplit("_", 1)[0], state="truncated",
                                   start_time=st.st_mtime, size_bytes=st.st_size,
                                   error="not a readable MCAP file"))
    _info_cache.forget_others(d, seen)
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
                    profile = record.profile if isinstance(record, Header) else layout.PROFILE
                    writer.start(profile=profile, library=f"bodycap {writer_version()} (copy)")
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
    clean = {k: str(v) for k, v in labels.items() if k in layout.LABEL_KEYS and v is not None}
    copy_session(path, tmp, metadata_override={layout.META_LABELS: clean})
    os.replace(tmp, path)
