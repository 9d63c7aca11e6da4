"""``GET``/``PUT /api/v1/suits/{suit}/body``: the body model preset, the subject's height and the
measured segment lengths (the others scaled to the height)."""

from __future__ import annotations

from fastapi import APIRouter, Depends

from api.auth import require_admin, require_read
from api.deps import ERR_ADMIN, ERR_SUIT, SuitName, View
from api.errors import ApiError
from api.models import BodyModelSpec, BodyModelState

router = APIRouter(tags=["body"])


def _state(view, suit: str) -> BodyModelState:
    preset, height_m = view.body(suit)
    lengths, measured = view.body_lengths(suit)
    return BodyModelState(preset=preset, height_m=height_m, lengths=lengths, measured=measured)


@router.get("/suits/{suit}/body", response_model=BodyModelState, responses=ERR_SUIT,
            dependencies=[Depends(require_read)], summary="The suit's body model and segment lengths")
async def get_body(suit: SuitName, view: View) -> BodyModelState:
    return _state(view, suit)


@router.put("/suits/{suit}/body", response_model=BodyModelState, responses=ERR_ADMIN,
            dependencies=[Depends(require_admin)], summary="Change the suit's body model or segment lengths")
def put_body(suit: SuitName, body: BodyModelSpec, view: View) -> BodyModelState:
    try:
        view.set_body(suit, body.preset, body.height_m, body.lengths)
    except ValueError as exc:
        raise ApiError(422, "invalid_body_model", str(exc) or "the body model was refused") from exc
    return _state(view, suit)
