"""``GET /metrics``: Prometheus text format (runtime counters, streams, HTTP requests)."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Request
from fastapi.responses import PlainTextResponse

from api.auth import require_read
from api.deps import ERR_READ, Hub, View
from api.metrics import render

router = APIRouter(tags=["metrics"])

# errors are JSON bodies although the metrics themselves are text: say so in the OpenAPI document
_ERRORS = {code: {**spec, "content": {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorBody"}}}}
           for code, spec in ERR_READ.items()}


class PrometheusText(PlainTextResponse):
    media_type = "text/plain; version=0.0.4; charset=utf-8"


@router.get("/metrics", response_class=PrometheusText, dependencies=[Depends(require_read)],
            responses=_ERRORS, summary="Prometheus metrics (text format 0.0.4)")
async def metrics(request: Request, view: View, hub: Hub) -> PrometheusText:
    runtime = dict(view.metrics())
    sessions = request.app.state.sessions
    if sessions is not None and hasattr(sessions, "recording_status"):
        for key, value in dict(sessions.recording_status()).items():
            runtime[f"recording_{key}"] = value
    return PrometheusText(render(runtime, hub, request.app.state.http_counts))
