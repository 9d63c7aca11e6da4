"""``bodycap node serial --port P``: publish a serial IMU's CSV lines as one live segment, or
(``--segments``) the multi-segment line protocol as several segments from one process.

Reads chunks from :class:`clients.node.serial_source.SerialSource` (the wire engineer's line
parser and tty reader) and publishes each with a :class:`NodePublisher`.  A device clock that
restarted (a new chunk ``epoch``) gets a new publisher with a new clock id, so the server
restarts its sequence and clock checks for it.  Malformed lines are counted by the source and
reported on exit.

This module must never import the server runtime or ``api``.
"""

from __future__ import annotations

import sys
import threading

import zenoh

from clients.node.publisher import NodePublisher
from clients.node.serial_source import MultiBatcher, SerialSource


def run_serial(session: zenoh.Session, port: str, *, suit: str, segment: str, stop: threading.Event,
               baud: int = 115200, batch: int = 1) -> int:
    """Publish until ``stop`` or the device goes away; returns the samples published."""
    sent = 0
    epoch = None
    with SerialSource(port, baud, batch_size=batch) as source:
        node = NodePublisher(session, suit, segment)  # alive as soon as the device is open
        try:
            for chunk in source.chunks(stop):
                if epoch is not None and chunk.epoch != epoch:
                    node.close()
                    node = NodePublisher(session, suit, segment)
                epoch = chunk.epoch
                node.send(chunk.t_us, chunk.gyr, chunk.acc, chunk.mag)
                sent += len(chunk)
        finally:
            node.close()
        stats = source.batcher.stats()
    print(f"bodycap node serial: {port} ended ({source.end_reason}); lines {stats}", file=sys.stderr)
    return sent


def run_serial_multi(session: zenoh.Session, port: str, *, suit: str, segments: list[str],
                     stop: threading.Event, baud: int = 115200, batch: int = 1) -> int:
    """The multi-segment line protocol (version 2, docs/nodes.md) on one serial line: one
    publisher and liveliness token per segment; returns the samples published."""
    sent = 0
    epochs: dict[str, int] = {}
    with SerialSource(port, baud, batcher=MultiBatcher(segments, batch_size=batch)) as source:
        nodes = {name: NodePublisher(session, suit, name) for name in segments}
        try:
            for name, chunk in source.chunks(stop):
                if name in epochs and chunk.epoch != epochs[name]:
                    nodes[name].close()
                    nodes[name] = NodePublisher(session, suit, name)
                epochs[name] = chunk.epoch
                nodes[name].send(chunk.t_us, chunk.gyr, chunk.acc, chunk.mag)
                sent += len(chunk)
        finally:
            for node in nodes.values():
                node.close()
        stats = source.batcher.stats()
    print(f"bodycap node serial: {port} ended ({source.end_reason}); lines {stats}", file=sys.stderr)
    return sent
