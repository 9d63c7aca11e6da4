"""Request and response models that belong to the HTTP layer only.

The frame, status and calibration models live in :mod:`server.schemas` (the single source of
the published schema); this module adds only what exists because there is an HTTP API: request
bodies, the error body, the health answer and one composed segment view.  It must never
redefine a model that :mod:`server.schemas` already has.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

from server.schemas import (MAX_HEIGHT_M, MAX_LENGTH_M, MAX_LENGTHS, MIN_HEIGHT_M, MIN_LENGTH_M, NAME_MAX_LEN,
                            NAME_PATTERN, CalibrationPose, SegmentPose, SegmentStats)



class ErrorBody(BaseModel):
    """Every error answer of the API has this shape."""

    error: str = Field(description="short snake_case code, e.g. unknown_suit, invalid_request")
    message: str = Field(description="what was wrong and what to do about it")
    details: list[dict] | None = Field(default=None, description="per-field problems (422 only)")


class Health(BaseModel):
    status: Literal["ok"] = "ok"
    version: str
    time: float = Field(description="server time, seconds since the Unix epoch")
    suits: int = Field(description="number of suits this server owns")
    demo: bool = Field(description="demo mode: every endpoint open, loopback only")
    auth: dict[str, bool] = Field(description="which tokens are configured: admin, read")
    server_id: str | None = Field(default=None, description="this server's id on the zenoh network")
    standby: dict[str, list[str]] = Field(default_factory=dict,
                                          description="ownership conflicts: suits this server would fuse but "
                                                      "another server owns → the owners (it takes them over "
                                                      "when their owner goes)")


class CalibrateRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    pose: CalibrationPose = Field(
        description="n-pose or t-pose (subject stands still in that pose) or heading-reset "
                    "(re-aligns the common heading, any still posture)"
    )


class BodyModelSpec(BaseModel):
    """A suit's body model: a preset of the skeleton package scaled to the subject's height, with
    measured segment lengths in place of the height-scaled ones."""

    model_config = ConfigDict(extra="forbid")

    preset: str = Field(
        pattern=NAME_PATTERN,
        max_length=NAME_MAX_LEN,
        description="body model preset: full_body, lower_body, upper_body or arm",
        examples=["full_body"],
    )
    height_m: float = Field(ge=MIN_HEIGHT_M, le=MAX_HEIGHT_M,
                            description=f"subject height in metres, {MIN_HEIGHT_M:g}–{MAX_HEIGHT_M:g}")
    # segment names are checked by the runtime against the preset (422 invalid_body_model naming it)
    lengths: dict[str, Annotated[float, Field(ge=MIN_LENGTH_M, le=MAX_LENGTH_M)]] | None = Field(
        default=None, max_length=MAX_LENGTHS,
        description=f"measured segment lengths, segment → metres ({MIN_LENGTH_M:g}–{MAX_LENGTH_M:g}), at most "
                    f"{MAX_LENGTHS}, segments of the preset only; the others stay height-scaled.  Left out: "
                    f"the lengths measured before stay while the preset stays; {{}}: none",
        examples=[{"thigh_l": 0.46, "thigh_r": 0.46}],
    )


class BodyModelState(BaseModel):
    """A suit's body model as the runtime uses it: every segment's length and which are measured."""

    preset: str = Field(description="body model preset", examples=["full_body"])
    height_m: float = Field(description="subject height in metres")
    lengths: dict[str, float] = Field(description="every segment of the model → its length in metres "
                                                  "(measured, else scaled to height_m)")
    measured: list[str] = Field(description="the segments whose length in lengths was measured")


class SegmentDetail(BaseModel):
    """One segment of a suit: live statistics and its part of the latest frame."""

    suit: str
    name: str
    stats: SegmentStats
    pose: SegmentPose | None = Field(default=None, description="None before the first frame")
    frame_seq: int | None = Field(default=None, description="sequence number of that frame")
