"""``/api/v1/suits/{suit}/segments/{segment}/magcal``: a segment's magnetometer calibration.

``GET`` shows it (with its state: applied, or stale when the node's samples carry another clock
id), ``PUT`` installs an entry of ``bodycap magcal``'s output, ``DELETE`` removes it, ``POST
.../magcal/fit?seconds=N`` fits one from the segment's live magnetometer samples of the last N s
and installs it.  While applied, the offset follows a slow drift unless the entry says ``"track":
false``; ``GET`` shows the tracked offset.  A refusal (malformed document, another clock id than the node's, a calibration
movement that was not enough) answers 422 with the reason; nothing is stored then.
"""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Depends, Query
from pydantic import BaseModel, Field, StrictBool

from api.auth import require_admin, require_read
from api.deps import ERR_ADMIN, ERR_SUIT, SegmentName, SuitName, View
from api.errors import ApiError
from api.models import ErrorBody
from server.interface import UnknownSegment

router = APIRouter(tags=["magnetometer calibration"])

ERR_SEGMENT = {404: {"model": ErrorBody, "description": "unknown suit or segment"}}


class MagCalibrationDoc(BaseModel):
    """``estimators.magcal.MagCalibration.to_dict()``: ``corrected = matrix @ (raw - offset_ut)``."""

    offset_ut: list[float] = Field(min_length=3, max_length=3, description="hard-iron offset, µT")
    matrix: list[Annotated[list[float], Field(min_length=3, max_length=3)]] = Field(min_length=3, max_length=3, description="soft-iron correction (3x3)")
    field_norm_ut: float = Field(description="norm of the corrected field, µT")
    coverage: float | None = Field(default=None, description="share of the 26 direction bins covered (0-1)")
    residual_ut: float | None = Field(default=None, description="RMS of |corrected| - field norm, µT")
    residual_rel: float | None = None
    spread: float | None = None
    samples: int = Field(default=0, ge=0)
    nonfinite: int = Field(default=0, ge=0)
    node_id: str | None = Field(default=None, max_length=200)
    clock_id: str | None = Field(default=None, max_length=20)


class MagCalEntry(BaseModel):
    """One segment's entry of ``bodycap magcal``'s output."""

    clock_id: int | None = Field(default=None, ge=0, lt=2**32,
                                 description="clock id of the node it was made for (null: the node's current one)")
    calibration: MagCalibrationDoc
    track: StrictBool = Field(default=True, description="the hard-iron offset follows a slow drift while applied "
                                                  "(docs/accuracy.md, \"Magnetometer calibration\")")


class MagCalState(MagCalEntry):
    segment: str
    state: Literal["applied", "stale"]
    offset_tracked_ut: list[float] | None = Field(default=None, min_length=3, max_length=3,
                                                  description="the hard-iron offset applied, µT: the fitted one "
                                                              "followed by the tracking")
    tracked_moved_ut: float | None = Field(default=None, description="distance of offset_tracked_ut from the "
                                                                     "fitted offset_ut, µT")
    tracked_updates: int = Field(default=0, ge=0, description="samples that moved the tracked offset since it "
                                                              "started (installation or clock-id change)")


def _call(fn, *args):
    try:
        return fn(*args)
    except UnknownSegment as exc:
        raise ApiError(404, "unknown_segment", str(exc.args[0] if exc.args else exc)) from exc
    except ValueError as exc:
        raise ApiError(422, "magcal_refused", str(exc) or "the magnetometer calibration was refused") from exc


@router.get("/suits/{suit}/segments/{segment}/magcal", response_model=MagCalState,
            responses={**ERR_SUIT, **ERR_SEGMENT}, dependencies=[Depends(require_read)],
            summary="A segment's magnetometer calibration and its quality")
def get_magcal(suit: SuitName, segment: SegmentName, view: View) -> MagCalState:
    shown = _call(view.magcal, suit, segment)
    if shown is None:
        raise ApiError(404, "no_magcal", f"segment {suit}/{segment} has no magnetometer calibration")
    return MagCalState(**shown)


@router.put("/suits/{suit}/segments/{segment}/magcal", response_model=MagCalState,
            responses={**ERR_ADMIN, **ERR_SEGMENT}, dependencies=[Depends(require_admin)],
            summary="Install a magnetometer calibration (an entry of bodycap magcal's output)")
def put_magcal(suit: SuitName, segment: SegmentName, body: MagCalEntry, view: View) -> MagCalState:
    return MagCalState(**_call(view.set_magcal, suit, segment, body.model_dump()))


@router.delete("/suits/{suit}/segments/{segment}/magcal", status_code=204,
               responses={**ERR_ADMIN, **ERR_SEGMENT}, dependencies=[Depends(require_admin)],
               summary="Remove a segment's magnetometer calibration")
def delete_magcal(suit: SuitName, segment: SegmentName, view: View) -> None:
    if not _call(view.clear_magcal, suit, segment):
        raise ApiError(404, "no_magcal", f"segment {suit}/{segment} has no magnetometer calibration")


@router.post("/suits/{suit}/segments/{segment}/magcal/fit", response_model=MagCalState,
             responses={**ERR_ADMIN, **ERR_SEGMENT}, dependencies=[Depends(require_admin)],
             summary="Fit a magnetometer calibration from the last seconds of live samples and install it")
def fit_magcal(suit: SuitName, segment: SegmentName, view: View,
               seconds: float = Query(30.0, gt=0, le=60, description="how many seconds back (≤ 60)")) -> MagCalState:
    # a plain def: the fit runs in the thread pool
    return MagCalState(**_call(view.fit_magcal, suit, segment, seconds))
