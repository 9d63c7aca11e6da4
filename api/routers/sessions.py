"""``/api/v1/sessions``: list, inspect, label, start, stop, download, delete and analyse sessions.

Routes only translate HTTP to the ``server.interface.SessionService`` protocol (the store is the
:data:`api.deps.Sessions` dependency: 503 while the server records nothing): ids are validated
by the path pattern and again by the store (no path traversal), errors become JSON answers.
Reads need the read token (when one is configured), changes the admin token.  This module must
never open session files itself except through the path the store returns.
"""

from __future__ import annotations

import logging
from typing import Annotated, Literal

from fastapi import APIRouter, Depends, Path, Query
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, Response
from pydantic import BaseModel, Field

from api.auth import require_admin, require_read
from api.deps import ERR_ADMIN, ERR_READ, Sessions
from api.errors import ApiError
from api.models import ErrorBody
from server.interface import SessionBusy, SessionInfo, SessionLabels, UnknownSession
from server.schemas import NAME_MAX_LEN, NAME_PATTERN, SessionAnalysis

log = logging.getLogger("bodycap.api.sessions")

router = APIRouter(tags=["sessions"])

SessionId = Annotated[str, Path(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,200}$", max_length=201,
                                description="session id (the MCAP file name without .mcap)")]

_OFF = {503: {"model": ErrorBody, "description": "this server does not record sessions"}}
_ERR_LIST = {**ERR_READ, **_OFF}
_ERR_START = {**ERR_ADMIN, **_OFF}
_ERR_SESSION_READ = {**ERR_READ, **_OFF, 404: {"model": ErrorBody, "description": "unknown session"},
                     409: {"model": ErrorBody, "description": "the session is recording or unreadable"}}
_ERR_SESSION_ADMIN = {**ERR_ADMIN, **_OFF, 404: {"model": ErrorBody, "description": "unknown session"},
                      409: {"model": ErrorBody, "description": "the session is recording or unreadable"}}


class StartSession(BaseModel):
    suit: str = Field(pattern=NAME_PATTERN, max_length=NAME_MAX_LEN, description="suit to record")
    labels: SessionLabels | None = None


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
    except (ValueError, OSError) as exc:  # e.g. a file that is not a readable session
        raise ApiError(409, "session_unreadable", f"the session file cannot be read: {exc}") from None


@router.get("/sessions", response_model=list[SessionInfo], responses=_ERR_LIST,
            dependencies=[Depends(require_read)], summary="Recorded and recording sessions, newest first")
async def list_sessions(s: Sessions) -> list[SessionInfo]:
    return await run_in_threadpool(s.list_sessions)


@router.post("/sessions", response_model=SessionInfo, status_code=201, responses=_ERR_START,
             dependencies=[Depends(require_admin)],
             summary="Start a new session for a suit (ends its current one)")
async def start_session(body: StartSession, s: Sessions) -> SessionInfo:
    try:
        return await run_in_threadpool(s.start_session, body.suit, body.labels)
    except ValueError as exc:
        raise ApiError(422, "invalid_suit", str(exc)) from None


@router.get("/sessions/{session_id}", response_model=SessionInfo, responses=_ERR_SESSION_READ,
            dependencies=[Depends(require_read)], summary="One session")
async def get_session(session_id: SessionId, s: Sessions) -> SessionInfo:
    return await call(s.get_session, session_id)


@router.patch("/sessions/{session_id}", response_model=SessionInfo, responses=_ERR_SESSION_ADMIN,
              dependencies=[Depends(require_admin)],
              summary="Set labels (subject, trial, notes); omitted fields keep their value")
async def label_session(session_id: SessionId, labels: SessionLabels, s: Sessions) -> SessionInfo:
    return await call(s.label_session, session_id, labels)


@router.post("/sessions/{session_id}/stop", response_model=SessionInfo, responses=_ERR_SESSION_ADMIN,
             dependencies=[Depends(require_admin)], summary="Stop recording a session")
async def stop_session(session_id: SessionId, s: Sessions) -> SessionInfo:
    return await call(s.stop_session, session_id)


@router.delete("/sessions/{session_id}", status_code=204, responses=_ERR_SESSION_ADMIN,
               dependencies=[Depends(require_admin)], summary="Delete a finished session's file")
async def delete_session(session_id: SessionId, s: Sessions) -> Response:
    await call(s.delete_session, session_id)
    return Response(status_code=204)


@router.get("/sessions/{session_id}/file", responses=_ERR_SESSION_READ,
            dependencies=[Depends(require_read)], response_class=FileResponse,
            summary="Download the session's MCAP file")
async def session_file(session_id: SessionId, s: Sessions) -> FileResponse:
    info = await call(s.get_session, session_id)
    if info.state in ("recording", "stopping"):
        raise ApiError(409, "session_recording",
                       f"session {session_id} is still recording; stop it first "
                       f"(POST /api/v1/sessions/{session_id}/stop)")
    path = await call(s.session_path, session_id)
    return FileResponse(path, media_type="application/octet-stream", filename=path.name)


@router.get("/sessions/{session_id}/export", responses=_ERR_SESSION_READ,
            dependencies=[Depends(require_read)], response_class=FileResponse,
            summary="The session's segment orientations as BVH, CSV (with joint angles) or OpenSim .sto")
async def session_export(session_id: SessionId, s: Sessions,
                         format: Literal["bvh", "csv", "sto"] = Query(description="bvh | csv | sto")) -> FileResponse:
    info = await call(s.get_session, session_id)
    if info.state in ("recording", "stopping"):
        raise ApiError(409, "session_recording", f"session {session_id} is still recording; "
                       "exports are available once it has ended")
    path = await call(s.session_export, session_id, format)
    media = {"csv": "text/csv", "bvh": "text/plain", "sto": "text/plain"}[format]
    return FileResponse(path, media_type=media, filename=f"{session_id}.{format}")


@router.get("/sessions/{session_id}/analysis", response_model=SessionAnalysis, responses=_ERR_SESSION_READ,
            dependencies=[Depends(require_read)],
            summary="Analytics: per joint range of motion, per segment data quality")
async def session_analysis(session_id: SessionId, s: Sessions) -> SessionAnalysis:
    info = await call(s.get_session, session_id)
    if info.state in ("recording", "stopping"):
        raise ApiError(409, "session_recording", f"session {session_id} is still recording; "
                       "analysis is available once it has ended")
    try:
        summary = await call(s.session_analysis, session_id)
    except ApiError:
        raise
    except Exception as exc:  # noqa: BLE001 — a file this analysis cannot read: say so, log why
        log.exception("analysis of session %s failed", session_id)
        raise ApiError(409, "session_unreadable",
                       f"session {session_id} could not be analysed: {type(exc).__name__}: {exc}") from None
    return SessionAnalysis.model_validate(summary)
