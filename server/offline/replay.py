"""Replay a recorded session: republish its raw samples and calibrations over zenoh, with the original timing.

Each ``/raw/<segment>`` payload of the file (the wire bytes the server received; one message
each, or many in a raw pack, ``server.session.rawpack``) is put on
``bodycap/<suit>/imu/<segment>`` with congestion control BLOCK, in receive-time order
(``server.session.reader.in_time_order``), spaced like the original receive times (divided by
``speed``; ``speed <= 0`` means as fast as possible).  A liveliness token per segment is held
while it replays, as a node would, so a live server sees the suit appear and leave again.
Works on truncated files too.

**Fresh clock ids.**  Every run publishes each recorded node clock under a new random clock id
(the header's ``clock_id`` and the CRC are rewritten; samples, timestamps and sequence numbers
are the recorded bytes).  To the server's sequence checker a replay is then what it is, a node
that (re)started its stream — its filter and clock estimate restart and nothing is dropped —
while a real repeat (same clock id, sequence numbers going back) is still counted as
``seq_repeat``.  ``fresh_clock_ids=False`` (``--same-clock-ids``) publishes the bytes exactly as
recorded.

**Calibration.**  The recorded calibrations are sent as queries to ``bodycap/<suit>/calibration``
(payload JSON ``{"pose": …, "calibration": <skeleton.Calibration document>}``), which a server
answers once it has installed the document as it is
(:meth:`server.live.calibration.LiveCalibration.install`), or with the reason it refused it:
the calibration the session started with (its first ``bodycap.config`` metadata record's, or —
for a file without any calibration event — the configuration's) before the first payload, and
every recorded ``calibration`` event that carries its document at its place in the sequence.
Replay waits for the answers (at most :data:`CALIBRATION_TIMEOUT_S`), so the first payloads
reach a server that already holds the calibration.

This module opens no zenoh session itself (the caller passes one) and never imports the API.
"""

from __future__ import annotations

import json
import random
import struct
import threading
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from server.protocol import keys, wire
from server.session import layout, reader
from server.session.store import read_session_info

CALIBRATION_TIMEOUT_S = 5.0  # how long replay waits for a server to answer a calibration


@dataclass
class ReplayReport:
    suit: str
    payloads: dict[str, int] = field(default_factory=dict)
    duration_s: float = 0.0
    stopped: bool = False
    calibrations: int = 0                                   # calibration documents a server installed
    calibration_errors: list[str] = field(default_factory=list)  # servers' refusals
    clock_ids: dict[tuple[str, int], int] = field(default_factory=dict)  # (segment, recorded) → published

    @property
    def total(self) -> int:
        return sum(self.payloads.values())


def session_suit(path: Path) -> str:
    meta = reader.read_metadata(Path(path))
    suit = meta.get(layout.META_SESSION, {}).get("suit") or Path(path).stem.rsplit("_", 1)[0]
    return keys.check_name(suit, "suit")


def with_clock_id(payload: bytes, clock_id: int) -> bytes:
    """``payload`` with its header's clock id replaced and the CRC recomputed; a payload that is
    not a valid batch (bad magic, size or CRC) is returned unchanged."""
    size = len(payload)
    if size < wire.HEADER_SIZE + wire.CRC_SIZE or payload[:4] != wire.MAGIC:
        return payload
    body = bytearray(payload[:-wire.CRC_SIZE])
    if zlib.crc32(body) != struct.unpack_from("<I", payload, size - wire.CRC_SIZE)[0]:
        return payload
    magic, version, flags, count, _, seq = wire.HEADER.unpack_from(body, 0)
    wire.HEADER.pack_into(body, 0, magic, version, flags, count, clock_id, seq)
    return bytes(body) + struct.pack("<I", zlib.crc32(body))


def recorded_calibrations(path: Path) -> tuple[dict | None, int]:
    """``(start, events)``: the calibration message to send before the first payload (or
    None) and how many calibration events the file has."""
    configs: list[dict[str, Any]] = []
    for record in reader._iter_top(Path(path), None):  # every record of the name, in file order
        if getattr(record, "name", None) == layout.META_CONFIG and hasattr(record, "metadata"):
            configs.append(layout.decode_meta(dict(record.metadata)))
    events = sum(1 for _, msg in reader.iter_messages(path, {"/events"}) if _is_calibration(msg.data))
    # with several records the first is the start; with one, it is the start only if no
    # calibration event changed it later
    start_config = configs[0] if len(configs) > 1 or (configs and not events) else {}
    doc = start_config.get("calibration")
    if not isinstance(doc, dict):
        return None, events
    return {"pose": doc.get("pose"), "calibration": doc}, events


def _is_calibration(data: bytes) -> bool:
    try:
        ev = json.loads(data)
    except ValueError:
        return False
    return isinstance(ev, dict) and ev.get("kind") == "calibration"


def _calibration_message(data: bytes) -> dict | None:
    """The calibration message to send for a recorded ``/events`` message (a calibration with its document)."""
    try:
        ev = json.loads(data)
    except ValueError:
        return None
    if not isinstance(ev, dict):
        return None
    payload = ev.get("data")
    if ev.get("kind") != "calibration" or not isinstance(payload, dict) or not isinstance(payload.get("calibration"), dict):
        return None
    return {"pose": payload.get("pose"), "calibration": payload["calibration"]}


def replay(path: Path, session, *, speed: float = 1.0, suit: str | None = None,
           segments: set[str] | None = None, liveliness: bool = True, fresh_clock_ids: bool = True,
           calibration: bool = True, stop: threading.Event | None = None,
           progress: Callable[[float], None] | None = None) -> ReplayReport:
    """Republish ``path``'s raw payloads (and calibrations) on ``session``; returns what was sent."""
    import zenoh

    path = Path(path)
    suit = keys.check_name(suit, "suit") if suit else session_suit(path)
    report = ReplayReport(suit=suit)
    publishers: dict[str, object] = {}
    tokens: list = []
    rng = random.SystemRandom()
    pending = recorded_calibrations(path)[0] if calibration else None  # sent before the first payload
    calibrations: _Calibrations | None = None
    t_first = wall_first = None
    last_log = 0
    span_ns = _span_ns(path)
    topics = {"/events"} if calibration else set()
    try:
        for topic, msg in reader.in_time_order(reader.iter_messages(path, topics, prefixes=("/raw/",))):
            if stop is not None and stop.is_set():
                report.stopped = True
                break
            if topic == "/events":
                if t_first is None:  # before the first payload: the newest one is the start state
                    pending = _calibration_message(msg.data) or pending
                    continue
                segment = None
            else:
                segment = topic[5:]
                if segments is not None and segment not in segments:
                    continue
            if t_first is None:
                t_first, wall_first = msg.log_time, time.monotonic()
                if pending is not None:
                    calibrations = calibrations or _Calibrations(session, suit, report)
                    calibrations.send(pending)
            if speed > 0:
                delay = wall_first + (msg.log_time - t_first) / 1e9 / speed - time.monotonic()
                if delay > 0:
                    if stop is not None:
                        if stop.wait(delay):
                            report.stopped = True
                            break
                    else:
                        time.sleep(delay)
            if segment is None:
                message = _calibration_message(msg.data)
                if message is not None:
                    calibrations = calibrations or _Calibrations(session, suit, report)
                    calibrations.send(message)
                continue
            pub = publishers.get(segment)
            if pub is None:
                if liveliness:
                    tokens.append(session.liveliness().declare_token(keys.node(suit, segment)))
                pub = session.declare_publisher(keys.imu(suit, segment),
                                                congestion_control=zenoh.CongestionControl.BLOCK)
                publishers[segment] = pub
            data = msg.data
            if fresh_clock_ids and len(data) >= wire.HEADER_SIZE:
                recorded = wire.HEADER.unpack_from(data, 0)[4]
                new = report.clock_ids.get((segment, recorded))
                if new is None:
                    used = set(report.clock_ids.values())
                    new = recorded
                    while new == recorded or new in used:
                        new = rng.getrandbits(32)
                    report.clock_ids[(segment, recorded)] = new
                data = with_clock_id(data, new)
            pub.put(data)
            report.payloads[segment] = report.payloads.get(segment, 0) + 1
            last_log = msg.log_time
            if progress is not None and span_ns:
                progress((msg.log_time - t_first) / span_ns)
    finally:
        for pub in publishers.values():
            pub.undeclare()
        if calibrations is not None:
            calibrations.close()
        for token in tokens:
            token.undeclare()
    if t_first is not None:
        report.duration_s = (last_log - t_first) / 1e9
    return report


class _Calibrations:
    """The querier of ``bodycap/<suit>/calibration``: waits (at most CALIBRATION_TIMEOUT_S, once)
    until a server's queryable is known, then sends each calibration and waits for the answers."""

    def __init__(self, session, suit: str, report: ReplayReport):
        self.report = report
        self.key = keys.calibration(suit)
        self.querier = session.declare_querier(self.key, timeout=CALIBRATION_TIMEOUT_S)
        self.matched = threading.Event()
        self.listener = self.querier.declare_matching_listener(
            lambda status: self.matched.set() if status.matching else None)
        if self.querier.matching_status.matching:
            self.matched.set()
        self.nobody = False

    def send(self, message: dict) -> None:
        if self.nobody:
            return
        if not self.matched.wait(CALIBRATION_TIMEOUT_S):
            self.nobody = True
            self.report.calibration_errors.append(f"no server answers on {self.key}: calibrations not sent")
            return
        for reply in self.querier.get(payload=json.dumps(message).encode()):
            if reply.ok is not None:
                self.report.calibrations += 1
            else:
                self.report.calibration_errors.append(reply.err.payload.to_string())

    def close(self) -> None:
        self.listener.undeclare()
        self.querier.undeclare()


def _span_ns(path: Path) -> int:
    try:
        info = read_session_info(path)
    except Exception:  # noqa: BLE001 — progress is optional
        return 0
    if info.end_time is None:
        return 0
    return max(0, int((info.end_time - info.start_time) * 1e9))
