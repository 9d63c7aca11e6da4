"""``GET``/``PUT /api/v1/suits/{suit}/body``: the body model preset and the subject's height."""

from __future__ import annotations

from fastapi import APIRouter, Depends

from api.auth import require_admin, require_read
from api.deps import ERR_ADMIN, ERR_SUIT, SuitName, View
from api.errors import ApiError
from api.models import BodyModelSpec

router = APIRouter(tags=["body"])


@router.get("/suits/{suit}/body", response_model=BodyModelSpec, responses=ERR_SUIT,
            dependencies=[Depends(require_read)], summary="The suit's body model")
async def get_body(suit: SuitName, view: View) -> BodyModelSpec:
    preset, height_m = view.body(suit)
    return BodyModelSpec(preset=preset, height_m=height_m)


@router.put("/suits/{suit}/body", response_model=BodyModelSpec, responses=ERR_ADMIN,
            dependencies=[Depends(require_admin)], summary="Change the suit's body model")
def put_body(suit: SuitName, body: BodyModelSpec, view: View) -> BodyModelSpec:
    try:
        view.set_body(suit, body.preset, body.height_m)
    except ValueError as exc:
        raise ApiError(422, "invalid_body_model", str(exc) or "the body model was refused") from exc
    preset, height_m = view.body(suit)
    return BodyModelSpec(preset=preset, height_m=height_m)
