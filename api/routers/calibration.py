"""``POST /api/v1/suits/{suit}/calibrate``: N-pose, T-pose or heading reset on the live window."""

from __future__ import annotations

from fastapi import APIRouter, Depends

from api.auth import require_admin
from api.deps import ERR_ADMIN, SuitName, View
from api.models import CalibrateRequest, ErrorBody
from server.schemas import CalibrationReport

router = APIRouter(tags=["calibration"])


@router.post("/suits/{suit}/calibrate", response_model=CalibrationReport,
             dependencies=[Depends(require_admin)],
             responses={**ERR_ADMIN, 409: {"model": ErrorBody,
                                           "description": "refused: subject moving, sensor missing"}},
             summary="Calibrate a suit on its live window")
def calibrate(suit: SuitName, body: CalibrateRequest, view: View) -> CalibrationReport:
    # a plain def: the calibration solves on the live window, so it runs in the thread pool
    return view.calibrate(suit, body.pose)
