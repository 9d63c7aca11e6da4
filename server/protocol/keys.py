"""Zenoh key expressions of bodycap — the API of the system on the zenoh network.

Every key the project publishes, subscribes to or queries is built here and nowhere else
(docs/design.md, "Zenoh key expressions").  ``<suit>`` and ``<segment>`` names obey
:data:`NAME_PATTERN` (1–64 of ``[a-z0-9_-]``): the one definition of a name, used by the wire
side, the API's path and body validation and the session ids.
"""

from __future__ import annotations

import re

PREFIX = "bodycap"
NAME_MAX_LEN = 64
NAME_CHARS = "a-z0-9_-"
NAME_PATTERN = rf"^[{NAME_CHARS}]{{1,{NAME_MAX_LEN}}}$"
NAME_RE = re.compile(NAME_PATTERN)


def check_name(name: str, what: str = "name") -> str:
    """Return ``name`` if it is a valid suit/segment name, else raise ValueError saying why."""
    if not isinstance(name, str) or not NAME_RE.match(name):
        shown = name if not isinstance(name, str) or len(name) <= 80 else name[:80] + "…"
        raise ValueError(f"invalid {what} {shown!r}: use 1–{NAME_MAX_LEN} lowercase letters, digits, '_' or '-'")
    return name


def imu(suit: str, segment: str) -> str:
    """Raw sample batches, node → server."""
    return f"{PREFIX}/{check_name(suit, 'suit')}/imu/{check_name(segment, 'segment')}"


def pose(suit: str) -> str:
    """Skeleton frames (JSON), server → anyone."""
    return f"{PREFIX}/{check_name(suit, 'suit')}/pose"


def orientation(suit: str, segment: str) -> str:
    """Latest orientation of a segment (JSON), server → anyone."""
    return f"{PREFIX}/{check_name(suit, 'suit')}/orientation/{check_name(segment, 'segment')}"


def node(suit: str, segment: str) -> str:
    """Liveliness token of an IMU node."""
    return f"{PREFIX}/{check_name(suit, 'suit')}/node/{check_name(segment, 'segment')}"


def status(suit: str) -> str:
    """Status queryable of the server owning ``suit``."""
    return f"{PREFIX}/{check_name(suit, 'suit')}/status"


def calibration(suit: str) -> str:
    """Queryable of the server: installs the calibration document (JSON) of a query, e.g. the
    recorded one ``bodycap replay`` sends, and answers once it is installed."""
    return f"{PREFIX}/{check_name(suit, 'suit')}/calibration"


def calibration_pattern(suits: str = "*") -> str:
    return f"{PREFIX}/{suits}/calibration"


def sync(suit: str) -> str:
    """Sync/trigger markers (small JSON, docs/wire-format.md "Sync markers"), trigger device → server."""
    return f"{PREFIX}/{check_name(suit, 'suit')}/sync"


def sync_pattern(suits: str = "*") -> str:
    return f"{PREFIX}/{suits}/sync"


def imu_pattern(suits: str = "*") -> str:
    """Subscription pattern for raw samples of the suits matched by ``suits`` (a chunk expression)."""
    return f"{PREFIX}/{suits}/imu/*"


def node_pattern(suits: str = "*") -> str:
    return f"{PREFIX}/{suits}/node/*"


def owner(suit: str, server_id: str) -> str:
    """Liveliness token of the server owning ``suit`` (one per owned suit)."""
    return f"{PREFIX}/{check_name(suit, 'suit')}/owner/{check_name(server_id, 'server id')}"


def owner_pattern(suits: str = "*") -> str:
    return f"{PREFIX}/{suits}/owner/*"


SERVERS = f"{PREFIX}/@servers"


def server(server_id: str) -> str:
    """Liveliness token and info queryable of one server (its API URL and owned suits, JSON).

    ``@servers`` is a verbatim chunk: no ``*`` of a suit pattern ever matches it."""
    return f"{SERVERS}/{check_name(server_id, 'server id')}"


def server_pattern() -> str:
    return f"{SERVERS}/*"


def parse(key: str) -> tuple[str, str, str | None]:
    """Split ``bodycap/<suit>/<kind>[/<segment>]`` into ``(suit, kind, segment)``.

    Raises ValueError for a key that is not a bodycap key or carries invalid names.
    """
    parts = str(key).split("/")
    if len(parts) not in (3, 4) or parts[0] != PREFIX:
        raise ValueError(f"not a bodycap key: {key!r}")
    suit = check_name(parts[1], "suit")
    segment = check_name(parts[3], "segment") if len(parts) == 4 else None
    return suit, parts[2], segment
