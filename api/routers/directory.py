"""``GET /api/v1/directory``: every server and suit on the zenoh network, with owner and API URL.

Any server answers for the whole network (its :meth:`server.interface.RuntimeView.directory`,
a cached view); a suit owned elsewhere is opened on its owner's API (``owner_url``), not relayed
here.  A read endpoint (read token when one is configured).
"""

from __future__ import annotations

from fastapi import APIRouter, Depends

from api.auth import require_read
from api.deps import ERR_READ, View
from server.schemas import Directory

router = APIRouter(tags=["directory"], dependencies=[Depends(require_read)])


@router.get("/directory", response_model=Directory, responses=ERR_READ,
            summary="Every suit on the zenoh network with its owner server and that server's API URL")
async def get_directory(view: View) -> Directory:
    return view.directory()
