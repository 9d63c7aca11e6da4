"""Zenoh publishers of the server: pose frames, segment orientations, the status queryable.

- ``bodycap/<suit>/pose``: the frame JSON exactly as encoded once by the frame thread, put with
  congestion control DROP: a zenoh subscriber that cannot keep up misses frames (each frame
  supersedes the last) instead of stalling the frame thread — and with it every suit, the API
  streams and the recorder's frame feed, which take frames inside the process;
- ``bodycap/<suit>/orientation/<segment>``: :class:`server.schemas.SegmentOrientation` JSON;
- ``bodycap/<suits>/status`` (queryable): :class:`server.schemas.SuitStatus` JSON, one reply
  per owned suit matching the query, each carrying this server's ``server_id`` (a query for an
  unknown suit gets an error reply; one for a suit another server owns gets none from here).

Publishers are declared once per key (lazily) and undeclared by :meth:`Publishers.close`.  The
queryable callback runs on a zenoh thread and only reads the runtime's status (fast, no I/O).
This module must never import ``api`` or filter code, and never block the frame thread beyond
zenoh's own back-pressure on pose frames.
"""

from __future__ import annotations

import json
import logging
import math

import zenoh

from server.protocol import keys

log = logging.getLogger(__name__)

JSON = zenoh.Encoding.APPLICATION_JSON


class Publishers:
    def __init__(self, session: zenoh.Session, view, *, suits: str = "*"):
        self.session = session
        self.view = view
        self.suits = suits
        self._pose: dict[str, zenoh.Publisher] = {}
        self._orientation: dict[tuple[str, str], zenoh.Publisher] = {}
        self._queryable = session.declare_queryable(f"{keys.PREFIX}/{suits}/status", self._on_query)

    def pose(self, suit: str, data: bytes) -> None:
        pub = self._pose.get(suit)
        if pub is None:
            # DROP, not BLOCK: never let one slow zenoh subscriber stall the frame thread (with
            # BLOCK it would hold it until zenoh closes that link); see docs/architecture.md
            pub = self._pose[suit] = self.session.declare_publisher(
                keys.pose(suit), encoding=JSON, congestion_control=zenoh.CongestionControl.DROP)
        pub.put(data)

    def orientations(self, suit: str, time: float, names, orientations, status) -> None:
        """One SegmentOrientation message per segment of ``names`` (segments with data in the
        frame), from the frame's rounded ``orientations`` (one ``[w,x,y,z]`` per name) and
        ``status`` (name → status)."""
        head = f'{{"suit":"{suit}","segment":"'
        tail_time = f'","time":{float(time)!r},"orientation":['
        for name, q in zip(names, orientations):
            pub = self._orientation.get((suit, name))
            if pub is None:
                pub = self._orientation[(suit, name)] = self.session.declare_publisher(
                    keys.orientation(suit, name), encoding=JSON)
            # formatted by hand (the SegmentOrientation schema); a non-finite value is written as
            # null, as pydantic writes it
            body = "%r,%r,%r,%r" % tuple(q) if all(map(math.isfinite, q)) else ",".join(
                "null" if not math.isfinite(v) else repr(v) for v in q)
            pub.put(f'{head}{name}{tail_time}{body}],"status":"{status.get(name, "missing")}"}}'.encode())

    def _on_query(self, query: zenoh.Query) -> None:
        try:
            wanted = zenoh.KeyExpr(str(query.key_expr))
            answered = False
            for status in self.view.suits():
                key = keys.status(status.suit)
                if wanted.intersects(zenoh.KeyExpr(key)):
                    query.reply(key, status.model_dump_json().encode(), encoding=JSON)
                    answered = True
            if not answered:
                parts = str(query.key_expr).split("/")
                concrete = len(parts) == 3 and keys.NAME_RE.match(parts[1] or "")
                ownership = getattr(self.view, "ownership", None)
                if concrete and ownership is not None and parts[1] in ownership.standby():
                    return  # another server owns the suit and answers for it
                if concrete:
                    query.reply_err(json.dumps({"error": f"unknown suit {parts[1]!r}: no node of it has "
                                                         f"been seen by this server"}).encode())
        except Exception:  # never raise into zenoh
            log.exception("status query %s failed", query.key_expr)

    def close(self) -> None:
        for ent in [self._queryable, *self._pose.values(), *self._orientation.values()]:
            try:
                ent.undeclare()
            except Exception:  # the session may already be closed
                pass
        self._pose.clear()
        self._orientation.clear()
