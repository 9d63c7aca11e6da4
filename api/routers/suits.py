"""Suits, their latest pose and their segments (read endpoints)."""

from __future__ import annotations

from fastapi import APIRouter, Depends

from api.auth import require_read
from api.deps import ERR_READ, ERR_SUIT, SegmentName, SuitName, View
from api.errors import ApiError
from api.models import SegmentDetail
from server.schemas import SkeletonFrame, SuitStatus

router = APIRouter(tags=["suits"], dependencies=[Depends(require_read)])


@router.get("/suits", response_model=list[SuitStatus], responses=ERR_READ,
            summary="Every suit with its segments, rates, drops and calibration state")
async def list_suits(view: View) -> list[SuitStatus]:
    return view.suits()


@router.get("/suits/{suit}", response_model=SuitStatus, responses=ERR_SUIT, summary="One suit")
async def get_suit(suit: SuitName, view: View) -> SuitStatus:
    return view.suit(suit)


@router.get("/suits/{suit}/pose", response_model=SkeletonFrame, responses=ERR_SUIT,
            summary="The latest skeleton frame of a suit")
async def get_pose(suit: SuitName, view: View) -> SkeletonFrame:
    frame = view.latest_frame(suit)
    if frame is None:
        raise ApiError(404, "no_frame_yet",
                       f"suit {suit!r} has produced no frame yet; check that its nodes are publishing "
                       f"(GET /api/v1/suits/{suit} shows each segment's status)")
    return frame


@router.get("/suits/{suit}/segments/{segment}", response_model=SegmentDetail,
            responses={**ERR_SUIT, 404: {"description": "unknown suit or segment"}},
            summary="One segment: live statistics and its part of the latest frame")
async def get_segment(suit: SuitName, segment: SegmentName, view: View) -> SegmentDetail:
    status = view.suit(suit)
    stats = next((s for s in status.segments if s.name == segment), None)
    if stats is None:
        names = ", ".join(s.name for s in status.segments) or "none"
        raise ApiError(404, "unknown_segment",
                       f"suit {suit!r} has no segment {segment!r}; its segments are: {names}")
    frame = view.latest_frame(suit)
    pose = frame.segments.get(segment) if frame is not None else None
    return SegmentDetail(suit=suit, name=segment, stats=stats, pose=pose,
                         frame_seq=frame.seq if pose is not None else None)
