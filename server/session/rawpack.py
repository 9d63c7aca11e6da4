"""The raw pack: several wire payloads of one segment in one ``/raw/<segment>`` MCAP message.

A session file pays 31 bytes of MCAP message header and a 16-byte message-index entry per
message; a node sending one sample per message (64 payload bytes) would spend almost as much on
that as on its data.  The live recording therefore writes the payloads of one segment received
within a short window (:data:`WINDOW_NS`, and at the latest at each flush) as one message of
channel message encoding :data:`ENCODING` (docs/sessions.md, "Raw packs"):

``u32 count`` · ``u32 width`` · ``count × u32 ns_before`` as 4 byte planes · then, when every
payload has the same length (``width`` > 0), the ``count × width`` payload bytes as ``width``
byte planes, else (``width`` 0) ``count × u32 length`` and the payloads concatenated.  Integers
are little-endian; byte plane *j* holds byte *j* of every value in order (a byte transposition:
the slowly changing bytes of consecutive samples — header, timestamps, float exponents — lie
together, which zstd compresses far better; it is undone exactly).  Each payload is exactly the
bytes received.  The message's ``log_time`` is the receive time of the pack's last payload,
``publish_time`` that of its first, ``sequence`` the first payload's first sample number (mod
2**32); payload *i* was received ``ns_before[i]`` ns before ``log_time``.

:func:`unpack` gives the original payloads with their receive times back;
``server.session.reader.iter_messages`` yields them as one message each (its receive time as
``log_time`` and ``publish_time``, its first sample number mod 2**32 as ``sequence``), as a file
of one payload per message (encoding ``bodycap-wire``, files of format 2 and before) reads.
This module must never touch zenoh, the API or the filters.
"""

from __future__ import annotations

import struct

import numpy as np

from server.protocol import wire

ENCODING = "bodycap-wire-pack"
WINDOW_NS = 250_000_000       # the payloads of one segment received within this go in one pack
MAX_WINDOW_NS = 1_000_000_000  # a larger window is refused (ns_before is a u32)
MAX_PAYLOADS = 512            # per pack
MAX_BYTES = 256 * 1024        # payload bytes per pack (a pack is written once it holds this much)

_HEAD = struct.Struct("<II")  # count, width


def _planes(a: np.ndarray) -> bytes:
    """The bytes of the (n, w) uint8 matrix ``a`` plane by plane (column j of every row, j = 0…w-1)."""
    return np.ascontiguousarray(a.T).tobytes()


def pack(times_ns: list[int], payloads: list[bytes]) -> tuple[int, int, bytes]:
    """``(log_time, publish_time, data)`` of a pack of ``payloads`` received at ``times_ns``
    (non-decreasing, spanning less than 2**32 ns)."""
    n = len(payloads)
    if n == 0 or n != len(times_ns):
        raise ValueError("a raw pack holds one receive time per payload, at least one")
    last = times_ns[-1]
    before = last - np.asarray(times_ns, dtype=np.int64)
    if before.min() < 0 or before.max() >= 1 << 32:
        raise ValueError("a raw pack's receive times run forward and span less than 2**32 ns")
    lengths = set(map(len, payloads))
    width = lengths.pop() if len(lengths) == 1 else 0
    parts = [_HEAD.pack(n, width), _planes(before.astype("<u4").view(np.uint8).reshape(n, 4))]
    if width:
        parts.append(_planes(np.frombuffer(b"".join(payloads), dtype=np.uint8).reshape(n, width)))
    else:
        parts.append(np.fromiter(map(len, payloads), dtype="<u4", count=n).tobytes())
        parts += payloads
    return last, times_ns[0], b"".join(parts)


def unpack(data: bytes, log_time: int) -> list[tuple[int, bytes]]:
    """``(receive time ns, payload)`` of each payload of a pack; ValueError when it is malformed."""
    size = len(data)
    if size < _HEAD.size:
        raise ValueError(f"corrupt raw pack: {size} bytes")
    n, width = _HEAD.unpack_from(data, 0)
    pos = _HEAD.size + 4 * n + (0 if width else 4 * n)
    if n == 0 or pos > size:
        raise ValueError(f"corrupt raw pack: {n} payloads announced in {size} bytes")
    u8 = np.frombuffer(data, dtype=np.uint8)
    before = np.ascontiguousarray(u8[_HEAD.size:_HEAD.size + 4 * n].reshape(4, n).T).view("<u4").reshape(n)
    times = np.maximum(int(log_time) - before.astype(np.int64), 0).tolist()
    if width:
        if size - pos != n * width:
            raise ValueError(f"corrupt raw pack: {size - pos} payload bytes for {n} × {width}")
        rows = np.ascontiguousarray(u8[pos:].reshape(width, n).T).tobytes()
        return [(times[i], rows[i * width:(i + 1) * width]) for i in range(n)]
    lengths = np.frombuffer(data, dtype="<u4", count=n, offset=_HEAD.size + 4 * n).tolist()
    if pos + sum(lengths) != size:
        raise ValueError(f"corrupt raw pack: {size - pos} payload bytes, {sum(lengths)} announced")
    out = []
    for t, length in zip(times, lengths):
        out.append((t, bytes(data[pos:pos + length])))
        pos += length
    return out


def payload_sequence(payload: bytes) -> int:
    """A wire payload's first sample number mod 2**32 (what a one-payload message's ``sequence``
    holds); 0 for bytes too short to be a payload."""
    if len(payload) < wire.HEADER_SIZE:
        return 0
    return wire.HEADER.unpack_from(payload, 0)[5] & 0xFFFFFFFF


class Packer:
    """Collects payloads per segment and says when a pack is due (:meth:`add`)."""

    def __init__(self, window_ns: int = WINDOW_NS, max_payloads: int = MAX_PAYLOADS,
                 max_bytes: int = MAX_BYTES):
        if not 0 < int(window_ns) <= MAX_WINDOW_NS:
            raise ValueError(f"a raw pack window is 1 ns to {MAX_WINDOW_NS} ns, got {window_ns}")
        self.window_ns = int(window_ns)
        self.max_payloads = int(max_payloads)
        self.max_bytes = int(max_bytes)
        self._open: dict[str, tuple[list[int], list[bytes], list[int]]] = {}  # segment → times, payloads, [bytes]

    def add(self, segment: str, t_ns: int, payload: bytes) -> list[tuple[list[int], list[bytes]]]:
        """Add one payload; returns the packs of ``segment`` now complete (``(times, payloads)``):
        the open one when this payload falls outside its window (or goes back in time), and the
        new one when it reached ``max_payloads``/``max_bytes``."""
        done = []
        cur = self._open.get(segment)
        if cur is not None and (t_ns - cur[0][0] >= self.window_ns or t_ns < cur[0][-1]):
            done.append(self._take(segment))
            cur = None
        if cur is None:
            cur = self._open[segment] = ([], [], [0])
        cur[0].append(t_ns)
        cur[1].append(payload)
        cur[2][0] += len(payload)
        if len(cur[1]) >= self.max_payloads or cur[2][0] >= self.max_bytes:
            done.append(self._take(segment))
        return done

    def _take(self, segment: str) -> tuple[list[int], list[bytes]]:
        times, payloads, _ = self._open.pop(segment)
        return times, payloads

    def drain(self) -> list[tuple[str, list[int], list[bytes]]]:
        """Every open pack (``(segment, times, payloads)``), emptied."""
        out = [(seg, times, payloads) for seg, (times, payloads, _) in self._open.items()]
        self._open.clear()
        return out

    def __len__(self) -> int:
        return len(self._open)
