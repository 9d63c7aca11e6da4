"""The web viewer's built files, served at ``/``.

The viewer is built by ``make web`` (clients/web: ``npm install && npm run build``) into
``clients/web/dist``; ``BODYCAP_WEB_DIR`` points elsewhere.  When nothing is built, ``/``
answers a short page saying how to build it.  This module must never serve files from outside
that directory (StaticFiles refuses path traversal) and never build anything itself.
"""

from __future__ import annotations

import os
from pathlib import Path

from fastapi import FastAPI
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles

DEFAULT_WEB_DIR = Path(__file__).resolve().parents[1] / "clients" / "web" / "dist"

_NOT_BUILT = """<!doctype html><meta charset="utf-8"><title>bodycap</title>
<h1>bodycap</h1><p>The web viewer is not built. Run <code>make web</code> (needs node and npm)
or set <code>BODYCAP_WEB_DIR</code>. The API is at <a href="/docs">/docs</a>.</p>"""


def web_dir() -> Path:
    return Path(os.environ.get("BODYCAP_WEB_DIR") or DEFAULT_WEB_DIR)


def mount_viewer(app: FastAPI) -> None:
    directory = web_dir()
    if (directory / "index.html").is_file():
        app.mount("/", StaticFiles(directory=directory, html=True), name="viewer")
        return

    @app.get("/", include_in_schema=False)
    async def viewer_not_built() -> HTMLResponse:
        return HTMLResponse(_NOT_BUILT)
