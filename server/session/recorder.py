"""The session recorder: every raw sample, orientation, frame and event of every suit to MCAP.

The runtime calls :class:`Recorder` from its hot threads (zenoh callbacks, the filter worker,
the frame thread).  Those calls only put a tuple on a queue and return: the recorder must never
block its caller, never raise into it and never slow it.  One writer thread owns every file
(``server.session.writer.SessionWriter``), flushes each open file at least every
``flush_interval_s`` (a SIGKILL then loses at most about that much) and closes a suit's session
after ``idle_timeout_s`` without raw data.

Failure is loud, not silent:

- queue full (the disk or the thread cannot keep up): the item is dropped and counted in
  ``status()['dropped']`` by kind, and logged once per second;
- disk full or unwritable directory: the failing session stops with a clear error in
  ``status()['error']`` (and in its SessionInfo); what was already flushed stays readable
  (``bodycap sessions recover``); live processing is unaffected; no new session is started
  automatically until ``start_session`` is called (raw data meanwhile is counted as
  ``not_recorded``).

Session life: a session starts on a suit's first raw sample or ``start_session``; it ends on
``stop_session``, after ``idle_timeout_s`` without raw data, or at ``close()``.  After
``stop_session`` the suit is paused: its data is not recorded until ``start_session`` or until
it has been silent for ``idle_timeout_s`` (the next appearance starts a new session).

It also implements ``server.interface.SessionStore`` (list, label, start, stop, delete); the
analyses and exports the API serves beside it are ``server.offline.service.RecordedSessions``.
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from server.session import layout
from server.session.ids import new_session_id
from server.session.writer import SessionWriter
from server.interface import SessionBusy, SessionInfo, SessionLabels
from server.protocol.keys import check_name

log = logging.getLogger("bodycap.recorder")

_STOP = object()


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
                 flush_interval_s: float = 1.0, max_queue: int = 200_000,
                 chunk_size: int = layout.CHUNK_SIZE):
        self.sessions_dir = Path(sessions_dir)
        self.idle_timeout_s = float(idle_timeout_s)
        self.flush_interval_s = float(flush_interval_s)
        self.max_queue = int(max_queue)
        self.chunk_size = int(chunk_size)
        self._q: queue.Queue = queue.Queue()  # bounded by hand for data (control items always pass)
        self._lock = threading.Lock()
        self._drop_lock = threading.Lock()
        self._active: dict[str, _Session] = {}        # suit → session being recorded (writer thread)
        self._sessions: dict[str, _Session] = {}      # id → every session this recorder made
        self._reserved: set[str] = set()
        self._paused: dict[str, float] = {}           # suit → monotonic time of its last raw data
        self._config: dict[str, dict[str, Any]] = {}  # suit → config (persists across sessions)
        self._pending_events: dict[str, list] = {}    # suit → events seen before its session
        self._dropped: dict[str, int] = {}
        self._not_recorded = 0
        self._paused_samples = 0
        self._bad_input = 0
        self._error: str | None = None
        self._blocked = False  # after an I/O error: no automatic new sessions
        self._last_drop_log = 0.0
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
            now = time.monotonic()
            if now - self._last_drop_log > 1.0:
                self._last_drop_log = now
                log.error("recorder queue full (%d items): dropping %s data, %s dropped so far — "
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

    def set_config(self, suit: str, config: Mapping[str, Any]) -> None:
        """Merge into a suit's configuration (body model, calibration, estimator parameters, …)."""
        try:
            item = ("config", suit, dict(config))
        except (TypeError, ValueError):
            self._count_bad_input()
            return
        self._q.put(item)

    # ==========================================================================================
    # SessionStore (API/CLI threads; return quickly)
    # ==========================================================================================
    def list_sessions(self) -> list[SessionInfo]:
        from server.session import store

        with self._lock:
            mine = {s.id: s.info() for s in self._sessions.values()
                    if s.state in ("pending", "recording", "stopping") or s.id in self._reserved}
        on_disk = {i.id: i for i in store.list_sessions(self.sessions_dir) if i.id not in mine}
        out = list(mine.values()) + list(on_disk.values())
        return sorted(out, key=lambda i: i.start_time, reverse=True)

    def get_session(self, session_id: str) -> SessionInfo:
        with self._lock:
            s = self._sessions.get(session_id) if isinstance(session_id, str) else None
            if s is not None and s.state in ("pending", "recording", "stopping"):
                return s.info()
        from server.session import store

        info = store.read_session_info(self.session_path(session_id))
        if s is not None and s.error and info.state != "finished":
            info.state, info.error = "failed", s.error
        return info

    def label_session(self, session_id: str, labels: SessionLabels) -> SessionInfo:
        given = {k: v for k, v in labels.model_dump().items() if v is not None}
        with self._lock:
            s = self._sessions.get(session_id) if isinstance(session_id, str) else None
            if s is not None and s.state in ("pending", "recording", "stopping"):
                s.labels.update({k: str(v) for k, v in given.items()})
                self._q.put(("labels", s.id, dict(given)))
                return s.info()
        from server.session import store

        path = self.session_path(session_id)
        store.relabel(path, given)
        return store.read_session_info(path)

    def start_session(self, suit: str, labels: SessionLabels | None = None) -> SessionInfo:
        check_name(suit, "suit")
        now = time.time_ns()
        with self._lock:
            taken = set(self._sessions)
            sid = new_session_id(suit, now, taken, self.sessions_dir)
            s = _Session(id=sid, suit=suit, path=self.sessions_dir / f"{sid}.mcap", start_ns=now,
                         labels={k: str(v) for k, v in (labels.model_dump() if labels else {}).items()
                                 if v is not None})
            self._sessions[sid] = s
            self._reserved.add(sid)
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
            if s is not None and s.state in ("pending", "recording", "stopping"):
                raise SessionBusy(f"session {session_id} is recording: stop it first "
                                  f"(POST /api/v1/sessions/{session_id}/stop)")
        path = self.session_path(session_id)
        path.unlink()
        with self._lock:
            self._sessions.pop(session_id, None)

    def session_path(self, session_id: str) -> Path:
        from server.session import store

        return store.session_path(self.sessions_dir, session_id)

    def recording_status(self) -> dict:
        """Metric-friendly health (the API's /metrics prefixes each name with ``recording_``)."""
        st = self.status()
        return {
            "ok": st["error"] is None,
            "error": st["error"],
            "active_sessions": len(st["active"]),
            "queue_depth": st["queue_depth"],
            "queue_capacity": st["queue_capacity"],
            "dropped_by_kind_total": st["dropped"],
            "not_recorded_total": st["not_recorded"],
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
        return {
            "recording": bool(active) and error is None,
            "error": error,
            "sessions_dir": str(self.sessions_dir),
            "active": active,
            "queue_depth": self._q.qsize(),
            "queue_capacity": self.max_queue,
            "dropped": dict(self._dropped),
            "not_recorded": self._not_recorded,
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

    def _handle_safely(self, item: tuple) -> None:
        try:
            self._handle(item)
        except Exception as exc:  # noqa: BLE001 — bad input must never kill the thread
            self._count_bad_input()
            log.error("recorder: dropped a %s item it could not write: %r", item[0], exc)

    def _handle(self, item: tuple) -> None:
        kind = item[0]
        if kind == "raw":
            _, suit, segment, payload, batch, recv_ns = item
            s = self._session_for_data(suit)
            if s is None:
                return
            s.last_raw = time.monotonic()
            self._io(s, s.writer.write_raw, segment, payload, batch, recv_ns)
        elif kind == "orientations":
            _, suit, time_s, ors = item
            s = self._active.get(suit)
            if s is not None and s.writer is not None:
                self._io(s, s.writer.write_orientations, time_s, ors)
        elif kind == "frame":
            _, suit, frame, json_bytes = item
            s = self._active.get(suit)
            if s is not None and s.writer is not None:
                self._io(s, s.writer.write_frame, frame, json_bytes)
        elif kind == "event":
            _, suit, ekind, data, t_ns = item
            s = self._active.get(suit)
            if s is not None and s.writer is not None:
                self._io(s, s.writer.write_event, ekind, data, t_ns)
            else:
                pend = self._pending_events.setdefault(suit, [])
                pend.append((ekind, data, t_ns))
                del pend[:-100]
        elif kind == "config":
            _, suit, config = item
            self._config.setdefault(suit, {}).update(config)
            s = self._active.get(suit)
            if s is not None and s.writer is not None:
                s.writer.update_config(config)
        elif kind == "labels":
            _, sid, labels = item
            s = self._sessions.get(sid)
            if s is not None and s.writer is not None:
                s.writer.update_labels(labels)
        elif kind == "start":
            s = item[1]
            if s.suit in self._active:
                self._end(s.suit, "new session started")
            self._paused.pop(s.suit, None)
            self._open(s)
        elif kind == "stop":
            s = self._sessions.get(item[1])
            if s is not None and self._active.get(s.suit) is s:
                self._end(s.suit, "stopped by request")
                self._paused[s.suit] = time.monotonic()

    def _session_for_data(self, suit: str) -> _Session | None:
        s = self._active.get(suit)
        if s is not None:
            return s if s.writer is not None else None
        now = time.monotonic()
        if suit in self._paused:
            self._paused[suit] = now
            self._paused_samples += 1
            return None
        if self._blocked:
            self._not_recorded += 1
            return None
        check_name(suit, "suit")
        start_ns = time.time_ns()
        with self._lock:
            sid = new_session_id(suit, start_ns, set(self._sessions), self.sessions_dir)
            s = _Session(id=sid, suit=suit, path=self.sessions_dir / f"{sid}.mcap", start_ns=start_ns)
            self._sessions[sid] = s
        self._open(s)
        return s if s.writer is not None else None

    def _open(self, s: _Session) -> None:
        try:
            writer = SessionWriter(s.path, suit=s.suit, session_id=s.id, start_ns=s.start_ns,
                                       labels=s.labels, config=self._config.get(s.suit, {}),
                                       chunk_size=self.chunk_size)
        except OSError as exc:
            with self._lock:
                s.state, s.error = "failed", self._io_message(s, exc)
                self._reserved.discard(s.id)
            self._fail(s.error)
            return
        with self._lock:
            s.writer, s.state, s.last_raw = writer, "recording", time.monotonic()
            self._active[s.suit] = s
            self._reserved.discard(s.id)
        log.info("recording suit %s to %s", s.suit, s.path)
        self._io(s, writer.write_event, "session_start", {"session": s.id}, s.start_ns)
        for ekind, data, t_ns in self._pending_events.pop(s.suit, []):
            self._io(s, writer.write_event, ekind, data, t_ns)
        self._io(s, writer.flush)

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
            self._active.pop(suit, None)
        log.info("session %s ended (%s)", s.id, reason)

    def _tick(self, now: float) -> None:
        for suit, s in list(self._active.items()):
            if s.writer is not None and s.state in ("recording", "stopping"):
                self._io(s, s.writer.flush)
                if s.state != "failed" and not s.path.exists():  # removed under us: writes go nowhere
                    self._io(s, _raise_vanished, s.path)
            if now - s.last_raw > self.idle_timeout_s and self._active.get(suit) is s:
                self._end(suit, f"no data for {self.idle_timeout_s:g} s")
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

    def _fail(self, message: str) -> None:
        with self._lock:
            self._error = message
            self._blocked = True
        log.error(message)
