"""``/api/v1/sessions``: list, inspect, label, start, stop, download, delete, analyse and compare sessions.

Routes only translate HTTP to the ``server.interface.SessionService`` protocol (the store is the
:data:`api.deps.Sessions` dependency: 503 while the server records nothing): ids are validated
by the path pattern and again by the store (no path traversal), errors become JSON answers.
Reads need the read token (when one is configured), changes the admin token.  This module must
never open session files itself except through the path the store returns.

Heavy reads (analysis, comparison, export, file download) are rate-limited per token (per client
address without one): a token bucket of :class:`HeavyRateLimit` (``app.state.heavy_rate_limit``,
default 20 requests a minute), 429 with ``Retry-After`` beyond it.  The listing has a bucket of
its own (``app.state.list_rate_limit``, default 20 a second): cheap per call, it still runs in
the live process, and clients looping on it would take the interpreter from the frame thread.  Analyses, comparisons and
exports run as the service's jobs in child processes; the route waits for the job and kills it
when the client disconnects.  ``/sessions/compare`` is declared before ``/sessions/{id}``, which
would otherwise take ``compare`` for a session id.
"""

from __future__ import annotations

import hashlib
import logging
import math
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Annotated, Literal

import anyio
from fastapi import APIRouter, Body, Depends, Path, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, Response
from pydantic import BaseModel, ConfigDict, Field

from api.auth import require_admin, require_read, token_from
from api.deps import ERR_ADMIN, ERR_READ, Sessions, View
from api.errors import ApiError
from api.models import ErrorBody
from server.interface import (
    InvalidComparison, JobsBusy, RecordingCapacity, RecordingFailed, SessionBusy, SessionInfo, SessionLabels, UnknownSession,
)
from server.schemas import (
    COMPARE_MAX_SESSIONS, NAME_MAX_LEN, NAME_PATTERN, SessionAnalysis, SessionComparison,
)

log = logging.getLogger("bodycap.api.sessions")

router = APIRouter(tags=["sessions"])

_ID = r"[A-Za-z0-9][A-Za-z0-9_.-]{0,200}"
SessionId = Annotated[str, Path(pattern=f"^{_ID}$", max_length=201,
                                description="session id (the MCAP file name without .mcap)")]
# 2 to COMPARE_MAX_SESSIONS ids, comma-separated: the count is part of the schema
COMPARE_IDS_PATTERN = f"^{_ID}(,{_ID}){{1,{COMPARE_MAX_SESSIONS - 1}}}$"

_OFF = {503: {"model": ErrorBody, "description": "this server does not record sessions"}}
_ERR_LIST = {**ERR_READ, **_OFF,
             429: {"model": ErrorBody, "description": "too many listings with this token: retry after "
                   "Retry-After seconds"}}
_ERR_START = {**ERR_ADMIN, **_OFF,
              503: {"model": ErrorBody, "description": "no recording: the session file cannot be created "
                    "(the OS reason in the message), too many suits recording, or no session store"},
              507: {"model": ErrorBody, "description": "no space left for the session file"}}
_ERR_SESSION_READ = {**ERR_READ, **_OFF, 404: {"model": ErrorBody, "description": "unknown session"},
                     409: {"model": ErrorBody, "description": "the session is recording or unreadable"}}
_ERR_SESSION_ADMIN = {**ERR_ADMIN, **_OFF, 404: {"model": ErrorBody, "description": "unknown session"},
                      409: {"model": ErrorBody, "description": "the session is recording or unreadable"}}
_ERR_HEAVY = {**_ERR_SESSION_READ,
              429: {"model": ErrorBody, "description": "too many heavy requests with this token: "
                    "retry after Retry-After seconds"},
              503: {"model": ErrorBody, "description": "every worker for heavy reads is busy (Retry-After), "
                    "the job needed more memory than allowed, or no session store"}}
_ERR_COMPARE = {**_ERR_HEAVY, 422: {"model": ErrorBody, "description": (
    f"fewer than 2 or more than {COMPARE_MAX_SESSIONS} sessions, a malformed or repeated id, or labels "
    "not one per session")}}


class StartSession(BaseModel):
    suit: str = Field(pattern=NAME_PATTERN, max_length=NAME_MAX_LEN, description="suit to record")
    labels: SessionLabels | None = None


class StrictLabels(SessionLabels):
    """The label fields, flat (unknown fields refused)."""

    model_config = ConfigDict(extra="forbid")


class WrappedLabels(BaseModel):
    """``{"labels": {...}}``: the shape ``POST /sessions`` takes (unknown fields refused)."""

    model_config = ConfigDict(extra="forbid")

    labels: StrictLabels = Field(description="the labels to set; omitted fields keep their value")


LabelChange = Annotated[WrappedLabels | StrictLabels,
                        Body(description='{"labels": {"subject", "trial", "notes"}} or the same fields flat')]


def _given(change: WrappedLabels | StrictLabels) -> SessionLabels:
    src = change.labels if isinstance(change, WrappedLabels) else change
    return SessionLabels(subject=src.subject, trial=src.trial, notes=src.notes)


# ------------------------------------------------------------------------------------------
# Rate limit of heavy reads
# ------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class HeavyRateLimit:
    """``requests`` heavy reads per ``per_s`` seconds per token (a token bucket, that burst)."""

    requests: int = 20
    per_s: float = 60.0


class _Buckets:
    """Token buckets by key (a token's hash or a client address); at most ``max_keys`` kept."""

    def __init__(self, limit: HeavyRateLimit, max_keys: int = 10_000):
        self.limit = limit
        self.max_keys = max_keys
        self._buckets: OrderedDict[str, tuple[float, float]] = OrderedDict()  # key → (tokens, time)
        self._lock = threading.Lock()

    def take(self, key: str) -> float:
        """0 when a request is allowed now (and counted), else the seconds until one is."""
        rate = self.limit.requests / self.limit.per_s
        now = time.monotonic()
        with self._lock:
            tokens, then = self._buckets.pop(key, (float(self.limit.requests), now))
            tokens = min(float(self.limit.requests), tokens + (now - then) * rate)
            wait = 0.0 if tokens >= 1.0 else (1.0 - tokens) / rate
            if wait == 0.0:
                tokens -= 1.0
            self._buckets[key] = (tokens, now)
            while len(self._buckets) > self.max_keys:
                self._buckets.popitem(last=False)
        return wait


LIST_RATE_LIMIT = HeavyRateLimit(requests=20, per_s=1.0)


def _buckets(request: Request, kind: str, default: HeavyRateLimit) -> _Buckets:
    state = request.app.state
    limit = getattr(state, f"{kind}_rate_limit", None) or default
    buckets = getattr(state, f"{kind}_buckets", None)
    if buckets is None or buckets.limit != limit:
        buckets = _Buckets(limit)
        setattr(state, f"{kind}_buckets", buckets)
    return buckets


def _limit(request: Request, kind: str, default: HeavyRateLimit, what: str) -> None:
    """429 with Retry-After when the caller's token (else address) is over ``kind``'s limit."""
    token = token_from(request.headers, request.query_params)
    key = ("token:" + hashlib.sha256(token.encode("utf-8", "surrogateescape")).hexdigest() if token
           else "addr:" + (request.client.host if request.client else "?"))
    buckets = _buckets(request, kind, default)
    wait = buckets.take(key)
    if wait > 0:
        limit = buckets.limit
        raise ApiError(429, "too_many_requests",
                       f"more than {limit.requests} {what} in {limit.per_s:g} s with this token: "
                       f"retry in {math.ceil(wait)} s",
                       headers={"Retry-After": str(max(1, math.ceil(wait)))})


async def heavy_limit(request: Request) -> None:
    """Dependency of the heavy read endpoints (after auth): 429 with Retry-After over the limit."""
    _limit(request, "heavy", HeavyRateLimit(), "heavy requests (analysis, comparison, export, file)")


async def list_limit(request: Request) -> None:
    """Dependency of the listing (after auth): its own bucket, :data:`LIST_RATE_LIMIT` by default."""
    _limit(request, "list", LIST_RATE_LIMIT, "session listings")


# ------------------------------------------------------------------------------------------
# Calls into the service
# ------------------------------------------------------------------------------------------

def _unknown(session_id: str) -> ApiError:
    return ApiError(404, "unknown_session",
                    f"no session {session_id!r}; GET /api/v1/sessions lists the recorded sessions")


async def call(fn, *args):
    try:
        return await run_in_threadpool(fn, *args)
    except UnknownSession:
        raise _unknown(str(args[0]) if args else "") from None
    except SessionBusy as exc:
        raise ApiError(409, "session_busy", str(exc)) from None
    except JobsBusy as exc:
        raise ApiError(503, "busy", str(exc), headers={"Retry-After": str(max(1, math.ceil(exc.retry_after_s)))}) from None
    except InvalidComparison as exc:
        raise ApiError(422, "invalid_comparison", str(exc)) from None
    except (ValueError, OSError) as exc:  # e.g. a file that is not a readable session
        raise ApiError(409, "session_unreadable", f"the session file cannot be read: {exc}") from None


async def run_job(request: Request, start, *args, poll_s: float = 0.05):
    """Start a heavy job, wait for it, kill it when the client disconnects; its result."""
    job = await call(start, *args)
    try:
        while not job.poll():
            if await request.is_disconnected():
                job.cancel()
                log.info("client left %s: its job was cancelled", request.url.path)
                raise ApiError(499, "client_closed_request", "the client closed the request")
            await anyio.sleep(poll_s)
    finally:
        if not job.poll():  # the request itself was cancelled (server shutdown)
            job.cancel()
    try:
        return await run_in_threadpool(job.result)
    except MemoryError as exc:
        raise ApiError(503, "job_memory", str(exc)) from None
    except (ValueError, OSError, RuntimeError) as exc:
        raise ApiError(409, "session_unreadable",
                       f"the session could not be read for {request.url.path.rsplit('/', 1)[-1]}: {exc}") from None


async def _finished(s, session_id: str, what: str) -> None:
    info = await call(s.get_session, session_id)
    if info.state in ("recording", "stopping"):
        raise ApiError(409, "session_recording", f"session {session_id} is still recording; "
                       f"{what} once it has ended (POST /api/v1/sessions/{session_id}/stop)")


# ------------------------------------------------------------------------------------------
# Routes
# ------------------------------------------------------------------------------------------

@router.get("/sessions", response_model=list[SessionInfo], responses=_ERR_LIST,
            dependencies=[Depends(require_read), Depends(list_limit)],
            summary="Recorded and recording sessions, newest first")
async def list_sessions(s: Sessions) -> list[SessionInfo]:
    return await run_in_threadpool(s.list_sessions)


@router.post("/sessions", response_model=SessionInfo, status_code=201, responses=_ERR_START,
             dependencies=[Depends(require_admin)],
             summary="Start a new session for a suit (ends its current one)")
async def start_session(body: StartSession, s: Sessions, view: View) -> SessionInfo:
    view.suit(body.suit)  # UnknownSuit: 404 unknown_suit
    try:
        return await run_in_threadpool(s.start_session, body.suit, body.labels)
    except RecordingCapacity as exc:
        raise ApiError(503, "recording_capacity", str(exc)) from None
    except RecordingFailed as exc:
        if exc.no_space:
            raise ApiError(507, "insufficient_storage", str(exc)) from None
        raise ApiError(503, "recording_failed", str(exc)) from None
    except ValueError as exc:
        raise ApiError(422, "invalid_suit", str(exc)) from None


@router.get("/sessions/compare", response_model=SessionComparison, responses=_ERR_COMPARE,
            dependencies=[Depends(require_read), Depends(heavy_limit)],
            summary="Sessions side by side: normalised curves, ROM and gait tables with differences to the first")
async def compare_sessions(
        request: Request, s: Sessions,
        ids: str = Query(pattern=COMPARE_IDS_PATTERN, max_length=COMPARE_MAX_SESSIONS * 202, description=(
            f"session ids, comma-separated, 2 to {COMPARE_MAX_SESSIONS} distinct ones; the first is the reference")),
        labels: str | None = Query(default=None, max_length=1024, description=(
            "labels of the sessions, comma-separated, one per id (default: subject / trial, else the id)"))
) -> SessionComparison:
    wanted = ids.split(",")  # the pattern holds their form and count; unknown ones are 404 first
    for i in wanted:
        await _finished(s, i, "it can be compared")
    names = [x.strip() for x in labels.split(",")] if labels is not None else None
    comparison = await run_job(request, s.comparison_job, wanted, names)
    return SessionComparison.model_validate(comparison)


@router.get("/sessions/{session_id}", response_model=SessionInfo, responses=_ERR_SESSION_READ,
            dependencies=[Depends(require_read)], summary="One session")
async def get_session(session_id: SessionId, s: Sessions) -> SessionInfo:
    return await call(s.get_session, session_id)


@router.patch("/sessions/{session_id}", response_model=SessionInfo, responses=_ERR_SESSION_ADMIN,
              dependencies=[Depends(require_admin)],
              summary="Set labels (subject, trial, notes) as {\"labels\": {...}} or flat; "
                      "omitted fields keep their value")
async def label_session(session_id: SessionId, change: LabelChange, s: Sessions) -> SessionInfo:
    return await call(s.label_session, session_id, _given(change))


@router.post("/sessions/{session_id}/stop", response_model=SessionInfo, responses=_ERR_SESSION_ADMIN,
             dependencies=[Depends(require_admin)], summary="Stop recording a session")
async def stop_session(session_id: SessionId, s: Sessions) -> SessionInfo:
    return await call(s.stop_session, session_id)


@router.delete("/sessions/{session_id}", status_code=204, responses=_ERR_SESSION_ADMIN,
               dependencies=[Depends(require_admin)], summary="Delete a finished session's file")
async def delete_session(session_id: SessionId, s: Sessions) -> Response:
    await call(s.delete_session, session_id)
    return Response(status_code=204)


@router.get("/sessions/{session_id}/file", responses=_ERR_HEAVY,
            dependencies=[Depends(require_read), Depends(heavy_limit)], response_class=FileResponse,
            summary="Download the session's MCAP file")
async def session_file(session_id: SessionId, s: Sessions) -> FileResponse:
    await _finished(s, session_id, "stop it first; the file is available")
    path = await call(s.session_path, session_id)
    return FileResponse(path, media_type="application/octet-stream", filename=path.name)


@router.get("/sessions/{session_id}/export", responses=_ERR_HEAVY,
            dependencies=[Depends(require_read), Depends(heavy_limit)], response_class=FileResponse,
            summary="The session's segment orientations as BVH, CSV (with joint angles), OpenSim .sto or C3D")
async def session_export(request: Request, session_id: SessionId, s: Sessions,
                         format: Literal["bvh", "csv", "sto", "c3d"] = Query(description="bvh | csv | sto | c3d")) -> FileResponse:
    await _finished(s, session_id, "exports are available")
    path = await run_job(request, s.export_job, session_id, format)
    media = {"csv": "text/csv", "bvh": "text/plain", "sto": "text/plain", "c3d": "application/octet-stream"}[format]
    return FileResponse(path, media_type=media, filename=f"{session_id}.{format}")


@router.get("/sessions/{session_id}/analysis", response_model=SessionAnalysis, responses=_ERR_HEAVY,
            dependencies=[Depends(require_read), Depends(heavy_limit)],
            summary="Analytics: per joint range of motion, per segment data quality")
async def session_analysis(request: Request, session_id: SessionId, s: Sessions) -> SessionAnalysis:
    await _finished(s, session_id, "analysis is available")
    summary = await run_job(request, s.analysis_job, session_id)
    return SessionAnalysis.model_validate(summary)
