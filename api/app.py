"""The FastAPI application: routers, auth settings, error handlers, the frame hub, the viewer.

:func:`create_app` is the only way the server builds its HTTP layer.  The app reads the
runtime only through :class:`server.interface.RuntimeView` (and recordings only through the
``SessionService`` protocol); it must never import filters, zenoh or the recorder.
"""

from __future__ import annotations

from contextlib import asynccontextmanager

from fastapi import FastAPI
from fastapi.middleware.cors import CORSMiddleware

from api import errors
from api.auth import AuthSettings
from api.metrics import RequestCounter
from api.routers import body, calibration, directory, events, health, magcal, metrics, sessions as sessions_routes, streams, suits
from api.static import mount_viewer
from api.streaming import FrameHub
from server.interface import RuntimeView, SessionService

PREFIX = "/api/v1"


def create_app(view: RuntimeView, *, sessions: SessionService | None = None, admin_token: str | None = None,
               read_token: str | None = None, demo: bool = False,
               cors_origins: tuple[str, ...] | list[str] = (),
               stall_timeout_s: float = 5.0) -> FastAPI:
    """Build the app around a runtime view.

    ``admin_token`` guards mutating endpoints (none → they answer 401 unless ``demo``);
    ``read_token`` guards reads and streams (none → open); ``demo`` opens everything (the
    caller must bind loopback only; :class:`api.HttpServer` refuses anything else);
    ``cors_origins`` lists the browser origins allowed to call the API (none by default);
    ``stall_timeout_s`` is how long a stream client may stop reading before it is dropped.
    """
    hub = FrameHub(view, stall_timeout_s=stall_timeout_s)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        hub.start()
        try:
            yield
        finally:
            await hub.stop()

    app = FastAPI(
        title="bodycap",
        summary="Inertial body-capture server: live skeleton frames, calibration, sessions",
        description="See docs/api.md for auth and the WebSocket flow-control protocol.",
        version=health.VERSION,
        lifespan=lifespan,
    )
    app.state.view = view
    app.state.hub = hub
    app.state.sessions = sessions
    app.state.auth = AuthSettings(admin_token=admin_token or None, read_token=read_token or None,
                                  demo=bool(demo))
    app.state.http_counts = {}
    errors.install(app)

    for module in (health, directory, suits, calibration, magcal, body, events, streams, sessions_routes):  # sessions: 503 without a store
        app.include_router(module.router, prefix=PREFIX)
    app.include_router(metrics.router)
    mount_viewer(app)

    if cors_origins:
        app.add_middleware(CORSMiddleware, allow_origins=list(cors_origins),
                           allow_methods=["GET", "POST", "PUT", "PATCH", "DELETE"],
                           allow_headers=["Authorization", "Content-Type"])
    app.add_middleware(RequestCounter, counts=app.state.http_counts)
    return app
