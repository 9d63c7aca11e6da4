"""Raw sample batch codec (docs/wire-format.md): encode, decode and per-node stream checks.

``decode_batch`` turns one zenoh payload into a :class:`Batch` or raises :class:`WireError` with
a short ``reason`` code; it parses the samples with a single ``numpy.frombuffer`` over a
structured dtype (no per-sample Python loop).  ``decode_batches`` decodes many payloads of one
stream at once (offline reads), with the same dtypes and checks, falling back to ``decode_batch``
for any payload that is not a plain valid batch.  :class:`StreamChecker` compares consecutive
batches of one node (sequence numbers, timestamps, clock id).

This module must never raise anything but ``WireError`` from ``decode_batch`` whatever the
payload, never pass a non-finite gyroscope/accelerometer value on, and never import zenoh,
the filters or ``api``: it is pure data handling shared by the server and the IMU nodes.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass

import numpy as np

MAGIC = b"BCAP"
VERSION = 1
FLAG_MAG = 0x01
HEADER = struct.Struct("<4sBBHIQ")  # magic, version, flags, count, clock_id, seq
HEADER_SIZE = HEADER.size  # 20
CRC_SIZE = 4
MAX_SAMPLES = 1024



def _sample_dtype(has_mag: bool) -> np.dtype:
    """One sample: ``t_us`` int64, then float32 ``gyr``, ``acc`` [, ``mag``] xyz.  The field ``values``
    overlays all the floats as one (6 or 9) field, so decoding converts them in one step."""
    n_floats = 9 if has_mag else 6
    fields = {"t_us": ("<i8", 0), "values": (("<f4", (n_floats,)), 8), "gyr": (("<f4", (3,)), 8),
              "acc": (("<f4", (3,)), 20)}
    if has_mag:
        fields["mag"] = (("<f4", (3,)), 32)
    return np.dtype({"names": list(fields), "formats": [f for f, _ in fields.values()],
                     "offsets": [o for _, o in fields.values()], "itemsize": 8 + 4 * n_floats})


DTYPE_MAG = _sample_dtype(True)  # 44 bytes
DTYPE_NO_MAG = _sample_dtype(False)  # 32 bytes
MAX_PAYLOAD = HEADER_SIZE + MAX_SAMPLES * DTYPE_MAG.itemsize + CRC_SIZE  # 45 080

_U32 = 1 << 32
_U64 = 1 << 64
_I64_MIN, _I64_MAX = -(1 << 63), (1 << 63) - 1

#: every reason ``decode_batch`` can give, in the order the checks run
REASONS = (
    "bad_type",
    "truncated",
    "bad_magic",
    "bad_version",
    "bad_flags",
    "bad_count",
    "too_large",
    "bad_crc",
    "time_backwards",
    "non_finite",
)


class WireError(ValueError):
    """A payload that is not a valid batch; ``.reason`` is a short snake_case code (REASONS)."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


@dataclass
class Batch:
    """One decoded batch.

    ``t_us`` int64 (n,), ``gyr``/``acc`` float64 (n,3), ``mag`` float64 (n,3) or ``None`` when the
    batch carries no magnetometer (an all-NaN row = no reading for that sample).  ``count`` is the
    number of samples on the wire; ``dropped`` of them had a non-finite gyr/acc and were removed
    (n = count - dropped) and ``kept`` holds the wire indices of the samples kept (``None`` when
    none was dropped: sample i then has sequence number ``seq + i``); ``mag_blanked`` mag rows
    were invalid and replaced by NaN.
    Decoded gyr/acc/mag are column views of one (n, 9) float64 array (not C-contiguous).
    """

    clock_id: int
    seq: int
    t_us: np.ndarray
    gyr: np.ndarray
    acc: np.ndarray
    mag: np.ndarray | None
    count: int = -1
    dropped: int = 0
    mag_blanked: int = 0
    kept: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.count < 0:
            self.count = len(self.t_us) + self.dropped

    def __len__(self) -> int:
        return len(self.t_us)

    @property
    def next_seq(self) -> int:
        """Sequence number the node's next batch should start with."""
        return (self.seq + self.count) % _U64

    def encode(self) -> bytes:
        """The batch as a payload (the samples it holds; dropped ones are gone)."""
        return encode_batch(self.clock_id, self.seq, self.t_us, self.gyr, self.acc, self.mag)


def _xyz(name: str, values, n: int) -> np.ndarray:
    arr = np.asarray(values, dtype=np.float64)
    if arr.shape != (n, 3):
        raise ValueError(f"{name} must have shape ({n}, 3), got {arr.shape}")
    return arr


def _timestamps(t_us) -> np.ndarray:
    """``t_us`` as int64 (n,), or ValueError if it is not one-dimensional integers within int64."""
    try:
        t_in = np.asarray(t_us)
    except (OverflowError, TypeError, ValueError) as err:
        raise ValueError(f"t_us must be integers within int64: {err}") from err
    if t_in.ndim != 1:
        raise ValueError(f"t_us must be one-dimensional, got shape {t_in.shape}")
    kind = t_in.dtype.kind
    if kind == "f" and not np.all(np.isfinite(t_in) & (t_in == np.round(t_in))):
        raise ValueError("t_us must be whole microseconds")
    if kind == "O" and all(isinstance(v, (int, np.integer)) for v in t_in):
        values = [int(v) for v in t_in]  # Python ints beyond int64/uint64 land here
    elif kind in "iuf":
        values = [int(t_in.min()), int(t_in.max())] if t_in.size else []
    else:
        raise ValueError(f"t_us must be integers, got dtype {t_in.dtype}")
    if values and (min(values) < _I64_MIN or max(values) > _I64_MAX):
        raise ValueError("t_us must fit in int64")
    return np.array(values, dtype=np.int64) if kind == "O" else t_in.astype(np.int64)


def encode_batch(clock_id: int, seq: int, t_us, gyr, acc, mag=None) -> bytes:
    """Serialise one batch (docs/wire-format.md); raises ValueError for what the format cannot carry.

    Values are rounded to float32 (beyond its range they become ±inf, which the decoder drops).
    NaN and non-increasing timestamps are written as given: the decoder judges payloads.
    """
    if not (0 <= int(clock_id) < _U32):
        raise ValueError(f"clock_id {clock_id} is outside uint32")
    if not (0 <= int(seq) < _U64):
        raise ValueError(f"seq {seq} is outside uint64")
    t_in = _timestamps(t_us)
    n = t_in.shape[0]
    if not (1 <= n <= MAX_SAMPLES):
        raise ValueError(f"a batch holds 1 to {MAX_SAMPLES} samples, got {n}")
    gyr = _xyz("gyr", gyr, n)
    acc = _xyz("acc", acc, n)
    has_mag = mag is not None
    out = np.empty(n, dtype=DTYPE_MAG if has_mag else DTYPE_NO_MAG)
    out["t_us"] = t_in
    values = out["values"]
    with np.errstate(over="ignore", invalid="ignore"):
        values[:, 0:3] = gyr
        values[:, 3:6] = acc
        if has_mag:
            values[:, 6:9] = _xyz("mag", mag, n)
    head = HEADER.pack(MAGIC, VERSION, FLAG_MAG if has_mag else 0, n, int(clock_id), int(seq))
    body = head + out.tobytes()
    return body + struct.pack("<I", zlib.crc32(body))


def decode_batch(payload) -> Batch:
    """Parse and validate one payload; raises :class:`WireError` (never anything else)."""
    try:
        view = memoryview(payload).cast("B")
    except (TypeError, ValueError) as err:
        raise WireError("bad_type", f"payload must be bytes-like, got {type(payload).__name__}") from err
    size = view.nbytes
    if size > MAX_PAYLOAD:
        raise WireError("too_large", f"{size} bytes exceeds the largest batch, {MAX_PAYLOAD} bytes")
    if size < HEADER_SIZE + CRC_SIZE:
        raise WireError("truncated", f"{size} bytes is shorter than the {HEADER_SIZE + CRC_SIZE}-byte minimum")
    magic, version, flags, count, clock_id, seq = HEADER.unpack_from(view, 0)
    if magic != MAGIC:
        raise WireError("bad_magic", f"magic {magic!r} is not {MAGIC!r}")
    if version != VERSION:
        raise WireError("bad_version", f"version {version} is not supported (this decoder knows {VERSION})")
    if flags & ~FLAG_MAG:
        raise WireError("bad_flags", f"reserved flag bits set in 0x{flags:02x}")
    if count == 0:
        raise WireError("bad_count", "count is 0")
    if count > MAX_SAMPLES:
        raise WireError("too_large", f"count {count} exceeds the maximum of {MAX_SAMPLES}")
    dtype = DTYPE_MAG if flags & FLAG_MAG else DTYPE_NO_MAG
    expected = HEADER_SIZE + count * dtype.itemsize + CRC_SIZE
    if size < expected:
        raise WireError("truncated", f"{size} bytes, count {count} needs {expected}")
    if size > expected:
        raise WireError("bad_count", f"{size} bytes, count {count} needs exactly {expected}")
    (crc,) = struct.unpack_from("<I", view, expected - CRC_SIZE)
    if zlib.crc32(view[: expected - CRC_SIZE]) != crc:
        raise WireError("bad_crc", "CRC-32 mismatch: payload corrupted")

    samples = np.frombuffer(view, dtype=dtype, count=count, offset=HEADER_SIZE)
    t_us = samples["t_us"].astype(np.int64)
    if count > 1 and not (t_us[1:] > t_us[:-1]).all():
        i = int(np.argmin(t_us[1:] > t_us[:-1]))
        raise WireError("time_backwards", f"t_us[{i + 1}]={t_us[i + 1]} is not after t_us[{i}]={t_us[i]}")
    raw = samples["values"]  # float32 (count, 6 or 9)
    has_mag = dtype is DTYPE_MAG
    if np.isfinite(raw).all():  # the common case: nothing to drop or blank
        values = raw.astype(np.float64)
        return Batch(clock_id, seq, t_us, values[:, 0:3], values[:, 3:6], values[:, 6:9] if has_mag else None,
                     count=count)
    with np.errstate(invalid="ignore"):  # a signalling NaN warns when widened
        values = raw.astype(np.float64)
    good = np.isfinite(values[:, 0:6]).all(axis=1)
    kept = int(good.sum())
    if kept == 0:
        raise WireError("non_finite", f"all {count} samples have a non-finite gyroscope or accelerometer value")
    mag_blanked = 0
    if has_mag:
        mag = values[:, 6:9]  # a view: blanking writes into values
        bad_mag = ~(np.isfinite(mag).all(axis=1) | np.isnan(mag).all(axis=1))
        mag[bad_mag] = np.nan
        mag_blanked = int(bad_mag[good].sum())
    index = None
    if kept < count:
        t_us, values, index = t_us[good], values[good], np.flatnonzero(good)
    return Batch(clock_id, seq, t_us, values[:, 0:3], values[:, 3:6], values[:, 6:9] if has_mag else None,
                 count=count, dropped=count - kept, mag_blanked=mag_blanked, kept=index)


@dataclass
class DecodedBatches:
    """Many payloads of one stream decoded together (:func:`decode_batches`).

    Samples of the payloads that decoded, concatenated in payload order: ``t_us`` int64 (n,),
    ``sample_seq`` int64 (n,) (the batch ``seq`` plus the sample's index on the wire),
    ``gyr``/``acc``/``mag`` float64 (n,3) (``mag`` all NaN rows where a batch carries none),
    ``batch`` (n,) index of the payload each sample came from.  Per payload: ``good`` (bool) and
    ``counts`` (samples kept, 0 for a bad payload); ``errors`` the ``(index, WireError)`` of each
    payload that did not decode — exactly what :func:`decode_batch` raises for it.
    """

    good: np.ndarray
    counts: np.ndarray
    errors: list
    t_us: np.ndarray
    sample_seq: np.ndarray
    gyr: np.ndarray
    acc: np.ndarray
    mag: np.ndarray
    batch: np.ndarray


def _payload_dtype(count: int, has_mag: bool) -> np.dtype:
    """A whole payload of ``count`` samples as one record: header, samples, CRC."""
    sample = DTYPE_MAG if has_mag else DTYPE_NO_MAG
    return np.dtype({"names": ["clock_id", "seq", "samples", "crc"],
                     "formats": ["<u4", "<u8", (sample, (count,)), "<u4"],
                     "offsets": [8, 12, HEADER_SIZE, HEADER_SIZE + count * sample.itemsize],
                     "itemsize": HEADER_SIZE + count * sample.itemsize + CRC_SIZE})


def _one_shape(payloads: list) -> bytes | None:
    """The payloads joined when all are ``bytes`` of one length (at least a header and CRC) with
    one header prefix (magic, version, flags, count), else None."""
    if not payloads or set(map(type, payloads)) != {bytes}:
        return None
    size = len(payloads[0])
    if size < HEADER_SIZE + CRC_SIZE or set(map(len, payloads)) != {size}:
        return None
    joined = b"".join(payloads)
    heads = np.frombuffer(joined, dtype=np.uint8).reshape(len(payloads), size)[:, :8]
    return joined if bool((heads == heads[0]).all()) else None


def decode_batches(payloads) -> DecodedBatches:
    """:func:`decode_batch` over many payloads at once, the result concatenated.

    Payloads sharing a length and header prefix (magic, version, flags, count) that pass those
    checks are parsed with one ``numpy.frombuffer`` per group; their CRC, timestamp order and
    finiteness are checked vectorised.  Any payload that is not such a plain valid batch goes
    through :func:`decode_batch` itself, so errors, dropped non-finite samples and blanked
    magnetometer rows are exactly its own (tests/test_wire.py holds the two equal).  Never
    raises for a bad payload: it is reported in ``errors``.
    """
    payloads = list(payloads)
    P = len(payloads)
    groups: dict[tuple, list[int]] = {}
    slow: list[int] = []
    joined_all = _one_shape(payloads)  # the usual case: one length and header prefix, no per-payload loop
    if joined_all is not None:
        groups[(len(payloads[0]), payloads[0][:8])] = list(range(P))
    else:
        for i, p in enumerate(payloads):
            if type(p) is bytes and len(p) >= HEADER_SIZE + CRC_SIZE:
                groups.setdefault((len(p), p[:8]), []).append(i)
            else:
                slow.append(i)
    fast: list[tuple[np.ndarray, np.ndarray]] = []  # (payload indices, records)
    for (size, head), idx in groups.items():
        magic, version, flags, count = struct.unpack("<4sBBH", head)
        has_mag = bool(flags & FLAG_MAG)
        itemsize = (DTYPE_MAG if has_mag else DTYPE_NO_MAG).itemsize
        if (magic != MAGIC or version != VERSION or flags & ~FLAG_MAG or not 0 < count <= MAX_SAMPLES
                or size != HEADER_SIZE + count * itemsize + CRC_SIZE):
            slow += idx
            continue
        joined = joined_all if joined_all is not None else b"".join([payloads[i] for i in idx])
        rec = np.frombuffer(joined, dtype=_payload_dtype(count, has_mag), count=len(idx))
        crc_ok = np.fromiter((zlib.crc32(payloads[i][:-CRC_SIZE]) for i in idx), np.uint32, len(idx)) == rec["crc"]
        samples = rec["samples"]
        t = samples["t_us"]
        ok = crc_ok & np.isfinite(samples["values"]).all(axis=(1, 2))
        if count > 1:
            ok &= (t[:, 1:] > t[:, :-1]).all(axis=1)
        idx_a = np.asarray(idx, dtype=np.intp)
        if not ok.all():
            slow += idx_a[~ok].tolist()
            idx_a, rec = idx_a[ok], rec[ok]
        if len(idx_a):
            fast.append((idx_a, rec))
    errors: list[tuple[int, WireError]] = []
    decoded: dict[int, Batch] = {}
    for i in sorted(slow):
        try:
            decoded[i] = decode_batch(payloads[i])
        except WireError as err:
            errors.append((i, err))
    counts = np.zeros(P, dtype=np.int64)
    for idx_a, rec in fast:
        counts[idx_a] = rec["samples"].shape[1]
    for i, b in decoded.items():
        counts[i] = len(b.t_us)
    good = np.ones(P, dtype=bool)
    for i, _ in errors:
        good[i] = False
    starts = np.zeros(P, dtype=np.int64)
    np.cumsum(counts[:-1], out=starts[1:])
    n = int(counts.sum())
    t_us = np.empty(n, dtype=np.int64)
    sample_seq = np.empty(n, dtype=np.int64)
    values = np.full((n, 9), np.nan)
    for idx_a, rec in fast:
        s = rec["samples"]
        k = s.shape[1]
        at = (starts[idx_a][:, None] + np.arange(k)).ravel()
        t_us[at] = s["t_us"].ravel()
        sample_seq[at] = (rec["seq"].astype(np.int64)[:, None] + np.arange(k)).ravel()
        v = s["values"]
        values[at, :v.shape[2]] = v.reshape(-1, v.shape[2])
    for i, b in decoded.items():
        a, k = int(starts[i]), len(b.t_us)
        t_us[a:a + k] = b.t_us
        base = np.arange(b.count, dtype=np.int64) if b.kept is None else b.kept.astype(np.int64)
        sample_seq[a:a + k] = (b.seq + base) if b.seq < 1 << 63 else (np.int64(b.seq - _U64) + base)
        values[a:a + k, 0:3], values[a:a + k, 3:6] = b.gyr, b.acc
        if b.mag is not None:
            values[a:a + k, 6:9] = b.mag
    return DecodedBatches(good, counts, errors, t_us, sample_seq, values[:, 0:3].copy(), values[:, 3:6].copy(),
                          values[:, 6:9].copy(), np.repeat(np.arange(P), counts))


class StreamChecker:
    """Checks consecutive batches of one node (docs/wire-format.md, "Stream checks").

    ``check(batch)`` returns the problems found; ``should_drop(problems)`` says whether the batch
    must be dropped (``seq_repeat``, ``time_backwards``).  A dropped batch leaves the state alone;
    after ``resync_after`` consecutive dropped batches that continue one another the checker adopts
    that stream (problem ``resync``), so a node restarted without a new clock id recovers.
    """

    DROP = frozenset({"seq_repeat", "time_backwards"})

    def __init__(self, resync_after: int = 10):
        self.resync_after = resync_after
        self.clock_id: int | None = None
        self.next_seq: int | None = None
        self.last_t_us: int | None = None
        self.gap_samples = 0
        self.counts: dict[str, int] = {}
        self._rejected_run = 0
        self._candidate: tuple[int, int] | None = None  # (next_seq, last_t_us) of the dropped run

    @classmethod
    def should_drop(cls, problems: list[str]) -> bool:
        return any(p in cls.DROP for p in problems)

    def check(self, batch: Batch) -> list[str]:
        problems: list[str] = []
        if batch.dropped:
            problems.append("non_finite")
        if len(batch) == 0:  # only reachable with a hand-built Batch
            return problems
        first_t, last_t = int(batch.t_us[0]), int(batch.t_us[-1])
        if self.clock_id is None or batch.clock_id != self.clock_id:
            if self.clock_id is not None:
                problems.append("clock_change")
            return self._accept(batch, problems, last_t)
        delta = (batch.seq - self.next_seq) % _U64
        drop = "seq_repeat" if delta >= 1 << 63 else "time_backwards" if first_t <= self.last_t_us else None
        if drop:  # one drop reason per batch, so counts per reason add up to dropped batches
            problems.append(drop)
            if self._continues_candidate(batch, first_t):
                self._rejected_run += 1
            else:
                self._rejected_run = 1
            self._candidate = (batch.next_seq, last_t)
            if self._rejected_run >= self.resync_after:
                problems[-1] = "resync"
                return self._accept(batch, problems, last_t)
            self._count(problems)
            return problems
        if delta:
            problems.append("seq_gap")
            self.gap_samples += delta
        return self._accept(batch, problems, last_t)

    def _continues_candidate(self, batch: Batch, first_t: int) -> bool:
        if self._candidate is None:
            return False
        cand_seq, cand_t = self._candidate
        return (batch.seq - cand_seq) % _U64 < 1 << 63 and first_t > cand_t

    def _accept(self, batch: Batch, problems: list[str], last_t: int) -> list[str]:
        self.clock_id = batch.clock_id
        self.next_seq = batch.next_seq
        self.last_t_us = last_t
        self._rejected_run = 0
        self._candidate = None
        self._count(problems)
        return problems

    def _count(self, problems: list[str]) -> None:
        for p in problems:
            self.counts[p] = self.counts.get(p, 0) + 1
