"""Shared state of the app as FastAPI dependencies (the runtime view, the frame hub, the sessions).

Route functions get what they need from here instead of from globals; this module must never
hold state of its own.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Path, Request

from api.errors import ApiError
from api.models import ErrorBody
from api.streaming import FrameHub
from server.interface import RuntimeView, SessionService
from server.protocol.keys import NAME_CHARS, NAME_MAX_LEN, NAME_PATTERN


def get_view(request: Request) -> RuntimeView:
    return request.app.state.view


def get_hub(request: Request) -> FrameHub:
    return request.app.state.hub


def get_sessions(request: Request) -> SessionService:
    """The recorded sessions (``server.interface.SessionService``); 503 when the server records none."""
    store = getattr(request.app.state, "sessions", None)
    if store is None:
        raise ApiError(503, "sessions_unavailable",
                       "this server does not record sessions (started without a sessions directory)")
    return store


View = Annotated[RuntimeView, Depends(get_view)]
Hub = Annotated[FrameHub, Depends(get_hub)]
Sessions = Annotated[SessionService, Depends(get_sessions)]
_NAME_RULE = f"1–{NAME_MAX_LEN} of [{NAME_CHARS}]"
SuitName = Annotated[str, Path(pattern=NAME_PATTERN, max_length=NAME_MAX_LEN, description=f"suit name, {_NAME_RULE}")]
SegmentName = Annotated[str, Path(pattern=NAME_PATTERN, max_length=NAME_MAX_LEN,
                                  description=f"segment name, {_NAME_RULE}")]

#: OpenAPI documentation of the error answers, per kind of route
ERR_READ = {401: {"model": ErrorBody, "description": "read token required"},
            403: {"model": ErrorBody, "description": "token not valid"},
            422: {"model": ErrorBody, "description": "invalid request"}}
ERR_SUIT = {**ERR_READ, 404: {"model": ErrorBody, "description": "unknown suit"}}
ERR_ADMIN = {401: {"model": ErrorBody, "description": "admin token required (or none configured)"},
             403: {"model": ErrorBody, "description": "token is not the admin token"},
             404: {"model": ErrorBody, "description": "unknown suit"},
             422: {"model": ErrorBody, "description": "invalid request"}}
