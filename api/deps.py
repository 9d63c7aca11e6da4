"""Shared state of the app as FastAPI dependencies (the runtime view, the frame hub).

Route functions get what they need from here instead of from globals; this module must never
hold state of its own.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Path, Request

from api.errors import ApiError
from api.models import ErrorBody
from api.streaming import FrameHub
from server.interface import RuntimeView
from server.schemas import NAME_PATTERN


def get_view(request: Request) -> RuntimeView:
    return request.app.state.view


def get_hub(request: Request) -> FrameHub:
    return request.app.state.hub


def get_sessions(request: Request):
    """The session store (``server.interface.SessionStore``); 503 when recording is off."""
    store = request.app.state.sessions
    if store is None:
        raise ApiError(503, "sessions_unavailable",
                       "this server does not record sessions (started without a session store)")
    return store


View = Annotated[RuntimeView, Depends(get_view)]
Hub = Annotated[FrameHub, Depends(get_hub)]
SuitName = Annotated[str, Path(pattern=NAME_PATTERN, max_length=64, description="suit name, [a-z0-9_-]+")]
SegmentName = Annotated[str, Path(pattern=NAME_PATTERN, max_length=64, description="segment name, [a-z0-9_-]+")]

#: OpenAPI documentation of the error answers, per kind of route
ERR_READ = {401: {"model": ErrorBody, "description": "read token required"},
            403: {"model": ErrorBody, "description": "token not valid"},
            422: {"model": ErrorBody, "description": "invalid request"}}
ERR_SUIT = {**ERR_READ, 404: {"model": ErrorBody, "description": "unknown suit"}}
ERR_ADMIN = {401: {"model": ErrorBody, "description": "admin token required (or none configured)"},
             403: {"model": ErrorBody, "description": "token is not the admin token"},
             404: {"model": ErrorBody, "description": "unknown suit"},
             422: {"model": ErrorBody, "description": "invalid request"}}
