"""``POST /api/v1/suits/{suit}/events``: a labelled marker in the suit's recording.

The marker is recorded as event kind ``marker`` (data ``label``, ``source: api``) at the time
given or now; the runtime bounds it (label length, time near now, markers per second per suit:
``server.live.sync``).
"""

from __future__ import annotations

import math

from fastapi import APIRouter, Depends
from pydantic import BaseModel, Field

from api.auth import require_admin
from api.deps import ERR_ADMIN, SuitName, View
from api.errors import ApiError
from api.models import ErrorBody
from server.interface import TooManyMarkers

router = APIRouter(tags=["events"])

LABEL_MAX_LEN = 64  # server.live.sync.LABEL_MAX_LEN (api never imports server.live)


class MarkerRequest(BaseModel):
    label: str = Field(min_length=1, max_length=LABEL_MAX_LEN, pattern=r"^[^\x00-\x1f\x7f-\x9f]+$",
                       description=f"what happened (1–{LABEL_MAX_LEN} characters, no control characters)")
    time: float | None = Field(default=None, description="server wall-clock time of the marker, s since the Unix "
                                                         "epoch (within 300 s of now); none: now")


class RecordedEvent(BaseModel):
    suit: str
    kind: str = Field(description="always 'marker'")
    time: float = Field(description="s since the Unix epoch (server wall clock)")
    data: dict = Field(description="the event's recorded data: label, source ('api')")


@router.post("/suits/{suit}/events", response_model=RecordedEvent, status_code=201,
             dependencies=[Depends(require_admin)],
             responses={**ERR_ADMIN, 429: {"model": ErrorBody, "description": "too many markers for this suit "
                                                                               "in the last second"}},
             summary="Record a marker in the suit's session")
def post_event(suit: SuitName, body: MarkerRequest, view: View) -> RecordedEvent:
    if body.time is not None and not math.isfinite(body.time):
        raise ApiError(422, "invalid_event", "the marker time must be a finite number")
    try:
        event = view.mark(suit, body.label, body.time)
    except TooManyMarkers as exc:
        retry = max(1, math.ceil(exc.retry_after_s))
        raise ApiError(429, "too_many_markers", str(exc), headers={"Retry-After": str(retry)}) from exc
    except ValueError as exc:
        raise ApiError(422, "invalid_event", str(exc) or "the marker was refused") from exc
    return RecordedEvent(**event)
