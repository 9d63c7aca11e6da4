"""The session recorder: every raw sample, orientation, frame and event of every suit to MCAP.

The runtime calls :class:`Recorder` from its hot threads (zenoh callbacks, the filter worker,
the frame thread).  Those calls only put a tuple on a queue and return: the recorder must never
block its caller, never raise into it and never slow it.  One writer thread owns every open
file (``server.session.writer.SessionWriter``), flushes each at least every
``flush_interval_s`` (0.2 s by default: a SIGKILL then loses at most about that much, plus the
queue's latency; docs/reliability.md, "Crash") and closes a suit's session
after ``idle_timeout_s`` without raw data.

Session life:

- **Automatic start.** A suit's data is held (``server.session.gate.StartGate``, bounded) until
  the suit has streamed for ``min_stream_s`` (receive time of its first to its latest raw
  batch) with at least ``min_stream_rate_hz`` samples per second on average; then its file
  opens and the held data is written first, so the session is kept from its first sample while
  a stray message opens nothing (its hold is dropped after ``idle_timeout_s``, counted as
  ``too_short``).
- **Explicit start** (``start_session``): the file is created and its header flushed in the
  caller's thread, so a file that cannot be created raises :class:`RecordingFailed` with the
  OS reason at once; the session then goes to the writer thread.
- At most ``max_recording_suits`` suits record at once; a suit beyond that is not recorded
  (counted as ``capacity``, logged at most every ``log_interval_s``).
- A session ends on ``stop_session``, after ``idle_timeout_s`` without raw data, or at
  ``close()``.  After ``stop_session`` the suit is paused: its data is not recorded until
  ``start_session`` or until it has been silent for ``idle_timeout_s``.

Failure is loud, not silent:

- queue full (the disk or the thread cannot keep up): the item is dropped and counted in
  ``status()['dropped']`` by kind, and logged at most once per ``log_interval_s``;
- disk full or unwritable directory: the failing session stops with a clear error in
  ``status()['error']`` and in its SessionInfo (state ``failed``, listed even when no file
  could be created); what was already flushed stays readable (``bodycap sessions recover``);
  live processing is unaffected; no new session starts automatically until ``start_session``
  succeeds (raw data meanwhile is counted as ``not_recorded``, reason ``error``);
- an item that cannot be written is counted in ``bad_input`` and logged, rate-limited.

Listing never scans a file being written: the recorder answers for its active sessions from
what it knows, finished files come from ``server.session.store`` (cached per file version).
It implements ``server.interface.SessionStore`` (list, label, start, stop, delete); the
analyses and exports the API serves beside it are ``server.offline.service.RecordedSessions``.

Long file: its three faces — the hot-path sink, the SessionStore and the writer thread — share
one set of session tables under one lock, which would otherwise cross modules; the hold before
a file opens is ``server.session.gate``, the file itself ``server.session.writer``.
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from server.interface import (
    RecordingCapacity, RecordingFailed, SessionBusy, SessionInfo, SessionLabels, UnknownSession,
)
from server.protocol.keys import check_name
from server.session import layout, store
from server.session.gate import Held, StartGate
from server.session.ids import new_session_id
from server.session.writer import SessionWriter

log = logging.getLogger("bodycap.recorder")

_STOP = object()
_LIVE = ("pending", "recording", "stopping")
_FAILED_KEPT = 50  # failed sessions without a file, listed from memory (the newest kept)
FLUSH_INTERVAL_S = 0.2  # default flush_interval_s: what a SIGKILL may lose (docs/reliability.md, "Crash")


@dataclass
class _Session:
    id: str
    suit: str
    path: Path
    start_ns: int
    labels: dict[str, str] = field(default_factory=dict)
    state: str = "pending"  # pending → recording → stopping → finished | failed
    writer: SessionWriter | None = None
    last_raw: float = field(default_factory=time.monotonic)
    error: str | None = None
    end_ns: int | None = None

    def info(self) -> SessionInfo:
        w = self.writer
        end_ns = self.end_ns if self.end_ns is not None else (w.last_ns if w else None)
        state = {"pending": "recording"}.get(self.state, self.state)
        return SessionInfo(
            id=self.id, suit=self.suit, state=state, start_time=self.start_ns / 1e9,
            end_time=None if end_ns is None else end_ns / 1e9,
            duration_s=max(0.0, ((end_ns or self.start_ns) - self.start_ns) / 1e9),
            size_bytes=w.size_bytes() if w else 0, messages=w.messages if w else 0,
            raw_samples=w.raw_samples if w else 0, segments=sorted(w.segments) if w else [],
            labels=SessionLabels(**{k: self.labels.get(k) for k in layout.LABEL_KEYS}), error=self.error,
        )


def _raise_vanished(path: Path) -> None:
    raise FileNotFoundError(2, "the file was removed while recording (was the sessions directory deleted?)",
                            str(path))


class Recorder:
    """Records suit sessions to ``sessions_dir``; thread-safe and never blocking (see module doc).

    Implements ``server.interface.RecordingSink`` (what the live runtime calls) and
    ``server.interface.SessionStore``.
    """

    def __init__(self, sessions_dir: str | os.PathLike, *, idle_timeout_s: float = 5.0,
                 flush_interval_s: float = FLUSH_INTERVAL_S, max_queue: int = 200_000,
                 chunk_size: int = layout.CHUNK_SIZE, min_stream_s: float = 1.0,
                 min_stream_rate_hz: float = 20.0, max_recording_suits: int = 64,
                 max_pending_suits: int = 256, max_pending_bytes: int = 64 * 1024 * 1024,
                 max_pending_bytes_per_suit: int = 8 * 1024 * 1024, log_interval_s: float = 10.0,
                 server_id: str | None = None):
        self.sessions_dir = Path(sessions_dir)
        self.server_id = check_name(server_id, "server id") if server_id else None  # in every new session id
        self.idle_timeout_s = float(idle_timeout_s)
        self.flush_interval_s = float(flush_interval_s)
        self.max_queue = int(max_queue)
        self.chunk_size = int(chunk_size)
        self.min_stream_s = float(min_stream_s)
        self.max_recording_suits = int(max_recording_suits)
        self.log_interval_s = float(log_interval_s)
        self._q: queue.Queue = queue.Queue()  # bounded by hand for data (control items always pass)
        self._lock = threading.Lock()         # guards the session tables below; never held over I/O
        self._start_lock = threading.Lock()   # serialises explicit starts (file creation)
        self._drop_lock = threading.Lock()
        self._active: dict[str, _Session] = {}        # suit → session being recorded (writer thread)
        self._sessions: dict[str, _Session] = {}      # id → every live or failed session of this recorder
        self._failed_unwritten: OrderedDict[str, None] = OrderedDict()  # failed ids without a file
        self._reserved: set[str] = set()              # explicit starts not yet taken by the writer thread
        self._gate = StartGate(min_stream_s=min_stream_s, min_stream_rate_hz=min_stream_rate_hz,
                               max_suits=max_pending_suits, max_bytes=max_pending_bytes,
                               max_bytes_per_suit=max_pending_bytes_per_suit)  # writer thread only
        self._paused: dict[str, float] = {}           # suit → monotonic time of its last raw data
        self._config: dict[str, dict[str, Any]] = {}  # suit → config (persists across sessions)
        self._pending_events: dict[str, list] = {}    # suit → events seen before its session
        self._dropped: dict[str, int] = {}
        self._not_recorded: dict[str, int] = {}       # reason → raw batches not recorded
        self._paused_samples = 0
        self._bad_input = 0
        self._error: str | None = None
        self._blocked = False  # after an I/O error: no automatic new sessions
        self._log_last: dict[str, float] = {}
        self._log_suppressed: dict[str, int] = {}
        self._closed = False
        try:
            self.sessions_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            self._fail(f"cannot create sessions directory {self.sessions_dir}: {exc.strerror or exc}")
        self._thread = threading.Thread(target=self._run, name="bodycap-recorder", daemon=True)
        self._thread.start()

    # ==========================================================================================
    # Hot-path API (any thread, never blocks, never raises)
    # ==========================================================================================
    def _put_data(self, kind: str, item: tuple) -> None:
        if self._closed or self._q.qsize() >= self.max_queue:
            with self._drop_lock:
                self._dropped[kind] = self._dropped.get(kind, 0) + 1
            self._log_limited("queue", logging.ERROR,
                              "recorder queue full (%d items): dropping %s data, %s dropped so far — "
                              "the disk is too slow or the recorder thread is stuck",
                              self.max_queue, kind, self._dropped)
            return
        self._q.put(item)

    def _count_bad_input(self) -> None:
        with self._drop_lock:
            self._bad_input += 1

    def raw(self, suit: str, segment: str, payload: bytes, batch: Any, recv_time_ns: int) -> None:
        """A decoded, accepted raw batch and its exact wire bytes."""
        self._put_data("raw", ("raw", suit, segment, payload, batch, recv_time_ns))

    def orientations(self, suit: str, time_s: float, orientations: Mapping[str, Any]) -> None:
        """Fused orientations (filter output, [w,x,y,z]) of some segments at ``time_s`` (server s)."""
        try:
            item = ("orientations", suit, time_s, dict(orientations))
        except (TypeError, ValueError):
            self._count_bad_input()
            return
        self._put_data("orientations", item)

    def frame(self, frame: Any, json_bytes: bytes | None = None) -> None:
        """One skeleton frame (``server.schemas.SkeletonFrame``) and its published JSON."""
        self._put_data("frame", ("frame", getattr(frame, "suit", None), frame, json_bytes))

    def event(self, suit: str, kind: str, data: Mapping[str, Any] | None = None,
              time_ns: int | None = None) -> None:
        """calibration | node_join | node_leave (any dict of JSON-able data)."""
        try:
            item = ("event", suit, kind, dict(data or {}), time.time_ns() if time_ns is None else time_ns)
        except (TypeError, ValueError):
            self._count_bad_input()
            return
        self._q.put(item)

    def flush(self) -> None:
        """Have the writer thread flush every open file once it has written what is queued before
        this call (as it does every ``flush_interval_s``)."""
        self._q.put(("flush",))

    def set_config(self, suit: str, config: Mapping[str, Any]) -> None:
        """Merge into a suit's configuration (body model, calibration, estimator parameters, …)."""
        try:
            item = ("config", suit, dict(config))
        except (TypeError, ValueError):
            self._count_bad_input()
            return
        self._q.put(item)

    # ==========================================================================================
    # SessionStore (API/CLI threads; return quickly, never scan a file being written)
    # ==========================================================================================
    def list_sessions(self) -> list[SessionInfo]:
        with self._lock:
            mine = {s.id: s.info() for s in self._sessions.values()
                    if s.state in _LIVE or s.id in self._reserved}
            failed = {s.id: s for s in self._sessions.values() if s.error and s.id not in mine}
        out = dict(mine)
        for info in store.list_sessions(self.sessions_dir, skip=set(mine)):
            s = failed.get(info.id)
            if s is not None and info.state != "finished":
                info.state, info.error = "failed", s.error
            out[info.id] = info
        for sid, s in failed.items():  # failed before its file held anything readable
            if sid not in out:
                out[sid] = s.info()
        return sorted(out.values(), key=lambda i: i.start_time, reverse=True)

    def get_session(self, session_id: str) -> SessionInfo:
        with self._lock:
            s = self._sessions.get(session_id) if isinstance(session_id, str) else None
            if s is not None and (s.state in _LIVE or s.id in self._reserved):
                return s.info()
        try:
            info = store.read_session_info(self.session_path(session_id))
        except UnknownSession:
            if s is not None and s.error:
                return s.info()
            raise
        if s is not None and s.error and info.state != "finished":
            info.state, info.error = "failed", s.error
        return info

    def label_session(self, session_id: str, labels: SessionLabels) -> SessionInfo:
        given = {k: v for k, v in labels.model_dump().items() if v is not None}
        with self._lock:
            s = self._sessions.get(session_id) if isinstance(session_id, str) else None
            if s is not None and s.state in _LIVE:
                s.labels.update({k: str(v) for k, v in given.items()})
                self._q.put(("labels", s.id, dict(given)))
                return s.info()
        path = self.session_path(session_id)
        store.relabel(path, given)
        return store.read_session_info(path)

    def start_session(self, suit: str, labels: SessionLabels | None = None) -> SessionInfo:
        """Create the suit's new session file now (see the module doc, "Explicit start")."""
        check_name(suit, "suit")
        given = {k: str(v) for k, v in (labels.model_dump() if labels else {}).items() if v is not None}
        with self._start_lock:
            now = time.time_ns()
            with self._lock:
                if self._closed:
                    raise RecordingFailed("the recorder is closed: no new session can start")
                if suit not in self._active and self._live_count() >= self.max_recording_suits:
                    raise RecordingCapacity(
                        f"{self.max_recording_suits} suits are recording already (the recorder's "
                        f"max_recording_suits): stop one first")
                sid = new_session_id(suit, now, set(self._sessions), self.sessions_dir, self.server_id)
                s = _Session(id=sid, suit=suit, path=self.sessions_dir / f"{sid}.mcap", start_ns=now,
                             labels=given)
                self._sessions[sid] = s
                self._reserved.add(sid)
                config = dict(self._config.get(suit, {}))
            try:
                writer = self._create_writer(s, config)
            except OSError as exc:
                msg = self._create_message(s, exc)
                with self._lock:
                    s.state, s.error = "failed", msg
                    self._reserved.discard(sid)
                    self._remember_failed(sid)
                self._fail(msg)
                raise RecordingFailed(msg, errno=exc.errno, session_id=sid) from None
            with self._lock:
                s.writer = writer
                self._blocked = False
                self._error = None
            self._q.put(("start", s))
        return s.info()

    def stop_session(self, session_id: str) -> SessionInfo:
        with self._lock:
            s = self._sessions.get(session_id) if isinstance(session_id, str) else None
            if s is not None and s.state in ("pending", "recording"):
                s.state = "stopping"
                self._q.put(("stop", s.id))
                return s.info()
        return self.get_session(session_id)  # already finished: nothing to do

    def delete_session(self, session_id: str) -> None:
        with self._lock:
            s = self._sessions.get(session_id) if isinstance(session_id, str) else None
            if s is not None and s.state in _LIVE:
                raise SessionBusy(f"session {session_id} is recording: stop it first "
                                  f"(POST /api/v1/sessions/{session_id}/stop)")
        try:
            path = self.session_path(session_id)
        except UnknownSession:
            if s is None or not s.error:
                raise
        else:
            path.unlink()
        with self._lock:
            self._sessions.pop(session_id, None)
            self._failed_unwritten.pop(session_id, None)

    def session_path(self, session_id: str) -> Path:
        return store.session_path(self.sessions_dir, session_id)

    def recording_status(self) -> dict:
        """Metric-friendly health (the API's /metrics prefixes each name with ``recording_``)."""
        st = self.status()
        return {
            "ok": st["error"] is None,
            "error": st["error"],
            "active_sessions": len(st["active"]),
            "pending_suits": st["pending_suits"],
            "queue_depth": st["queue_depth"],
            "queue_capacity": st["queue_capacity"],
            "dropped_by_kind_total": st["dropped"],
            "not_recorded_total": st["not_recorded"],
            "not_recorded_by_reason_total": st["not_recorded_by_reason"],
            "paused_batches_total": st["paused"],
            "bad_input_total": st["bad_input"],
        }

    # ==========================================================================================
    # Status
    # ==========================================================================================
    def status(self) -> dict:
        """Health for status/metrics: error (None when fine), active sessions, queue, drops."""
        with self._lock:
            active = {suit: s.id for suit, s in self._active.items()}
            error = self._error
        with self._drop_lock:
            not_recorded = dict(self._not_recorded)
            dropped = dict(self._dropped)
        return {
            "recording": bool(active) and error is None,
            "error": error,
            "sessions_dir": str(self.sessions_dir),
            "active": active,
            "pending_suits": len(self._gate),
            "max_recording_suits": self.max_recording_suits,
            "queue_depth": self._q.qsize(),
            "queue_capacity": self.max_queue,
            "dropped": dropped,
            "not_recorded": sum(not_recorded.values()),
            "not_recorded_by_reason": not_recorded,
            "paused": self._paused_samples,
            "bad_input": self._bad_input,
        }

    def metrics(self) -> dict[str, float | dict[str, float]]:
        st = self.status()
        return {
            "bodycap_recorder_ok": 0.0 if st["error"] else 1.0,
            "bodycap_recorder_active_sessions": float(len(st["active"])),
            "bodycap_recorder_queue_depth": float(st["queue_depth"]),
            "bodycap_recorder_dropped_total": {k: float(v) for k, v in st["dropped"].items()},
            "bodycap_recorder_not_recorded_total": float(st["not_recorded"]),
        }

    # ==========================================================================================
    # Shutdown
    # ==========================================================================================
    def close(self, timeout_s: float = 30.0) -> None:
        """Write what is queued, finish every open file, stop the thread.  Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._q.put(_STOP)
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            log.error("recorder thread did not finish within %.0f s; files may need "
                      "`bodycap sessions recover`", timeout_s)

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ==========================================================================================
    # Helpers shared by the threads
    # ==========================================================================================
    def _live_count(self) -> int:
        """Suits recording or about to (explicit starts not yet taken); under ``_lock``."""
        reserved = {self._sessions[sid].suit for sid in self._reserved if sid in self._sessions}
        return len(set(self._active) | reserved)

    def _remember_failed(self, sid: str) -> None:
        """Keep a failed session without a file listed (the newest ``_FAILED_KEPT``); under ``_lock``."""
        self._failed_unwritten[sid] = None
        while len(self._failed_unwritten) > _FAILED_KEPT:
            old, _ = self._failed_unwritten.popitem(last=False)
            self._sessions.pop(old, None)

    def _create_writer(self, s: _Session, config: Mapping[str, Any]) -> SessionWriter:
        """Create the file and flush its header (so a full disk says so now); OSError on failure."""
        writer = SessionWriter(s.path, suit=s.suit, session_id=s.id, start_ns=s.start_ns,
                               labels=s.labels, config=config, chunk_size=self.chunk_size,
                               zstd_level=layout.RECORD_ZSTD_LEVEL)
        try:
            writer.flush()
        except OSError:
            writer.abort()
            s.path.unlink(missing_ok=True)
            raise
        return writer

    def _count_not_recorded(self, reason: str, n: int = 1) -> None:
        with self._drop_lock:
            self._not_recorded[reason] = self._not_recorded.get(reason, 0) + n

    def _log_limited(self, key: str, level: int, msg: str, *args) -> None:
        """Log ``msg`` at most once per ``log_interval_s`` per ``key`` (saying how many were held back)."""
        now = time.monotonic()
        last = self._log_last.get(key)
        if last is not None and now - last < self.log_interval_s:
            self._log_suppressed[key] = self._log_suppressed.get(key, 0) + 1
            return
        self._log_last[key] = now
        held = self._log_suppressed.pop(key, 0)
        if held:
            msg += " (%d more like this since the last such line)"
            args = (*args, held)
        log.log(level, msg, *args)

    # ==========================================================================================
    # Writer thread
    # ==========================================================================================
    def _run(self) -> None:
        next_flush = time.monotonic() + self.flush_interval_s
        while True:
            timeout = max(0.0, next_flush - time.monotonic())
            try:
                item = self._q.get(timeout=timeout)
            except queue.Empty:
                item = None
            if item is _STOP:
                break
            if item is not None:
                self._handle_safely(item)
            now = time.monotonic()
            if now >= next_flush:
                self._tick(now)
                next_flush = now + self.flush_interval_s
        # drain what was queued before close, then finish the files
        while True:
            try:
                item = self._q.get_nowait()
            except queue.Empty:
                break
            if item is not _STOP:
                self._handle_safely(item)
        for suit in list(self._active):
            self._end(suit, "recorder closed")
        for suit in self._gate.suits():
            self._drop_pending(suit, "too_short")

    def _handle_safely(self, item: tuple) -> None:
        try:
            self._handle(item)
        except Exception as exc:  # noqa: BLE001 — bad input must never kill the thread
            self._count_bad_input()
            self._log_limited("bad_" + str(item[0]), logging.ERROR,
                              "recorder: dropped a %s item it could not write: %r", item[0], exc)

    def _handle(self, item: tuple) -> None:
        kind = item[0]
        if kind == "raw":
            suit = item[1]
            s = self._active.get(suit)
            if s is None:
                self._raw_without_session(item)
                return
            s.last_raw = time.monotonic()
            self._write(s, item)
        elif kind in ("orientations", "frame"):
            suit = item[1]
            s = self._active.get(suit)
            if s is not None:
                self._write(s, item)
            elif suit in self._gate:
                size = len(item[3]) if kind == "frame" and isinstance(item[3], (bytes, bytearray)) else 1024
                if self._gate.hold_other(suit, item, size) == "pending_full":
                    self._log_pending_full(suit)
        elif kind == "event":
            _, suit, ekind, data, t_ns = item
            s = self._active.get(suit)
            if s is not None:
                self._io(s, s.writer.write_event, ekind, data, t_ns)
            else:
                pend = self._pending_events.setdefault(suit, [])
                pend.append((ekind, data, t_ns))
                del pend[:-100]
        elif kind == "config":
            _, suit, config = item
            with self._lock:
                self._config.setdefault(suit, {}).update(config)
            s = self._active.get(suit)
            if s is not None:
                s.writer.update_config(config)
        elif kind == "labels":
            _, sid, labels = item
            s = self._sessions.get(sid)
            if s is not None and s.writer is not None and s.state in _LIVE:
                s.writer.update_labels(labels)
        elif kind == "start":
            s = item[1]
            if s.suit in self._active:
                self._end(s.suit, "new session started")
            self._paused.pop(s.suit, None)
            with self._lock:
                config = dict(self._config.get(s.suit, {}))
            s.writer.update_config(config)  # what arrived between the file's creation and now
            self._activate(s, self._take_pending(s.suit))
        elif kind == "flush":
            for s in list(self._active.values()):
                if s.state in ("recording", "stopping"):
                    self._io(s, s.writer.flush)
        elif kind == "stop":
            s = self._sessions.get(item[1])
            if s is not None and self._active.get(s.suit) is s:
                self._end(s.suit, "stopped by request")
                self._paused[s.suit] = time.monotonic()

    def _write(self, s: _Session, item: tuple) -> None:
        """One data item into an open session."""
        kind, w = item[0], s.writer
        if kind == "raw":
            _, _, segment, payload, batch, recv_ns = item
            self._io(s, w.write_raw, segment, payload, batch, recv_ns)
        elif kind == "orientations":
            self._io(s, w.write_orientations, item[2], item[3])
        elif kind == "frame":
            self._io(s, w.write_frame, item[2], item[3])

    # --- before a suit's file opens -----------------------------------------------------------
    def _raw_without_session(self, item: tuple) -> None:
        _, suit, _segment, payload, batch, recv_ns = item
        if suit in self._paused:
            self._paused[suit] = time.monotonic()
            self._paused_samples += 1
            return
        if self._blocked:
            self._count_not_recorded("error")
            return
        if suit not in self._gate:
            check_name(suit, "suit")
        if batch is None or not hasattr(batch, "t_us"):
            raise ValueError("a raw item without a decoded batch")
        verdict = self._gate.hold_raw(suit, item, len(batch.t_us), len(payload), int(recv_ns))
        if verdict == "ready":
            self._open_pending(suit)
        elif verdict == "pending_suits":
            self._count_not_recorded(verdict)
            self._log_limited(verdict, logging.WARNING,
                              "recorder: %d suits are waiting for their first %.3g s already; "
                              "not holding suit %r (counted as not recorded, reason pending_suits)",
                              self._gate.max_suits, self.min_stream_s, suit)
        elif verdict == "pending_full":
            self._count_not_recorded(verdict)
            self._log_pending_full(suit)

    def _log_pending_full(self, suit: str) -> None:
        self._log_limited("pending_full", logging.WARNING,
                          "recorder: the hold of suits waiting for their first %.3g s is full "
                          "(%d bytes for suit %r, %d in all): data not recorded (reason pending_full)",
                          self.min_stream_s, self._gate.bytes_of(suit), suit, self._gate.nbytes)

    def _take_pending(self, suit: str) -> Held | None:
        return self._gate.take(suit)

    def _drop_pending(self, suit: str, reason: str) -> None:
        held = self._gate.take(suit)
        if held is not None:
            self._count_not_recorded(reason, held.raw_batches)

    def _open_pending(self, suit: str) -> None:
        """The suit streamed long enough: open its file, write what was buffered."""
        with self._lock:
            full = self._live_count() >= self.max_recording_suits
        if full:
            self._drop_pending(suit, "capacity")
            self._log_limited("capacity", logging.WARNING,
                              "recorder: %d suits are recording (max_recording_suits): suit %r is not "
                              "recorded (counted as not recorded, reason capacity)",
                              self.max_recording_suits, suit)
            return
        p = self._take_pending(suit)
        with self._lock:
            sid = new_session_id(suit, p.start_ns, set(self._sessions), self.sessions_dir, self.server_id)
            s = _Session(id=sid, suit=suit, path=self.sessions_dir / f"{sid}.mcap", start_ns=p.start_ns)
            self._sessions[sid] = s
            config = dict(self._config.get(suit, {}))
        try:
            s.writer = self._create_writer(s, config)
        except OSError as exc:
            with self._lock:
                s.state, s.error = "failed", self._create_message(s, exc)
                self._remember_failed(sid)
            self._count_not_recorded("error", p.raw_batches)
            self._fail(s.error)
            return
        self._activate(s, p)

    def _activate(self, s: _Session, pending: Held | None) -> None:
        """The writer thread takes an open session: events, then the buffered data."""
        with self._lock:
            s.state = "stopping" if s.state == "stopping" else "recording"
            s.last_raw = time.monotonic()
            self._active[s.suit] = s
            self._reserved.discard(s.id)
        log.info("recording suit %s to %s", s.suit, s.path)
        writer = s.writer
        self._io(s, writer.write_event, "session_start", {"session": s.id}, s.start_ns)
        for ekind, data, t_ns in self._pending_events.pop(s.suit, []):
            self._io(s, writer.write_event, ekind, data, t_ns)
        for item in pending.items if pending is not None else ():
            self._write(s, item)
        self._io(s, writer.flush)

    # --- ends ---------------------------------------------------------------------------------
    def _end(self, suit: str, reason: str) -> None:
        s = self._active.get(suit)
        if s is None:
            return
        if s.writer is not None and s.state != "failed":
            self._io(s, s.writer.write_event, "session_stop", {"reason": reason})
        if s.writer is not None and s.state != "failed":
            try:
                s.writer.close()
            except OSError as exc:
                s.writer.abort()
                with self._lock:
                    s.state, s.error = "failed", self._io_message(s, exc)
                self._fail(s.error)
        with self._lock:
            if s.state != "failed":
                s.state = "finished"
            s.end_ns = s.writer.last_ns if s.writer else None
            if s.state == "finished":
                # what the writer counted is the file's info: handed to the store's cache before
                # the session leaves this recorder, so no listing in between reads the file
                try:
                    info = s.info()
                    info.size_bytes = s.path.stat().st_size
                    store.remember_info(s.path, info)
                except OSError:
                    pass
            self._active.pop(suit, None)
            if s.error is None:  # the file answers for it from now on
                self._sessions.pop(s.id, None)
        log.info("session %s ended (%s)", s.id, reason)

    def _tick(self, now: float) -> None:
        for suit, s in list(self._active.items()):
            if s.state in ("recording", "stopping"):
                self._io(s, s.writer.flush)
                if s.state != "failed" and not s.path.exists():  # removed under us: writes go nowhere
                    self._io(s, _raise_vanished, s.path)
            if now - s.last_raw > self.idle_timeout_s and self._active.get(suit) is s:
                self._end(suit, f"no data for {self.idle_timeout_s:g} s")
        for suit in self._gate.expired(now, self.idle_timeout_s):
            self._drop_pending(suit, "too_short")
        for suit, last in list(self._paused.items()):
            if now - last > self.idle_timeout_s:
                del self._paused[suit]

    def _io(self, s: _Session, fn, *args) -> None:
        """Run a writer call; an OSError stops this session (loudly) and blocks new ones."""
        if s.state == "failed":
            return
        try:
            fn(*args)
        except OSError as exc:
            msg = self._io_message(s, exc)
            if s.writer is not None:
                s.writer.abort()
            with self._lock:
                s.state, s.error = "failed", msg
                s.end_ns = s.writer.last_ns if s.writer else None
                if self._active.get(s.suit) is s:
                    del self._active[s.suit]
            self._fail(msg)

    @staticmethod
    def _io_message(s: _Session, exc: OSError) -> str:
        why = exc.strerror or str(exc)
        return (f"recording stopped: cannot write {s.path}: {why}. Live streaming continues; what "
                f"was written is kept (run `bodycap sessions recover {s.path}`). Free disk space "
                f"or fix the directory's permissions, then start a new session "
                f"(POST /api/v1/sessions).")

    @staticmethod
    def _create_message(s: _Session, exc: OSError) -> str:
        why = exc.strerror or str(exc)
        return (f"session {s.id} not recorded: cannot create {s.path}: {why}. Live streaming "
                f"continues. Free disk space, create the sessions directory or fix its permissions, "
                f"then start a new session (POST /api/v1/sessions).")

    def _fail(self, message: str) -> None:
        with self._lock:
            self._error = message
            self._blocked = True
        log.error(message)
