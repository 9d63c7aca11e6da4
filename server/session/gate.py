"""The hold before a suit's session file opens: a suit is recorded once it has streamed a while.

:class:`StartGate` keeps, per suit, the data items that arrived before its file opened, until
the suit has streamed for ``min_stream_s`` (receive time of its first to its latest raw batch)
with at least ``min_stream_rate_hz`` samples a second on average; the recorder
(``server.session.recorder``) then opens the file and writes the held items first, so a session
is kept from its first sample while a stray message opens nothing.  Bounded: at most
``max_suits`` suits held, ``max_bytes_per_suit`` per suit and ``max_bytes`` in all (sizes are
estimates: payload or JSON bytes plus a fixed overhead per item).  Used by the recorder's
writer thread only: not thread-safe, no I/O, never touches zenoh, files or the API.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

#: bytes counted per held item beyond its payload (the tuple, the decoded batch)
ITEM_OVERHEAD = 256


@dataclass
class Held:
    """What a suit streamed before its file opened."""

    start_ns: int                      # wall clock when its first item arrived: the session's start
    first_recv_ns: int | None = None
    last_recv_ns: int | None = None
    samples: int = 0
    raw_batches: int = 0
    nbytes: int = 0
    items: list = field(default_factory=list)
    last_seen: float = field(default_factory=time.monotonic)


class StartGate:
    """Per-suit holds (see the module doc)."""

    def __init__(self, *, min_stream_s: float = 1.0, min_stream_rate_hz: float = 20.0,
                 max_suits: int = 256, max_bytes: int = 64 * 1024 * 1024,
                 max_bytes_per_suit: int = 8 * 1024 * 1024):
        self.min_stream_s = float(min_stream_s)
        self.min_stream_rate_hz = float(min_stream_rate_hz)
        self.max_suits = int(max_suits)
        self.max_bytes = int(max_bytes)
        self.max_bytes_per_suit = int(max_bytes_per_suit)
        self._held: dict[str, Held] = {}
        self.nbytes = 0

    def __len__(self) -> int:
        return len(self._held)

    def __contains__(self, suit: str) -> bool:
        return suit in self._held

    def hold_raw(self, suit: str, item: tuple, samples: int, size: int, recv_ns: int) -> str:
        """Hold a raw batch: ``"ready"`` (the suit streamed long enough: :meth:`take` it),
        ``"held"``, or the reason it was not held (``"pending_suits"``, ``"pending_full"``)."""
        held = self._held.get(suit)
        if held is None:
            if len(self._held) >= self.max_suits:
                return "pending_suits"
            held = self._held[suit] = Held(start_ns=time.time_ns())
        if not self._add(held, item, size):
            return "pending_full"
        held.samples += samples
        held.raw_batches += 1
        held.first_recv_ns = recv_ns if held.first_recv_ns is None else min(held.first_recv_ns, recv_ns)
        held.last_recv_ns = recv_ns if held.last_recv_ns is None else max(held.last_recv_ns, recv_ns)
        span_s = (held.last_recv_ns - held.first_recv_ns) / 1e9
        ready = span_s >= self.min_stream_s and held.samples >= self.min_stream_rate_hz * self.min_stream_s
        return "ready" if ready else "held"

    def hold_other(self, suit: str, item: tuple, size: int) -> str | None:
        """Hold a frame or orientations of a suit already held: ``"held"``, ``"pending_full"``,
        or ``None`` when the suit is not held (nothing to attach it to)."""
        held = self._held.get(suit)
        if held is None:
            return None
        return "held" if self._add(held, item, size) else "pending_full"

    def take(self, suit: str) -> Held | None:
        """Stop holding a suit; what it held (``None`` if nothing)."""
        held = self._held.pop(suit, None)
        if held is not None:
            self.nbytes -= held.nbytes
        return held

    def expired(self, now: float, idle_s: float) -> list[str]:
        """The suits held that sent nothing for ``idle_s`` (monotonic ``now``)."""
        return [suit for suit, held in self._held.items() if now - held.last_seen > idle_s]

    def suits(self) -> list[str]:
        return list(self._held)

    def bytes_of(self, suit: str) -> int:
        held = self._held.get(suit)
        return held.nbytes if held is not None else 0

    def _add(self, held: Held, item: tuple, size: int) -> bool:
        size += ITEM_OVERHEAD
        if held.nbytes + size > self.max_bytes_per_suit or self.nbytes + size > self.max_bytes:
            return False
        held.items.append(item)
        held.nbytes += size
        held.last_seen = time.monotonic()
        self.nbytes += size
        return True
