"""JSON error answers: every failure the API can report has a code and an actionable message.

Handlers here turn :class:`ApiError`, the runtime's own errors (:class:`UnknownSuit`,
:class:`CalibrationRefused`), validation errors and unknown routes into :class:`ErrorBody`
JSON.  Anything unexpected is logged with its traceback and answered with a JSON 500 that
names no internals; this module must never let an HTML or plain-text error page through.
"""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from server.interface import CalibrationRefused, UnknownSuit

log = logging.getLogger("bodycap.api")


class ApiError(Exception):
    """An error with an HTTP status, a snake_case code and a message a user can act on."""

    def __init__(self, status: int, error: str, message: str, headers: dict[str, str] | None = None):
        super().__init__(message)
        self.status = status
        self.error = error
        self.message = message
        self.headers = headers


def unknown_suit(suit: str) -> ApiError:
    return ApiError(404, "unknown_suit",
                    f"no suit {suit!r} on this server; GET /api/v1/suits lists the suits it owns")


def error_response(status: int, error: str, message: str, details=None, headers=None) -> JSONResponse:
    body = {"error": error, "message": message}
    if details is not None:
        body["details"] = details
    return JSONResponse(body, status_code=status, headers=headers)


_STATUS_CODES = {400: "bad_request", 401: "unauthorized", 403: "forbidden", 404: "not_found",
                 405: "method_not_allowed", 406: "not_acceptable", 409: "conflict",
                 413: "too_large", 415: "unsupported_media_type", 422: "invalid_request",
                 429: "too_many_requests", 503: "unavailable"}


def _clean_details(errors) -> list[dict]:
    details = []
    for item in errors:
        details.append({
            "loc": [str(part) for part in item.get("loc", ())],
            "msg": str(item.get("msg", "")),
            "type": str(item.get("type", "")),
        })
    return details


def _only_closed_streams(exc: BaseException) -> bool:
    """True for an (exception group of) anyio broken/closed stream errors only."""
    import anyio

    if isinstance(exc, BaseExceptionGroup):
        return all(_only_closed_streams(e) for e in exc.exceptions)
    return isinstance(exc, (anyio.BrokenResourceError, anyio.ClosedResourceError))


def install(app: FastAPI) -> None:
    """Register the JSON error handlers on ``app``."""

    @app.exception_handler(ApiError)
    async def _api_error(request: Request, exc: ApiError):
        return error_response(exc.status, exc.error, exc.message, headers=exc.headers)

    @app.exception_handler(UnknownSuit)
    async def _unknown_suit(request: Request, exc: UnknownSuit):
        suit = exc.args[0] if exc.args else "?"
        err = unknown_suit(str(suit))
        return error_response(err.status, err.error, err.message)

    @app.exception_handler(CalibrationRefused)
    async def _refused(request: Request, exc: CalibrationRefused):
        return error_response(409, "calibration_refused", str(exc) or "calibration was refused")

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError):
        details = _clean_details(exc.errors())
        where = ", ".join(".".join(d["loc"]) + ": " + d["msg"] for d in details[:5])
        return error_response(422, "invalid_request",
                              f"the request is invalid ({where}); see the OpenAPI at /docs",
                              details=details)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException):
        code = _STATUS_CODES.get(exc.status_code, "http_error")
        message = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
        if exc.status_code == 404 and message == "Not Found":
            message = f"no such endpoint {request.url.path}; the API lives under /api/v1 (see /docs)"
        elif exc.status_code == 405:
            message = f"{request.method} is not allowed on {request.url.path}; see /docs"
        return error_response(exc.status_code, code, message, headers=getattr(exc, "headers", None))

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception):
        if _only_closed_streams(exc):  # a stream cut under a client that stopped reading
            log.info("stream to a stalled client closed on %s", request.url.path)
        else:
            log.exception("unexpected error on %s %s", request.method, request.url.path)
        return error_response(500, "internal_error",
                              "the server failed on this request; the log has the details")
