"""Live frame streams: WebSocket ``/api/v1/suits/{suit}/stream`` and its SSE twin ``/events``.

Both take ``?rate=`` (Hz, downsample) and ``?segments=a,b`` (select segments); the WebSocket
also takes ``?window=`` (credit window, switches flow control on from the start).  The protocol
is in docs/api.md.  Handlers return as soon as the client goes away (a receive task watches for
the disconnect), so a server shutdown never waits on a dead client.  Route bodies only check
input and wire a :class:`api.streaming.Subscriber` to the socket.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import AsyncIterable
from typing import Annotated

from fastapi import APIRouter, Depends, Query, Request, WebSocket
from fastapi.responses import JSONResponse
from fastapi.sse import EventSourceResponse, ServerSentEvent

from api.auth import check_read, require_read, token_from
from api.deps import ERR_SUIT, Hub, SuitName, View
from api.errors import ApiError, unknown_suit
from api.streaming import MAX_WINDOW, find_transport, shrink_send_buffer
from server.interface import UnknownSuit
from server.protocol.keys import NAME_CHARS, NAME_MAX_LEN, NAME_RE

router = APIRouter(tags=["streams"])


def parse_options(view, suit: str, rate: str | None, segments: str | None,
                  window: str | None = None) -> dict:
    """Checked stream options; raises :class:`ApiError` (404 unknown suit/segment, 422 bad value)."""
    try:
        status = view.suit(suit)
    except UnknownSuit:
        raise unknown_suit(suit) from None
    options: dict = {}
    if rate is not None:
        try:
            rate_hz = float(rate)
        except ValueError:
            rate_hz = math.nan
        if not (0 < rate_hz <= 1000):
            raise ApiError(422, "invalid_request", f"rate must be a number of Hz in (0, 1000], not {rate!r}")
        options["rate_hz"] = rate_hz
    if segments is not None:
        names = [s.strip() for s in segments.split(",") if s.strip()]
        bad = [n for n in names if not NAME_RE.match(n)]
        if not names or bad:
            raise ApiError(422, "invalid_request",
                           "segments must be a comma-separated list of segment names, e.g. pelvis,torso")
        known = {s.name for s in status.segments}
        unknown = sorted(set(names) - known)
        if unknown:
            raise ApiError(404, "unknown_segment",
                           f"suit {suit!r} has no segment {', '.join(unknown)}; "
                           f"its segments are: {', '.join(sorted(known)) or 'none'}")
        options["segments"] = frozenset(names)
    if window is not None:
        if not window.isdigit() or not 1 <= int(window) <= MAX_WINDOW:
            raise ApiError(422, "invalid_request", f"window must be an integer in 1..{MAX_WINDOW}")
        options["window"] = int(window)
    return options


async def _deny(websocket: WebSocket, error: ApiError) -> None:
    """Refuse a WebSocket before accepting it: a JSON HTTP answer when the server supports it."""
    if "websocket.http.response" in websocket.scope.get("extensions", {}):
        await websocket.send_denial_response(
            JSONResponse({"error": error.error, "message": error.message}, status_code=error.status,
                         headers=error.headers))
    else:
        await websocket.close(code=1008, reason=error.message[:120])


async def _receive_loop(websocket: WebSocket, sub) -> None:
    while True:
        message = await websocket.receive()
        if message["type"] == "websocket.disconnect":
            sub.close("client")
            return
        text = message.get("text")
        if text is None and message.get("bytes") is not None:
            text = message["bytes"].decode("utf-8", "replace")
        sub.on_client_message(text)


@router.websocket("/suits/{suit}/stream")
async def stream(websocket: WebSocket, suit: str) -> None:
    app = websocket.app
    hub, view = app.state.hub, app.state.view
    error = check_read(app.state.auth, token_from(websocket.headers, websocket.query_params))
    if error is None and not NAME_RE.match(suit):
        error = ApiError(422, "invalid_request", f"suit names are 1–{NAME_MAX_LEN} of [{NAME_CHARS}]")
    options = None
    if error is None:
        q = websocket.query_params
        try:
            options = parse_options(view, suit, q.get("rate"), q.get("segments"), q.get("window"))
        except ApiError as exc:
            error = exc
    if error is not None:
        await _deny(websocket, error)
        return
    transport = find_transport(websocket._send)
    shrink_send_buffer(transport)
    await websocket.accept()
    sub = hub.subscribe(suit, "ws", transport=transport, **options)
    sender = asyncio.create_task(sub.run_sender(websocket.send_text))
    receiver = asyncio.create_task(_receive_loop(websocket, sub))

    def wake() -> None:
        sender.cancel()
        receiver.cancel()

    sub.wake_handler = wake
    try:
        await asyncio.wait({sender, receiver}, return_when=asyncio.FIRST_COMPLETED)
    finally:
        wake()
        results = await asyncio.gather(sender, receiver, return_exceptions=True)
        if any(isinstance(r, Exception) for r in results) and not sub.closed:
            sub.close("error")
        hub.unsubscribe(sub)
        if sub.close_reason in ("shutdown", "error"):
            with contextlib.suppress(Exception):
                await websocket.close(code=1001 if sub.close_reason == "shutdown" else 1011)


def sse_options(
    suit: SuitName,
    view: View,
    rate: Annotated[float | None, Query(gt=0, le=1000, description="downsample to this rate, Hz")] = None,
    segments: Annotated[str | None, Query(max_length=2000, description="comma-separated segment names")] = None,
) -> dict:
    """Checked before the stream starts, so a bad suit/segment still gets a JSON 404/422."""
    options = parse_options(view, suit, None if rate is None else repr(rate), segments)
    options["suit"] = suit
    return options


@router.get("/suits/{suit}/events", response_class=EventSourceResponse,
            dependencies=[Depends(require_read)], responses=ERR_SUIT,
            summary="Server-Sent Events twin of the WebSocket stream (event 'frame', id = seq)")
async def events(
    request: Request,
    options: Annotated[dict, Depends(sse_options)],
    hub: Hub,
    limit: Annotated[int | None, Query(ge=1, le=10**9, description="end the stream after this many frames")] = None,
) -> AsyncIterable[ServerSentEvent]:
    options = dict(options)
    transport = find_transport(request._send)  # lets the watchdog cut a reader that stopped reading
    shrink_send_buffer(transport)
    sub = hub.subscribe(options.pop("suit"), "sse", queue_len=2, transport=transport, **options)
    try:
        count = 0
        while limit is None or count < limit:
            item = await sub.next_item()
            if item is None:
                return
            count += 1
            yield ServerSentEvent(raw_data=item.text_for(sub.segments), id=str(item.seq), event="frame")
    finally:
        hub.unsubscribe(sub)
