"""The narrow interface through which the HTTP layer (``api/``) reads and steers the runtime.

``api`` sees the running server only through :class:`RuntimeView`; it never reaches into
filters, zenoh sessions or the recorder.  The runtime (``server.live.runtime``) implements it.  This
module holds only the protocol and its error types: it must never import zenoh, the filter
bank or ``api``.

Threading: every method may be called from any thread (the API's event loop calls them
directly; they must return quickly and never block on I/O).  Frame listeners are called on the
runtime's frame thread, with the frame model and its JSON encoding (encoded once, shared by
every consumer); a listener must only hand the frame on (e.g. ``loop.call_soon_threadsafe``).
"""

from __future__ import annotations

from typing import Any, Callable, Mapping, Protocol

from server.schemas import CalibrationPose, CalibrationReport, Directory, SkeletonFrame, SuitStatus

FrameListener = Callable[[SkeletonFrame, bytes], None]


class UnknownSuit(KeyError):
    """The suit is not known to this server."""


class CalibrationRefused(RuntimeError):
    """Calibration was refused (subject moving, sensor missing); ``str(err)`` says why."""


class UnknownSegment(KeyError):
    """The segment is not one of the suit's body model."""


class TooManyMarkers(RuntimeError):
    """A marker was refused: the suit had as many markers in the last second as allowed."""

    def __init__(self, message: str, retry_after_s: float = 1.0):
        super().__init__(message)
        self.retry_after_s = float(retry_after_s)


class RuntimeView(Protocol):
    def suits(self) -> list[SuitStatus]:
        """Every suit this server owns, with live segment statistics."""

    def suit(self, suit: str) -> SuitStatus:
        """One suit; raises :class:`UnknownSuit`."""

    def latest_frame(self, suit: str) -> SkeletonFrame | None:
        """The newest skeleton frame of a suit (``None`` before the first); raises UnknownSuit."""

    def add_frame_listener(self, listener: FrameListener) -> Callable[[], None]:
        """Register a listener for every frame of every suit; returns a function that removes it."""

    def calibrate(self, suit: str, pose: CalibrationPose) -> CalibrationReport:
        """Calibrate a suit on its live window; raises UnknownSuit or CalibrationRefused."""

    def body(self, suit: str) -> tuple[str, float]:
        """``(body model preset name, height_m)`` of a suit; raises UnknownSuit."""

    def body_lengths(self, suit: str) -> tuple[dict[str, float], list[str]]:
        """``(segment → length in m of every segment of the suit's body model, the segments whose
        length was measured)``; raises UnknownSuit."""

    def set_body(self, suit: str, preset: str, height_m: float, lengths: dict[str, float] | None = None) -> None:
        """Change a suit's body model; ``lengths`` (segment → m) are measured lengths in place of
        the height-scaled ones (``None``: keep those measured before while the preset stays;
        ``{}``: none).  Raises UnknownSuit or ValueError (unknown preset or segment, bad height
        or length, naming it).  The calibration stays while the preset stays."""

    def mark(self, suit: str, label: str, time_s: float | None = None) -> dict[str, Any]:
        """Record a ``marker`` event (``source`` ``api``) for a suit at ``time_s`` (server time, s
        since the Unix epoch; ``None``: now); returns the event recorded (``suit``, ``kind``,
        ``time``, ``data``).  Raises UnknownSuit, ValueError (bad label, time far from now) or
        :class:`TooManyMarkers`."""

    def metrics(self) -> dict[str, float | dict[str, float]]:
        """Counters and gauges for ``/metrics``: name → value, or name → {label: value}."""

    def directory(self) -> Directory:
        """This server's id, every server and suit seen on the zenoh network with its owner and
        API URL (a cached view: no network round trip)."""

    def magcal(self, suit: str, segment: str) -> dict[str, Any] | None:
        """A segment's magnetometer calibration ``{"segment", "state" (applied | stale),
        "clock_id", "calibration"}`` (``None``: none); raises UnknownSuit or UnknownSegment."""

    def set_magcal(self, suit: str, segment: str, document: dict[str, Any]) -> dict[str, Any]:
        """Install ``{"clock_id", "calibration"}`` (an entry of ``bodycap magcal``'s output) and
        return it as :meth:`magcal` shows it.  Raises UnknownSuit, UnknownSegment or ValueError
        (malformed, or made for another clock id than the node's), nothing stored then."""

    def clear_magcal(self, suit: str, segment: str) -> bool:
        """Remove a segment's magnetometer calibration; ``False``: it had none."""

    def fit_magcal(self, suit: str, segment: str, seconds: float) -> dict[str, Any]:
        """Fit a calibration from the segment's raw magnetometer rows of the last ``seconds``
        (≤ 60) and install it (as :meth:`set_magcal`); raises UnknownSuit, UnknownSegment or
        ValueError with the fit's refusal (nothing stored then)."""



class RecordingSink(Protocol):
    """Where the live runtime hands what it records (``server.session.recorder.Recorder``).

    The runtime calls these from its hot threads (zenoh callbacks, the filter worker, the
    frame thread).  Contract for every method: it only hands the item on (e.g. puts it on a
    queue) and returns; it never blocks on I/O or a lock held across I/O, and never raises into
    the caller (an item it cannot take is dropped and counted by the sink itself).
    """

    def raw(self, suit: str, segment: str, payload: bytes, batch: Any, recv_time_ns: int) -> None:
        """A decoded, accepted raw batch (``batch``), its exact wire bytes (``payload``) and the
        server receive time in ns since the Unix epoch."""

    def orientations(self, suit: str, time_s: float, orientations: Mapping[str, Any]) -> None:
        """Fused orientations (filter output, ``[w, x, y, z]``) of some segments of a suit at
        ``time_s`` (server time, s)."""

    def frame(self, frame: SkeletonFrame, json_bytes: bytes | None = None) -> None:
        """One skeleton frame and the JSON it was published as (``None``: the sink encodes it)."""

    def event(self, suit: str, kind: str, data: Mapping[str, Any] | None = None,
              time_ns: int | None = None) -> None:
        """An event of a suit (``calibration``, ``node_join``, ``node_leave``, …) with JSON-able
        ``data``, at ``time_ns`` (ns since the Unix epoch; ``None``: now)."""

    def set_config(self, suit: str, config: Mapping[str, Any]) -> None:
        """Merge ``config`` into a suit's recorded configuration (body model, calibration, …)."""

# --- Sessions (recording) -------------------------------------------------------------------
# The recorder (``server.session.recorder.Recorder``) implements :class:`SessionStore`; the API serves it
# through ``api.routers.sessions``.  Session ids are the MCAP file's stem,
# ``<suit>_<UTC start, YYYYmmddTHHMMSSZ>[-n]``; every method validates ids itself (no path
# traversal) and raises :class:`UnknownSession` for an id that is not a session.

from pathlib import Path  # noqa: E402  (imports kept beside the protocol they serve)
from typing import Literal  # noqa: E402

from pydantic import BaseModel, Field  # noqa: E402

SessionState = Literal["recording", "stopping", "finished", "truncated", "failed"]


class SessionLabels(BaseModel):
    """User labels of a session (stored as MCAP metadata ``bodycap.labels``)."""

    subject: str | None = Field(default=None, max_length=200)
    trial: str | None = Field(default=None, max_length=200)
    notes: str | None = Field(default=None, max_length=10_000)


class SessionInfo(BaseModel):
    """One recorded (or recording) session."""

    id: str
    suit: str
    state: SessionState = Field(
        description="recording | stopping | finished | truncated (no summary: run "
        "`bodycap sessions recover`) | failed (recording stopped on an error)"
    )
    start_time: float = Field(description="s since the Unix epoch (UTC)")
    end_time: float | None = Field(default=None, description="time of the last message, s")
    duration_s: float = 0.0
    size_bytes: int = 0
    messages: int = 0
    raw_samples: int = Field(default=0, description="IMU samples recorded (all segments)")
    segments: list[str] = Field(default_factory=list)
    labels: SessionLabels = Field(default_factory=SessionLabels)
    error: str | None = None


class UnknownSession(KeyError):
    """No session has this id (or the id is not a valid session id)."""


class SessionBusy(RuntimeError):
    """The operation needs a finished session (e.g. delete while recording); ``str`` says why."""


class RecordingFailed(RuntimeError):
    """A session could not be created (or written); ``str`` says why, with the OS reason.

    ``errno`` is the OS error number when there is one (``no_space``: the disk or quota is
    full); ``session_id`` the id the failed session is listed under (state ``failed``).
    """

    def __init__(self, message: str, *, errno: int | None = None, session_id: str | None = None):
        super().__init__(message)
        self.errno = errno
        self.session_id = session_id

    @property
    def no_space(self) -> bool:
        import errno as _errno

        return self.errno in (_errno.ENOSPC, _errno.EDQUOT)


class RecordingCapacity(RecordingFailed):
    """No new session now: as many suits are recording as the recorder allows."""


class InvalidComparison(ValueError):
    """Sessions that cannot be compared as asked (count, repeated session, labels); ``str(err)`` says why."""


class JobsBusy(RuntimeError):
    """Every worker for heavy reads is busy and the waiting list is full; retry later."""

    def __init__(self, message: str, retry_after_s: float = 1.0):
        super().__init__(message)
        self.retry_after_s = float(retry_after_s)


class HeavyJob(Protocol):
    """A heavy read (analysis, export) running outside the server process.

    ``poll`` never blocks: it starts the job once a worker is free and answers whether it has
    ended; ``result`` (after ``poll`` said True) returns the value or raises the job's error
    (ValueError, MemoryError, RuntimeError); ``cancel`` ends it at once (its process killed).
    """

    def poll(self) -> bool:
        """True once the job has ended (done, failed or cancelled)."""

    def result(self) -> Any:
        """The job's value, or its error raised."""

    def cancel(self) -> None:
        """Stop the job (kill its process) or drop it from the waiting list; idempotent."""


class SessionStore(Protocol):
    """Recorded sessions: list, read, label, start, stop, delete.

    Thread-safe; methods return quickly (the recording itself runs on the recorder's thread).
    """

    def list_sessions(self) -> list[SessionInfo]:
        """Every session in the sessions directory (and those recording), newest first."""

    def get_session(self, session_id: str) -> SessionInfo:
        """One session; raises UnknownSession."""

    def label_session(self, session_id: str, labels: SessionLabels) -> SessionInfo:
        """Set the labels given (fields left ``None`` keep their value); raises UnknownSession."""

    def start_session(self, suit: str, labels: SessionLabels | None = None) -> SessionInfo:
        """Start a new session for ``suit`` (ending its current one), its file created before
        this returns; raises ValueError for a bad suit name, :class:`RecordingFailed` when the
        file cannot be created (the failed session stays listed) and :class:`RecordingCapacity`
        when the recorder records as many suits as it allows."""

    def stop_session(self, session_id: str) -> SessionInfo:
        """End a recording session; raises UnknownSession."""

    def delete_session(self, session_id: str) -> None:
        """Delete a finished session's file; raises UnknownSession or SessionBusy."""

    def session_path(self, session_id: str) -> Path:
        """The MCAP file of a session (inside the sessions directory); raises UnknownSession."""

    def recording_status(self) -> dict:
        """Recorder health: recording or not, error, queue depth, drops (for status/metrics)."""


class SessionService(SessionStore, Protocol):
    """A :class:`SessionStore` with the analyses and exports of its sessions (what the API serves).

    ``server.offline.service.RecordedSessions`` implements it over the recorder.
    """

    def session_analysis(self, session_id: str) -> dict:
        """Analytics summary (per joint range of motion, per segment data quality)."""

    def session_export(self, session_id: str, fmt: str) -> Path:
        """A file of the session in ``fmt`` (bvh, csv, sto), made on demand and cached; raises
        UnknownSession, or ValueError (unknown format, nothing to export)."""

    def analysis_job(self, session_id: str) -> HeavyJob:
        """The analysis as a :class:`HeavyJob` (its result: what ``session_analysis`` returns);
        raises UnknownSession, or :class:`JobsBusy`."""

    def comparison_job(self, session_ids: list[str], labels: list[str] | None = None) -> HeavyJob:
        """The comparison of the sessions, the first the reference, as a :class:`HeavyJob` (its
        result: the ``server.schemas.SessionComparison`` dict); raises UnknownSession or
        :class:`InvalidComparison`."""

    def export_job(self, session_id: str, fmt: str) -> HeavyJob:
        """The export as a :class:`HeavyJob` (its result: the file's path); raises
        UnknownSession, ValueError (unknown format) or :class:`JobsBusy`."""
