"""Replay a recorded session: republish its raw payloads over zenoh with the original timing.

Each ``/raw/<segment>`` message of the file (the exact wire bytes the server received) is put,
unchanged, on ``bodycap/<suit>/imu/<segment>`` with congestion control BLOCK, in arrival order,
spaced like the original receive times (divided by ``speed``; ``speed <= 0`` means as fast as
possible).  A liveliness token per segment is held while it replays, as a node would, so a
live server sees the suit appear and leave again.  Works on truncated files too.

This module opens no zenoh session itself (the caller passes one) and never imports the API.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from server.protocol import keys
from server.session import layout, reader
from server.session.store import read_session_info


@dataclass
class ReplayReport:
    suit: str
    payloads: dict[str, int] = field(default_factory=dict)
    duration_s: float = 0.0
    stopped: bool = False

    @property
    def total(self) -> int:
        return sum(self.payloads.values())


def session_suit(path: Path) -> str:
    meta = reader.read_metadata(Path(path))
    suit = meta.get(layout.META_SESSION, {}).get("suit") or Path(path).stem.rsplit("_", 1)[0]
    return keys.check_name(suit, "suit")


def replay(path: Path, session, *, speed: float = 1.0, suit: str | None = None,
           segments: set[str] | None = None, liveliness: bool = True,
           stop: threading.Event | None = None,
           progress: Callable[[float], None] | None = None) -> ReplayReport:
    """Republish ``path``'s raw payloads on ``session``; returns what was sent."""
    import zenoh

    path = Path(path)
    suit = keys.check_name(suit, "suit") if suit else session_suit(path)
    report = ReplayReport(suit=suit)
    publishers: dict[str, object] = {}
    tokens: list = []
    t_first = wall_first = None
    last_log = 0
    span_ns = _span_ns(path)
    try:
        for topic, msg in reader.iter_messages(path, prefixes=("/raw/",)):
            if stop is not None and stop.is_set():
                report.stopped = True
                break
            segment = topic[5:]
            if segments is not None and segment not in segments:
                continue
            pub = publishers.get(segment)
            if pub is None:
                if liveliness:
                    tokens.append(session.liveliness().declare_token(keys.node(suit, segment)))
                pub = session.declare_publisher(keys.imu(suit, segment),
                                                congestion_control=zenoh.CongestionControl.BLOCK)
                publishers[segment] = pub
            if t_first is None:
                t_first, wall_first = msg.log_time, time.monotonic()
            if speed > 0:
                delay = wall_first + (msg.log_time - t_first) / 1e9 / speed - time.monotonic()
                if delay > 0:
                    if stop is not None:
                        if stop.wait(delay):
                            report.stopped = True
                            break
                    else:
                        time.sleep(delay)
            pub.put(msg.data)
            report.payloads[segment] = report.payloads.get(segment, 0) + 1
            last_log = msg.log_time
            if progress is not None and span_ns:
                progress((msg.log_time - t_first) / span_ns)
    finally:
        for pub in publishers.values():
            pub.undeclare()
        for token in tokens:
            token.undeclare()
    if t_first is not None:
        report.duration_s = (last_log - t_first) / 1e9
    return report


def _span_ns(path: Path) -> int:
    try:
        info = read_session_info(path)
    except Exception:  # noqa: BLE001 — progress is optional
        return 0
    if info.end_time is None:
        return 0
    return max(0, int((info.end_time - info.start_time) * 1e9))
