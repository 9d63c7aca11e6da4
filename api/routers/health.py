"""``GET /api/v1/health``: is the server up, which version and server id, which auth is configured,
which suits it stands by for (owned by another server).

Always open (load balancers and the viewer probe it); it must never reveal a token.
"""

from __future__ import annotations

import time
from importlib import metadata

from fastapi import APIRouter, Request

from api.deps import View
from api.models import Health

router = APIRouter(tags=["health"])

try:
    VERSION = metadata.version("bodycap")
except metadata.PackageNotFoundError:  # running from a source tree without installing
    VERSION = "0.0.0+source"


@router.get("/health", response_model=Health, summary="Server health")
async def health(request: Request, view: View) -> Health:
    auth = request.app.state.auth
    directory = view.directory()
    me = next((s for s in directory.servers if s.this), None)
    standby = {d.suit: [d.owner] if d.owner else [] for d in directory.suits if me and d.suit in me.standby}
    return Health(version=VERSION, time=time.time(), suits=len(view.suits()), demo=auth.demo,
                  auth={"admin": bool(auth.admin_token), "read": bool(auth.read_token)},
                  server_id=directory.server_id, standby=standby)
