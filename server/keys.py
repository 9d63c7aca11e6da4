"""Zenoh key expressions of bodycap — the API of the system on the zenoh network.

Every key the project publishes, subscribes to or queries is built here and nowhere else
(DESIGN.md, "Zenoh key expressions").  ``<suit>`` and ``<segment>`` are ``[a-z0-9_-]+``.
"""

from __future__ import annotations

import re

PREFIX = "bodycap"
NAME_RE = re.compile(r"^[a-z0-9_-]+$")


def check_name(name: str, what: str = "name") -> str:
    """Return ``name`` if it is a valid suit/segment name, else raise ValueError saying why."""
    if not isinstance(name, str) or not NAME_RE.match(name):
        raise ValueError(f"invalid {what} {name!r}: use lowercase letters, digits, '_' or '-'")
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


def imu_pattern(suits: str = "*") -> str:
    """Subscription pattern for raw samples of the suits matched by ``suits`` (a chunk expression)."""
    return f"{PREFIX}/{suits}/imu/*"


def node_pattern(suits: str = "*") -> str:
    return f"{PREFIX}/{suits}/node/*"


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
