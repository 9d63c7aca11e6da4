"""REST helpers and frame streams over HTTP/WebSocket: :class:`Client` (sync), :class:`AsyncClient`.

Frames arrive over ``/api/v1/suits/{suit}/stream`` with the credit protocol of docs/api.md: the
client asks for a credit ``window`` (default 2) and acknowledges a frame when the caller asks for
the next one, so a slow consumer is always handed a fresh frame, never a backlog.  This module
must never import the server.
"""

from __future__ import annotations

import json
from collections.abc import AsyncIterator, Iterator
from urllib.parse import urlencode

import httpx

from bodycap_client.errors import BodycapError
from bodycap_client.frames import Frame

API = "/api/v1"


def _stream_url(base_url: str, suit: str, rate: float | None, segments, window: int | None,
                token: str | None) -> str:
    query = {}
    if rate is not None:
        query["rate"] = f"{float(rate):g}"
    if segments:
        query["segments"] = ",".join(segments) if not isinstance(segments, str) else segments
    if window is not None:
        query["window"] = str(int(window))
    if token:
        query["token"] = token
    ws_base = "ws" + base_url[4:] if base_url.startswith("http") else base_url
    return f"{ws_base.rstrip('/')}{API}/suits/{suit}/stream" + (f"?{urlencode(query)}" if query else "")


def _check(response: httpx.Response):
    if response.status_code >= 400:
        raise BodycapError.from_response(response.status_code, response.content)
    if response.status_code == 204 or not response.content:
        return None
    if response.headers.get("content-type", "").startswith("application/json"):
        return response.json()
    return response.text


class Client:
    """Synchronous client: ``Client("http://127.0.0.1:8000", token=None)``."""

    def __init__(self, base_url: str = "http://127.0.0.1:8000", token: str | None = None, timeout: float = 10.0):
        self.base_url = base_url.rstrip("/")
        self.token = token
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self._http = httpx.Client(base_url=self.base_url, headers=headers, timeout=timeout)

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _get(self, path: str, **params):
        return _check(self._http.get(API + path, params={k: v for k, v in params.items() if v is not None}))

    # --- REST -------------------------------------------------------------------------
    def health(self) -> dict:
        return self._get("/health")

    def suits(self) -> list[dict]:
        return self._get("/suits")

    def suit(self, suit: str) -> dict:
        return self._get(f"/suits/{suit}")

    def pose(self, suit: str) -> Frame:
        return Frame.from_dict(self._get(f"/suits/{suit}/pose"))

    def segment(self, suit: str, segment: str) -> dict:
        return self._get(f"/suits/{suit}/segments/{segment}")

    def calibrate(self, suit: str, pose: str = "n-pose") -> dict:
        """Run ``n-pose``, ``t-pose`` or ``heading-reset``; raises BodycapError (409 with the reason)."""
        return _check(self._http.post(f"{API}/suits/{suit}/calibrate", json={"pose": pose}))

    def body(self, suit: str) -> dict:
        return self._get(f"/suits/{suit}/body")

    def set_body(self, suit: str, preset: str, height_m: float) -> dict:
        return _check(self._http.put(f"{API}/suits/{suit}/body", json={"preset": preset, "height_m": height_m}))

    def sessions(self) -> list[dict]:
        return self._get("/sessions")

    def label_session(self, session_id: str, **labels) -> dict:
        return _check(self._http.patch(f"{API}/sessions/{session_id}", json=labels))

    def download_session(self, session_id: str, path) -> None:
        with self._http.stream("GET", f"{API}/sessions/{session_id}/file") as response:
            if response.status_code >= 400:
                raise BodycapError.from_response(response.status_code, response.read())
            with open(path, "wb") as out:
                for chunk in response.iter_bytes():
                    out.write(chunk)

    def metrics(self) -> str:
        return _check(self._http.get("/metrics"))

    # --- stream -----------------------------------------------------------------------
    def frames(self, suit: str, *, rate: float | None = None, segments=None, window: int = 2,
               limit: int | None = None, open_timeout: float = 10.0) -> Iterator[Frame]:
        """Iterate over live frames of ``suit`` (WebSocket, acknowledged as consumed).

        ``rate`` downsamples (Hz), ``segments`` selects, ``window`` is the number of frames in
        flight (1 gives the freshest frame to a slow consumer), ``limit`` stops after n frames.
        """
        from websockets.exceptions import InvalidStatus
        from websockets.sync.client import connect

        url = _stream_url(self.base_url, suit, rate, segments, window, self.token)
        try:
            ws = connect(url, open_timeout=open_timeout, max_size=2**24)
        except InvalidStatus as exc:
            raise BodycapError.from_response(exc.response.status_code, exc.response.body or b"") from None
        with ws:
            previous = None
            count = 0
            while limit is None or count < limit:
                if previous is not None:
                    ws.send(json.dumps({"ack": previous}))
                frame = Frame.from_json(ws.recv())
                previous = frame.seq
                count += 1
                yield frame


class AsyncClient:
    """Asynchronous client: ``async with AsyncClient(url) as c: async for f in c.frames("demo"): ...``."""

    def __init__(self, base_url: str = "http://127.0.0.1:8000", token: str | None = None, timeout: float = 10.0):
        self.base_url = base_url.rstrip("/")
        self.token = token
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self._http = httpx.AsyncClient(base_url=self.base_url, headers=headers, timeout=timeout)

    async def aclose(self) -> None:
        await self._http.aclose()

    async def __aenter__(self) -> "AsyncClient":
        return self

    async def __aexit__(self, *exc) -> None:
        await self.aclose()

    async def _get(self, path: str):
        return _check(await self._http.get(API + path))

    async def health(self) -> dict:
        return await self._get("/health")

    async def suits(self) -> list[dict]:
        return await self._get("/suits")

    async def suit(self, suit: str) -> dict:
        return await self._get(f"/suits/{suit}")

    async def pose(self, suit: str) -> Frame:
        return Frame.from_dict(await self._get(f"/suits/{suit}/pose"))

    async def calibrate(self, suit: str, pose: str = "n-pose") -> dict:
        return _check(await self._http.post(f"{API}/suits/{suit}/calibrate", json={"pose": pose}))

    async def set_body(self, suit: str, preset: str, height_m: float) -> dict:
        return _check(await self._http.put(f"{API}/suits/{suit}/body",
                                           json={"preset": preset, "height_m": height_m}))

    async def metrics(self) -> str:
        return _check(await self._http.get("/metrics"))

    async def frames(self, suit: str, *, rate: float | None = None, segments=None, window: int = 2,
                     limit: int | None = None, open_timeout: float = 10.0) -> AsyncIterator[Frame]:
        """Async twin of :meth:`Client.frames`."""
        from websockets.asyncio.client import connect
        from websockets.exceptions import InvalidStatus

        url = _stream_url(self.base_url, suit, rate, segments, window, self.token)
        try:
            ws = await connect(url, open_timeout=open_timeout, max_size=2**24)
        except InvalidStatus as exc:
            raise BodycapError.from_response(exc.response.status_code, exc.response.body or b"") from None
        try:
            previous = None
            count = 0
            while limit is None or count < limit:
                if previous is not None:
                    await ws.send(json.dumps({"ack": previous}))
                frame = Frame.from_json(await ws.recv())
                previous = frame.seq
                count += 1
                yield frame
        finally:
            await ws.close()
