"""The HTTP layer: REST, WebSocket/SSE streams, auth, metrics and the web viewer.

``create_app(view, ...)`` builds the FastAPI app around a :class:`server.interface.RuntimeView`;
``HttpServer(app, host, port)`` runs it with uvicorn in a background thread.  This package must
never reach into filters, zenoh or the recorder.
"""

from api.app import create_app
from api.server import HttpServer

__all__ = ["create_app", "HttpServer"]
