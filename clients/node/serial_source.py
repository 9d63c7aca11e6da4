"""Serial CSV source of the IMU node: text lines from a device → chunks of samples to publish.

Each line is one sample, ``t_us,gx,gy,gz,ax,ay,az,mx,my,mz`` (µs on the device clock, rad/s,
m/s², µT); the three mag fields may be empty (no reading for that sample) or left off (7 fields).
A line that cannot be used is skipped and counted by reason in ``CsvBatcher.malformed``
(``LINE_REASONS``); blank lines, ``#`` comments and a ``t_us,...`` header are counted in
``ignored``.  Good samples are grouped into :class:`SerialChunk` s of up to ``batch_size``
samples (or ``max_span_us`` of device time, or whatever is pending after ``idle_flush_s``
without input), ready for ``NodePublisher.send``.  A device clock that jumps back by more than
``reset_backwards_us`` restarted: the chunk ``epoch`` goes up, and the publisher must start a new
clock id (the server then restarts its sequence and clock checks).

:func:`open_serial` opens a tty with the standard library only (``os.open`` + ``termios``: raw
8N1, the given baud rate, non-blocking); :class:`SerialSource` reads lines from it.

This module must never drop a parseable sample without counting it, never block forever
(reads wait at most ``poll_s``), and never import zenoh, the server runtime or ``api``.
"""

from __future__ import annotations

import errno
import math
import os
import re
import select
import termios
import threading
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import numpy as np

MAX_LINE = 512  # bytes; a longer line is noise (or a missing newline) and is dropped whole
MAX_BATCH = 1024  # server.protocol.wire.MAX_SAMPLES
LINE_REASONS = (
    "too_long", "encoding", "field_count", "bad_time", "bad_number", "non_finite", "partial_mag",
    "time_backwards", "truncated_line",
)
_INT_RE = re.compile(r"^-?[0-9]+$")
_I64_MIN, _I64_MAX = -(1 << 63), (1 << 63) - 1
_NAN3 = (math.nan, math.nan, math.nan)


class LineError(ValueError):
    """A CSV line that is not a usable sample; ``.reason`` is one of ``LINE_REASONS``."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


@dataclass
class SerialChunk:
    """Consecutive samples of one device clock epoch: ``t_us`` int64 (n,), gyr/acc (n,3), mag
    (n,3) with NaN rows where a sample had no reading, or ``None`` when no sample had one."""

    t_us: np.ndarray
    gyr: np.ndarray
    acc: np.ndarray
    mag: np.ndarray | None
    epoch: int

    def __len__(self) -> int:
        return len(self.t_us)


def parse_line(line: str) -> tuple[int, tuple[float, ...], tuple[float, float, float] | None]:
    """``(t_us, (gx, gy, gz, ax, ay, az), (mx, my, mz) | None)``; raises :class:`LineError`."""
    fields = [f.strip() for f in line.split(",")]
    if len(fields) not in (7, 10):
        raise LineError("field_count", f"{len(fields)} fields, expected 10 (or 7 without mag)")
    if not _INT_RE.match(fields[0]) or not (_I64_MIN <= int(fields[0]) <= _I64_MAX):
        raise LineError("bad_time", f"t_us {fields[0][:32]!r} is not an integer within int64")
    values = _floats(fields[1:7])
    mag = None
    if len(fields) == 10:
        empty = [f == "" for f in fields[7:]]
        if all(empty):
            mag = None
        elif any(empty):
            raise LineError("partial_mag", "some but not all magnetometer fields are empty")
        else:
            mag = _floats(fields[7:])
    return int(fields[0]), values, mag


def _floats(fields: list[str]) -> tuple[float, ...]:
    values = []
    for field in fields:
        try:
            if "_" in field:  # float() would read "1_0" as 10: not a number a sensor prints
                raise ValueError
            values.append(float(field))
        except ValueError:
            raise LineError("bad_number", f"{field[:32]!r} is not a number") from None
    if not all(math.isfinite(v) for v in values):
        raise LineError("non_finite", "NaN or infinity in a sample")
    return tuple(values)


class CsvBatcher:
    """Turns lines into :class:`SerialChunk` s and counts what it had to skip."""

    def __init__(self, batch_size: int = 10, max_span_us: int = 100_000, reset_backwards_us: int = 1_000_000):
        if not (1 <= batch_size <= MAX_BATCH):
            raise ValueError(f"batch_size must be 1 to {MAX_BATCH}, got {batch_size}")
        self.batch_size = int(batch_size)
        self.max_span_us = int(max_span_us)
        self.reset_backwards_us = int(reset_backwards_us)
        self.malformed: Counter[str] = Counter()
        self.ignored: Counter[str] = Counter()
        self.lines = 0
        self.samples = 0
        self.epoch = 0
        self._last_t: int | None = None
        self._pending: list[tuple[int, tuple, tuple | None]] = []

    def feed(self, line: str | bytes) -> list[SerialChunk]:
        """One line (with or without its newline); returns the chunks it completed (0, 1 or 2)."""
        self.lines += 1
        if isinstance(line, bytes):
            if len(line) > MAX_LINE:
                self.malformed["too_long"] += 1
                return []
            try:
                line = line.decode("utf-8")
            except UnicodeDecodeError:
                self.malformed["encoding"] += 1
                return []
        elif len(line) > MAX_LINE:
            self.malformed["too_long"] += 1
            return []
        text = line.strip()
        if not text:
            self.ignored["blank"] += 1
            return []
        if text.startswith("#"):
            self.ignored["comment"] += 1
            return []
        if text.split(",", 1)[0].strip().lower() == "t_us":
            self.ignored["header"] += 1
            return []
        try:
            t_us, values, mag = parse_line(text)
        except LineError as err:
            self.malformed[err.reason] += 1
            return []
        out: list[SerialChunk] = []
        if self._last_t is not None and t_us <= self._last_t:
            if self._last_t - t_us <= self.reset_backwards_us:
                self.malformed["time_backwards"] += 1
                return []
            out += self.flush()  # the device clock restarted: a new epoch
            self.epoch += 1
        elif self._pending and t_us - self._pending[0][0] > self.max_span_us:
            out += self.flush()
        self._last_t = t_us
        self._pending.append((t_us, values, mag))
        self.samples += 1
        if len(self._pending) >= self.batch_size:
            out += self.flush()
        return out

    def flush(self) -> list[SerialChunk]:
        """The pending samples as a chunk (an empty list when nothing is pending)."""
        if not self._pending:
            return []
        pending, self._pending = self._pending, []
        t_us = np.array([p[0] for p in pending], dtype=np.int64)
        six = np.array([p[1] for p in pending], dtype=np.float64)
        mag = None
        if any(p[2] is not None for p in pending):
            mag = np.array([p[2] if p[2] is not None else _NAN3 for p in pending], dtype=np.float64)
        return [SerialChunk(t_us, six[:, :3].copy(), six[:, 3:].copy(), mag, self.epoch)]

    def stats(self) -> dict:
        """Counts for a status line: lines, samples, malformed by reason, ignored by kind, epoch."""
        return {"lines": self.lines, "samples": self.samples, "malformed": dict(self.malformed),
                "ignored": dict(self.ignored), "clock_restarts": self.epoch}


class MultiBatcher:
    """The multi-segment line protocol (version 2, docs/nodes.md): ``segment,t_us,gx,...`` lines
    of several segments on one line; each segment's rest of line goes to its own
    :class:`CsvBatcher` (its own epochs and counts).  ``feed``/``flush`` return
    ``(segment, SerialChunk)`` pairs; a line naming a segment not in ``segments`` is counted as
    ``malformed["unknown_segment"]``."""

    def __init__(self, segments: Iterable[str], batch_size: int = 10, max_span_us: int = 100_000):
        self.segments = {name: CsvBatcher(batch_size=batch_size, max_span_us=max_span_us) for name in segments}
        if not self.segments:
            raise ValueError("MultiBatcher needs at least one segment")
        self.malformed: Counter[str] = Counter()
        self.ignored: Counter[str] = Counter()
        self.lines = 0

    def feed(self, line: str | bytes) -> list[tuple[str, SerialChunk]]:
        if isinstance(line, bytes):
            try:
                line = line.decode("utf-8")
            except UnicodeDecodeError:
                self.lines += 1
                self.malformed["encoding"] += 1
                return []
        text = line.strip()
        if not text or text.startswith("#") or text.startswith("segment,"):
            self.lines += 1
            self.ignored["comment" if text.startswith("#") else "header" if text else "blank"] += 1
            return []
        name, _, rest = text.partition(",")
        batcher = self.segments.get(name)
        if batcher is None:
            self.lines += 1
            self.malformed["unknown_segment"] += 1
            return []
        return [(name, c) for c in batcher.feed(rest)]

    def flush(self) -> list[tuple[str, SerialChunk]]:
        return [(name, c) for name, b in self.segments.items() for c in b.flush()]

    def stats(self) -> dict:
        return {"lines": self.lines + sum(b.lines for b in self.segments.values()),
                "malformed": dict(self.malformed), "ignored": dict(self.ignored),
                "segments": {name: b.stats() for name, b in self.segments.items()}}


def read_chunks(lines: Iterable[str | bytes], batcher: CsvBatcher | None = None) -> Iterator[SerialChunk]:
    """Chunks from any iterable of lines (a text file, a list); the rest is flushed at the end."""
    batcher = batcher or CsvBatcher()
    for line in lines:
        yield from batcher.feed(line)
    yield from batcher.flush()


# --- serial device ----------------------------------------------------------------------------

BAUD_RATES = {
    rate: getattr(termios, f"B{rate}")
    for rate in (9600, 19200, 38400, 57600, 115200, 230400, 460800, 500000, 576000, 921600,
                 1000000, 1500000, 2000000, 3000000, 4000000)
    if hasattr(termios, f"B{rate}")
}


def open_serial(path: str, baud: int = 115200) -> int:
    """Open a tty in raw 8N1 mode at ``baud``, non-blocking; returns the file descriptor.

    Raises ValueError for an unsupported baud rate and OSError (with the path) when the device
    cannot be opened or is not a terminal.
    """
    if baud not in BAUD_RATES:
        raise ValueError(f"unsupported baud rate {baud}; use one of {sorted(BAUD_RATES)}")
    fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    try:
        attrs = termios.tcgetattr(fd)
        iflag, oflag, cflag, lflag, _, _, cc = attrs
        iflag &= ~(termios.IGNBRK | termios.BRKINT | termios.PARMRK | termios.ISTRIP | termios.INLCR
                   | termios.IGNCR | termios.ICRNL | termios.IXON | termios.IXOFF)
        oflag &= ~termios.OPOST
        lflag &= ~(termios.ECHO | termios.ECHONL | termios.ICANON | termios.ISIG | termios.IEXTEN)
        cflag &= ~(termios.CSIZE | termios.PARENB | termios.CSTOPB)
        cflag |= termios.CS8 | termios.CREAD | termios.CLOCAL
        cc = list(cc)
        cc[termios.VMIN] = 0
        cc[termios.VTIME] = 0
        speed = BAUD_RATES[baud]
        termios.tcsetattr(fd, termios.TCSANOW, [iflag, oflag, cflag, lflag, speed, speed, cc])
        termios.tcflush(fd, termios.TCIFLUSH)  # drop whatever arrived before we were listening
    except termios.error as err:
        os.close(fd)
        raise OSError(errno.ENOTTY, f"{path} is not a serial device: {err}") from None
    return fd


class SerialSource:
    """Lines from a serial device (path) turned into chunks; use as a context manager.

    ``chunks(stop)`` yields until ``stop`` (a threading.Event) is set or the device goes away
    (``end_reason`` then says why: ``stopped``, ``eof`` or ``error: ...``).  A partial line at the
    end is dropped and counted (``malformed["truncated_line"]``).
    """

    def __init__(self, path: str, baud: int = 115200, *, batch_size: int = 10, max_span_us: int = 100_000,
                 idle_flush_s: float = 0.2, poll_s: float = 0.05, batcher: CsvBatcher | MultiBatcher | None = None):
        self.path = path
        # a MultiBatcher makes chunks() yield (segment, chunk) pairs
        self.batcher = batcher or CsvBatcher(batch_size=batch_size, max_span_us=max_span_us)
        self.idle_flush_s = float(idle_flush_s)
        self.poll_s = float(poll_s)
        self.end_reason: str | None = None
        self._fd: int | None = open_serial(path, baud)
        self._partial = b""
        self._discarding = False  # inside an over-long line, until its newline

    def __enter__(self) -> SerialSource:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def _lines(self, data: bytes) -> list[bytes]:
        buf = self._partial + data
        *lines, self._partial = buf.split(b"\n")
        if self._discarding and lines:
            lines = lines[1:]  # the tail of an over-long line
            self._discarding = False
        if len(self._partial) > MAX_LINE:
            self.batcher.lines += 1
            self.batcher.malformed["too_long"] += 1
            self._partial = b""
            self._discarding = True
        return lines

    def chunks(self, stop: threading.Event | None = None) -> Iterator[SerialChunk]:
        if self._fd is None:
            raise ValueError("SerialSource is closed")
        idle = 0.0
        while stop is None or not stop.is_set():
            try:
                ready, _, _ = select.select([self._fd], [], [], self.poll_s)
                data = os.read(self._fd, 65536) if ready else None
            except OSError as err:
                # EIO: the other end of a pseudo-terminal closed, or a USB adapter was unplugged
                self.end_reason = "eof" if err.errno == errno.EIO else f"error: {err}"
                break
            if data is None:
                idle += self.poll_s
                if idle >= self.idle_flush_s:
                    yield from self.batcher.flush()
                    idle = 0.0
                continue
            if data == b"":
                self.end_reason = "eof"
                break
            idle = 0.0
            for line in self._lines(data):
                yield from self.batcher.feed(line)
        else:
            self.end_reason = "stopped"
        if self._partial.strip():
            self.batcher.lines += 1
            self.batcher.malformed["truncated_line"] += 1
            self._partial = b""
        yield from self.batcher.flush()
