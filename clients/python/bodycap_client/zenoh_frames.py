"""Frames straight from the zenoh network (``bodycap/<suit>/pose``), without the HTTP API.

Needs the ``zenoh`` extra (``pip install bodycap-client[zenoh]``).  Opens a client session to
``connect`` (default the server's ``tcp/127.0.0.1:7447``, multicast scouting off) and keeps
only the newest ``buffer`` frames, so a slow consumer sees fresh frames.  This module must
never import the server and always closes its session.
"""

from __future__ import annotations

import json
from collections.abc import Iterator

from bodycap_client.frames import Frame

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def zenoh_frames(suit: str, *, connect: str | list[str] = DEFAULT_ENDPOINT, buffer: int = 4,
                 limit: int | None = None, timeout_s: float | None = None) -> Iterator[Frame]:
    """Iterate over frames of ``suit`` published on zenoh; stops after ``limit`` frames or when
    no frame came for ``timeout_s`` seconds (``None``: wait forever)."""
    try:
        import zenoh
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise ImportError("zenoh_frames needs eclipse-zenoh: pip install 'bodycap-client[zenoh]'") from exc
    endpoints = [connect] if isinstance(connect, str) else list(connect)
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps("client"))
    config.insert_json5("connect/endpoints", json.dumps(endpoints))
    config.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(config) as session:
        subscriber = session.declare_subscriber(f"bodycap/{suit}/pose", zenoh.handlers.RingChannel(buffer))
        try:
            count = 0
            while limit is None or count < limit:
                sample = subscriber.recv() if timeout_s is None else _recv_within(subscriber, timeout_s)
                if sample is None:
                    return
                count += 1
                yield Frame.from_json(sample.payload.to_bytes())
        finally:
            subscriber.undeclare()


def _recv_within(subscriber, timeout_s: float):
    import time

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        sample = subscriber.try_recv()
        if sample is not None:
            return sample
        time.sleep(0.002)
    return None
