"""Session ids: the stem of a session's MCAP file.

What the recorder creates is ``<suit>_<server id>_<UTC start YYYYmmddTHHMMSSZ>[-n]``
(:data:`NEW_ID_RE`; ``<suit>_<UTC start>[-n]`` from a recorder without a server id, which is
also how older files are named), the suit and server id being names by the rule of
``server.protocol.keys`` (``NAME_CHARS``, ``NAME_MAX_LEN``): files of two servers never collide.  What is accepted to read is any plain file stem (recovered files are
``<id>.recovered``), never a path (:func:`valid_session_id`).
"""

from __future__ import annotations

import re
from datetime import datetime, timezone
from pathlib import Path

from server.protocol.keys import NAME_CHARS, NAME_MAX_LEN

NEW_ID_RE = re.compile(rf"^[{NAME_CHARS}]{{1,{NAME_MAX_LEN}}}(_[{NAME_CHARS}]{{1,{NAME_MAX_LEN}}})?"
                       rf"_\d{{8}}T\d{{6}}Z(-\d+)?$")
ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,200}$")


def valid_session_id(session_id: object) -> bool:
    """True when ``session_id`` is a plain file stem that cannot escape the sessions directory."""
    return isinstance(session_id, str) and bool(ID_RE.match(session_id)) and ".." not in session_id


def new_session_id(suit: str, start_ns: int, taken: set[str] | None = None,
                   directory: Path | None = None, server_id: str | None = None) -> str:
    """``<suit>_<server id>_<UTC start>`` (``<suit>_<UTC start>`` without a server id), with
    ``-2``, ``-3``… when that name is taken (set or on disk)."""
    stamp = datetime.fromtimestamp(start_ns / 1e9, tz=timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    base = f"{suit}_{server_id}_{stamp}" if server_id else f"{suit}_{stamp}"
    candidate, n = base, 1
    while (taken and candidate in taken) or (directory is not None and (directory / f"{candidate}.mcap").exists()):
        n += 1
        candidate = f"{base}-{n}"
    return candidate
