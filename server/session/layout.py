"""The layout of a bodycap session file (MCAP) and the synchronous writer of that layout.

One MCAP file per suit session, ``<suit>_<UTC start YYYYmmddTHHMMSSZ>[-n].mcap``, zstd chunks.
Channels (all JSON unless said otherwise; see docs/sessions.md):

- ``/raw/<segment>``: the wire payload exactly as received (no schema, encoding
  ``bodycap-wire``), one message per batch, ``log_time`` = server receive time, ``sequence`` =
  the batch's first sample sequence number (mod 2**32).  Replay republishes these bit for bit.
- ``/imu/<segment>`` (``bodycap.ImuSample``): one message per sample: node timestamp, sequence,
  server receive time and the values, so Foxglove's Plot panel reads fields.
- ``/orientation/<segment>`` (``foxglove.PoseInFrame``): fused orientations, frame ``world``.
- ``/skeleton`` (``foxglove.FrameTransforms``): world→root→… transforms of every frame.
- ``/pose`` (``bodycap.SkeletonFrame``): the skeleton frame JSON exactly as published.
- ``/joints`` (``bodycap.JointAngles``), ``/events`` (``bodycap.Event``).
- Files written offline (reprocess, the block writers below) have no ``/pose`` but ``/status``
  (``bodycap.SegmentStatus``, on changes), keep joint conventions in the ``/joints`` channel
  metadata and write fixed-point numbers (docs/sessions.md, "Files written offline").
- Metadata ``bodycap.session``, ``bodycap.labels``, ``bodycap.config``: written at the start and
  written again whenever they change (coalesced to one record per flush); the LAST record of a
  name is the valid one.

:class:`SessionWriter` is single-threaded and raises ``OSError`` on I/O failure; the recorder's
thread (``server.session.recorder``) writes message by message, offline reprocessing writes blocks of
frames at once (``write_orientation_series`` / ``write_frame_series``: fixed-width JSON rows built
with numpy, see "Batch encoding").  The block writers give the per-frame documents in the offline
layout: fixed-point numbers, no ``/pose`` (``/status`` for the statuses), conventions in the
``/joints`` channel metadata (docs/sessions.md, "Files written offline");
``sessions.load_session`` reads both alike.  This
module must never touch zenoh, the API or the filters.
"""

from __future__ import annotations

import json
import math
import re
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from server.session.mcap_writer import LeanWriter, message_block

FORMAT_VERSION = "1"
PROFILE = "bodycap"
CHUNK_SIZE = 64 * 1024  # small chunks: a crash loses at most the open one (and ≤ 1 s, see flush)

META_SESSION = "bodycap.session"
META_LABELS = "bodycap.labels"
META_CONFIG = "bodycap.config"
LABEL_KEYS = ("subject", "trial", "notes")

RAW_ENCODING = "bodycap-wire"
EVENT_KINDS = ("calibration", "node_join", "node_leave", "session_start", "session_stop", "note")

# Session ids are file stems.  What we create matches NEW_ID_RE; what we accept to read is any
# plain file stem (recovered files are ``<id>.recovered``), never a path.
NEW_ID_RE = re.compile(r"^[a-z0-9_-]+_\d{8}T\d{6}Z(-\d+)?$")
ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,200}$")


def valid_session_id(session_id: object) -> bool:
    """True when ``session_id`` is a plain file stem that cannot escape the sessions directory."""
    return isinstance(session_id, str) and bool(ID_RE.match(session_id)) and ".." not in session_id


def new_session_id(suit: str, start_ns: int, taken: set[str] | None = None,
                   directory: Path | None = None) -> str:
    """``<suit>_<UTC start>``, with ``-2``, ``-3``… when that name is taken (set or on disk)."""
    stamp = datetime.fromtimestamp(start_ns / 1e9, tz=timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    base = f"{suit}_{stamp}"
    candidate, n = base, 1
    while (taken and candidate in taken) or (directory is not None and (directory / f"{candidate}.mcap").exists()):
        n += 1
        candidate = f"{base}-{n}"
    return candidate


# ------------------------------------------------------------------------------------------
# JSON schemas
# ------------------------------------------------------------------------------------------

_TIME = {
    "type": "object", "title": "time",
    "properties": {"sec": {"type": "integer", "minimum": 0},
                   "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}},
    "required": ["sec", "nsec"],
}
_VEC3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"},
         "required": ["x", "y", "z"]}
_QUAT = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"},
         "required": ["x", "y", "z", "w"]}

IMU_SCHEMA = {
    "title": "bodycap.ImuSample",
    "description": "One raw IMU sample as received (values as sent, float32 on the wire)",
    "type": "object",
    "properties": {
        "timestamp": {**_TIME, "description": "estimated server time of the sample"},
        "t_us": {"type": "integer", "description": "node timestamp, µs, node clock"},
        "seq": {"type": "integer", "description": "sample sequence number"},
        "clock_id": {"type": "integer"},
        "recv_time_ns": {"type": "integer", "description": "server receive time of its batch, ns (Unix)"},
        "gyr": {**_VEC3, "description": "rad/s"},
        "acc": {**_VEC3, "description": "m/s²"},
        "mag": {"anyOf": [{**_VEC3, "description": "µT"}, {"type": "null"}]},
    },
    "required": ["timestamp", "t_us", "seq", "clock_id", "recv_time_ns", "gyr", "acc", "mag"],
}

POSE_IN_FRAME_SCHEMA = {
    "title": "foxglove.PoseInFrame",
    "description": "A timestamped pose for an object in a reference frame",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "frame_id": {"type": "string"},
        "pose": {"type": "object", "properties": {"position": _VEC3, "orientation": _QUAT},
                 "required": ["position", "orientation"]},
    },
    "required": ["timestamp", "frame_id", "pose"],
}

_FRAME_TRANSFORM = {
    "title": "foxglove.FrameTransform",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "parent_frame_id": {"type": "string"},
        "child_frame_id": {"type": "string"},
        "translation": _VEC3,
        "rotation": _QUAT,
    },
    "required": ["timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"],
}
FRAME_TRANSFORMS_SCHEMA = {
    "title": "foxglove.FrameTransforms",
    "description": "An array of FrameTransform messages",
    "type": "object",
    "properties": {"transforms": {"type": "array", "items": _FRAME_TRANSFORM}},
    "required": ["transforms"],
}

SEGMENT_STATUS_SCHEMA = {
    "title": "bodycap.SegmentStatus",
    "description": "every segment's status from this frame on (written when one changes)",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "seq": {"type": "integer", "description": "the first frame with these statuses"},
        "segments": {"type": "object", "additionalProperties": {
            "type": "string", "enum": ["ok", "stale", "uncalibrated", "missing"]}},
    },
    "required": ["timestamp", "seq", "segments"],
}

JOINTS_SCHEMA = {
    "title": "bodycap.JointAngles",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "seq": {"type": "integer"},
        "joints": {"type": "object", "additionalProperties": {
            "type": "object",
            "properties": {"convention": {"type": "string"},
                           "names": {"type": "array", "items": {"type": "string"}},
                           "degrees": {"type": "array", "items": {"type": "number"}}},
        }},
    },
    "required": ["timestamp", "joints"],
}

EVENT_SCHEMA = {
    "title": "bodycap.Event",
    "type": "object",
    "properties": {"timestamp": _TIME, "kind": {"type": "string", "enum": list(EVENT_KINDS)},
                   "data": {"type": "object"}},
    "required": ["timestamp", "kind", "data"],
}


def _skeleton_frame_schema() -> dict:
    from server.schemas import SkeletonFrame

    return {"title": "bodycap.SkeletonFrame", **SkeletonFrame.model_json_schema()}


SCHEMAS: dict[str, dict] = {
    "bodycap.ImuSample": IMU_SCHEMA,
    "foxglove.PoseInFrame": POSE_IN_FRAME_SCHEMA,
    "foxglove.FrameTransforms": FRAME_TRANSFORMS_SCHEMA,
    "bodycap.JointAngles": JOINTS_SCHEMA,
    "bodycap.SegmentStatus": SEGMENT_STATUS_SCHEMA,
    "bodycap.Event": EVENT_SCHEMA,
}


def stamp(t_ns: int) -> dict:
    t_ns = max(int(t_ns), 0)
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


def meta_strings(data: Mapping[str, Any]) -> dict[str, str]:
    """MCAP metadata holds str → str: strings stay, everything else is stored as JSON."""
    out = {}
    for k, v in data.items():
        if v is None:
            continue
        out[str(k)] = v if isinstance(v, str) else json.dumps(v, default=_json_default)
    return out


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    if hasattr(obj, "model_dump"):
        return obj.model_dump()
    if hasattr(obj, "to_dict"):
        return obj.to_dict()
    return str(obj)


def dumps(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":"), default=_json_default, allow_nan=False).encode()


# ------------------------------------------------------------------------------------------
# Skeleton frame → foxglove.FrameTransforms
# ------------------------------------------------------------------------------------------

def _qmul(p, q):
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return (pw * qw - px * qx - py * qy - pz * qz, pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx, pw * qz + px * qy - py * qx + pz * qw)


def _qrot_inv(q, v):
    """Rotate ``v`` by the inverse of unit quaternion ``q`` (earth → segment frame)."""
    w, x, y, z = q
    x, y, z = -x, -y, -z
    vx, vy, vz = v
    # t = 2 * cross(q.xyz, v); v' = v + w t + cross(q.xyz, t)
    tx, ty, tz = 2 * (y * vz - z * vy), 2 * (z * vx - x * vz), 2 * (x * vy - y * vx)
    return (vx + w * tx + (y * tz - z * ty), vy + w * ty + (z * tx - x * tz),
            vz + w * tz + (x * ty - y * tx))


def frame_transforms(segments: Mapping[str, Any], parents: Mapping[str, str | None], t_ns: int,
                     world: str = "world") -> dict:
    """FrameTransforms for one frame: root segments under ``world``, children under parents.

    ``segments`` maps name → object with ``orientation`` [w,x,y,z] and ``position`` [x,y,z]
    (earth frame).  A child's transform is expressed in its parent's frame, so the 3D panel
    draws the tree; a segment whose parent is absent hangs from ``world``.
    """
    ts = stamp(t_ns)
    transforms = []
    for name, seg in segments.items():
        q = tuple(float(v) for v in seg.orientation)
        p = tuple(float(v) for v in seg.position)
        parent = parents.get(name)
        if parent is not None and parent in segments:
            pq = tuple(float(v) for v in segments[parent].orientation)
            pp = tuple(float(v) for v in segments[parent].position)
            d = _qrot_inv(pq, (p[0] - pp[0], p[1] - pp[1], p[2] - pp[2]))
            r = _qmul((pq[0], -pq[1], -pq[2], -pq[3]), q)
            parent_id = parent
        else:
            d, r, parent_id = p, q, world
        transforms.append({
            "timestamp": ts, "parent_frame_id": parent_id, "child_frame_id": name,
            "translation": {"x": d[0], "y": d[1], "z": d[2]},
            "rotation": {"x": r[1], "y": r[2], "z": r[3], "w": r[0]},
        })
    return {"transforms": transforms}


def num(x: float) -> str:
    """A float as JSON: shortest exact repr, ``null`` when not finite."""
    return repr(x) if math.isfinite(x) else "null"


_TF_FMT = ('{"timestamp":{"sec":%d,"nsec":%d},"parent_frame_id":%s,"child_frame_id":%s,'
           '"translation":{"x":%s,"y":%s,"z":%s},"rotation":{"x":%s,"y":%s,"z":%s,"w":%s}}')


def frame_transforms_json(segments: Mapping[str, Any], parents: Mapping[str, str | None], t_ns: int,
                          world: str = "world") -> bytes:
    """:func:`frame_transforms` encoded as JSON (the same document, built without ``json``)."""
    tf = frame_transforms(segments, parents, t_ns, world)["transforms"]
    sec, nsec = divmod(max(int(t_ns), 0), 1_000_000_000)
    parts = []
    for t in tf:
        tr, r = t["translation"], t["rotation"]
        parts.append(_TF_FMT % (sec, nsec, json.dumps(t["parent_frame_id"]), json.dumps(t["child_frame_id"]),
                                num(tr["x"]), num(tr["y"]), num(tr["z"]),
                                num(r["x"]), num(r["y"]), num(r["z"]), num(r["w"])))
    return ('{"transforms":[' + ",".join(parts) + "]}").encode()


# ------------------------------------------------------------------------------------------
# Batch encoding: the JSON text of many messages at once (numpy, no Python object per value)
# ------------------------------------------------------------------------------------------
#
# Offline writers (reprocess) encode thousands of messages of one channel in one go: every row
# has the same width, so a block of rows is one (n, width) uint8 array filled column by column
# from a template.  Numbers have fixed widths: frame values are fixed-point text of 12 bytes
# (:func:`fixed_fields`, the precision stated there); others, and frame values out of its range,
# 24 bytes, ``±d.dddddddddddddddde±ddd`` (:func:`float_fields`: 17 significant digits, correctly
# rounded through 80-bit long double, so parsing gives back the very same float64, like ``repr``),
# with a space for ``+``; ``null`` (space-padded) when not finite; an integer is right-aligned,
# padded with spaces.  JSON allows that whitespace.

def _u32_table(strings) -> np.ndarray:
    return np.frombuffer(b"".join(strings), dtype="<u4").copy()


_DIG4 = _u32_table(b"%04d" % i for i in range(10000))
_DIG3E = _u32_table(b"%03de" % i for i in range(1000))
_HEAD = _u32_table(b"%s%d.%d" % (s, i // 10, i % 10) for s in (b" ", b"-") for i in range(100))
_EXP = _u32_table(b"%+04d" % e for e in range(-400, 400))
_P10 = np.longdouble(10) ** np.arange(-300, 350).astype(np.longdouble)  # _P10[k + 300] = 10**k
FLOAT_WIDTH = 24
_TWO63 = np.longdouble(2) ** 63
_NULL = np.frombuffer(b"null".rjust(FLOAT_WIDTH), "<u4")


def float_fields(x: Any) -> np.ndarray:
    """``(n, 24)`` uint8: each value of ``x`` (flattened) as JSON text that parses back exactly."""
    x = np.asarray(x, dtype=np.float64).ravel()
    n = len(x)
    out = np.empty((n, 6), "<u4")
    finite = np.isfinite(x)
    all_finite = bool(finite.all())
    a = np.abs(x)
    if not all_finite:
        a[~finite] = 0.0
    nz = a > 0
    # decimal exponent from the binary one (may be one too low; fixed below), 17-digit mantissa
    # in 80-bit long double, rounded to an integer by adding and removing 2**63 (round to even)
    e = np.frexp(a)[1].astype(np.int64)
    e -= 1
    e *= 78913
    e >>= 18                                                  # floor(e2 * log10(2)), exact here
    e[~nz] = 0
    al = a.astype(np.longdouble)
    m = ((al * _P10[316 - e] + _TWO63) - _TWO63).astype(np.int64)   # 10**15 < m < 10**17 + 1
    for fix, step in ((m >= 10 ** 17, 1), (nz & (m < 10 ** 16), -1)):
        if fix.any():
            e[fix] += step
            m[fix] = ((al[fix] * _P10[316 - e[fix]] + _TWO63) - _TWO63).astype(np.int64)
    q, g = np.divmod(m, 1000)
    out[:, 4] = _DIG3E[g]
    for col in (3, 2, 1):
        q, g = np.divmod(q, 10000)
        out[:, col] = _DIG4[g]
    q += np.signbit(x) * 100
    out[:, 0] = _HEAD[q]
    e += 400
    out[:, 5] = _EXP[e]
    if not all_finite:
        out[~finite] = _NULL
    return out.view(np.uint8)


# Numbers of the frame channels written offline (docs/sessions.md, "Files written offline"):
# fixed-point text of FIXED_WIDTH bytes, a sign (space or ``-``) in front,
#   ``UNIT_DECIMALS`` (9) decimals, ``±d.ddddddddd``, for |x| < 10: quaternion components, positions
#     and translations in metres (error ≤ 5e-10, the float64 product x·10⁹ aside);
#   ``ANGLE_DECIMALS`` (7) decimals, ``±ddd.ddddddd`` (integer part right-aligned, padded with
#     spaces), for |x| < 1000: joint angles in degrees (error ≤ 5e-8°).
# A block with a value out of that range is written with :func:`float_fields` (exact) instead.
FIXED_WIDTH = 12
UNIT_DECIMALS = 9
ANGLE_DECIMALS = 7
_SINT = _u32_table((b"-%d" % i if neg else b"%d" % i).rjust(4) for neg in (0, 1) for i in range(1000))
_DOT3 = _u32_table(b".%03d" % i for i in range(1000))
_NULL_FIXED = np.frombuffer(b"null".rjust(FIXED_WIDTH), "<u4")


def fixed_fields(x: Any, decimals: int = UNIT_DECIMALS) -> np.ndarray | None:
    """``(n, 12)`` uint8: each value of ``x`` (flattened) as fixed-point JSON text with ``decimals``
    (``UNIT_DECIMALS``: |x| < 10, ``ANGLE_DECIMALS``: |x| < 1000), ``null`` when not finite; None
    when a finite value does not fit (then write :func:`float_fields`)."""
    if decimals not in (UNIT_DECIMALS, ANGLE_DECIMALS):
        raise ValueError(f"fixed_fields writes {UNIT_DECIMALS} or {ANGLE_DECIMALS} decimals, not {decimals}")
    x = np.asarray(x, dtype=np.float64).ravel()
    n = len(x)
    finite = np.isfinite(x)
    all_finite = bool(finite.all())
    a = np.abs(x)
    if not all_finite:
        a[~finite] = 0.0
    a *= 10.0 ** decimals
    np.rint(a, out=a)
    if n and a.max() >= 1e10:   # 10 digits in all: 1 + 9 or 3 + 7
        return None
    m = a.astype(np.int64)
    # [sign, units, '.', first decimal] [4 decimals] [4 decimals], or
    # [sign and up to 3 digits] ['.', 3 decimals] [4 decimals]: three 4-byte words from tables
    unit = decimals == UNIT_DECIMALS
    split = 10 ** (decimals - 1) if unit else 10 ** decimals
    head = m // split
    rest = (m - head * split).astype(np.uint32)   # < 10**8: 32-bit divisions are the fast ones
    hi = rest // 10000
    rest -= hi * 10000
    head += (x < 0) * (100 if unit else 1000)
    out = np.empty((n, 3), "<u4")
    np.take(_HEAD if unit else _SINT, head, out=out[:, 0], mode="clip")
    np.take(_DIG4 if unit else _DOT3, hi, out=out[:, 1], mode="clip")
    np.take(_DIG4, rest, out=out[:, 2], mode="clip")
    if not all_finite:
        out[~finite] = _NULL_FIXED
    return out.view(np.uint8)


def compact_fields(x: Any, decimals: int = UNIT_DECIMALS) -> np.ndarray:
    """:func:`fixed_fields` when every value fits, else :func:`float_fields` (exact, 24 bytes)."""
    out = fixed_fields(x, decimals)
    return float_fields(x) if out is None else out


def int_fields(v: Any, width: int | None = None) -> np.ndarray:
    """``(n, width)`` uint8: non-negative integers right-aligned, space-padded (width: the widest)."""
    v = np.asarray(v, dtype=np.int64).ravel()
    if len(v) and int(v.min()) < 0:
        raise ValueError("int_fields encodes non-negative integers only")
    top = int(v.max()) if len(v) else 0
    need = len(str(top))
    width = need if width is None else width
    if need > width:
        raise ValueError(f"{top} does not fit in {width} digits")
    out = np.empty((len(v), width), np.uint8)
    r = v.copy()
    for j in range(width - 1, -1, -1):
        r, d = np.divmod(r, 10)
        out[:, j] = d
        out[:, j] += 48
    for j in range(width - 1):  # leading zeros → spaces
        lead = v < 10 ** (width - 1 - j)
        if not lead.any():
            break
        out[lead, j] = 32
    return out


def string_fields(values: Any) -> np.ndarray:
    """``(n, width)`` uint8: each string as a JSON string, space-padded to the longest."""
    arr = np.asarray(values)
    if arr.dtype.kind == "U" and arr.size and (arr == arr.flat[0]).all():  # one string (the usual status)
        distinct, index = [arr.flat[0]], np.zeros(arr.size, dtype=np.intp)
    elif arr.dtype.kind == "U":  # numpy strings: the distinct ones by np.unique, no Python per value
        distinct, index = np.unique(arr.ravel(), return_inverse=True)
        distinct = distinct.tolist()
    else:
        flat = np.asarray(values, dtype=object).ravel().tolist()
        lut = {v: k for k, v in enumerate(dict.fromkeys(flat))}
        distinct = list(lut)
        index = np.fromiter(map(lut.__getitem__, flat), dtype=np.intp, count=len(flat))
    texts = [json.dumps(str(v)).encode() for v in distinct]
    width = max((len(t) for t in texts), default=2)
    table = np.frombuffer(b"".join(t.ljust(width) for t in texts), np.uint8).reshape(len(texts), width)
    return table[index]


class RowTemplate:
    """Fixed-width rows from literal text and placeholders: ``parts`` are bytes or widths (int)."""

    def __init__(self, parts: list[bytes | int]):
        row = bytearray()
        self.slots: list[tuple[int, int]] = []
        for p in parts:
            if isinstance(p, int):
                self.slots.append((len(row), p))
                row += b" " * p
            else:
                row += p
        self.row = np.frombuffer(bytes(row), np.uint8)
        self.width = len(row)

    def fill(self, out: np.ndarray, values: list[np.ndarray]) -> np.ndarray:
        """Write the rows into ``out`` (``(n, width)`` uint8, e.g. a message block's data view)."""
        if len(values) != len(self.slots):
            raise ValueError(f"{len(values)} values for {len(self.slots)} placeholders")
        out[:] = self.row
        for (off, w), v in zip(self.slots, values):
            if v.strides[-1] == 1 and out.strides[-1] == 1:  # one w-byte item per row: faster than w bytes
                out[:, off:off + w].view(f"V{w}")[:, 0] = v.view(f"V{w}")[:, 0]
            else:
                out[:, off:off + w] = v
        return out


def _stamp_fields(t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    t = np.maximum(np.asarray(t_ns, dtype=np.int64), 0)
    sec, nsec = np.divmod(t, 1_000_000_000)
    return int_fields(sec), int_fields(nsec, 9)


def transforms_series(names: list[str], q: np.ndarray, p: np.ndarray, parents: Mapping[str, str | None],
                      world: str = "world") -> tuple[list[str], np.ndarray, np.ndarray]:
    """:func:`frame_transforms` of many frames: ``q`` (T,S,4) w,x,y,z and ``p`` (T,S,3) of the
    segments ``names`` → ``(parent of each, translation (T,S,3), rotation (T,S,4) w,x,y,z)``.

    The same arithmetic as the per-frame function (elementwise, same order), so the same numbers;
    every segment with a parent in one go.
    """
    col = {n: k for k, n in enumerate(names)}
    inner = [k for k, n in enumerate(names) if parents.get(n) is not None and parents.get(n) in col]
    parent_ids = [world] * len(names)
    d, r = p.copy(), q.copy()
    if inner:
        up = [col[parents[names[k]]] for k in inner]
        pq = tuple(q[:, up, i] for i in range(4))
        pp, ps, qs = p[:, up], p[:, inner], q[:, inner]
        d[:, inner] = np.stack(_qrot_inv(pq, (ps[..., 0] - pp[..., 0], ps[..., 1] - pp[..., 1],
                                              ps[..., 2] - pp[..., 2])), axis=-1)
        r[:, inner] = np.stack(_qmul((pq[0], -pq[1], -pq[2], -pq[3]), tuple(qs[..., i] for i in range(4))), axis=-1)
        for k in inner:
            parent_ids[k] = parents[names[k]]
    return parent_ids, d, r


_PARENT_CACHE: dict[tuple[str, float], dict[str, str | None]] = {}


def body_parents(config: Mapping[str, Any]) -> dict[str, str | None]:
    """Segment → parent of the body model named in a suit's config (``body_model``).

    Uses ``config['segment_parents']`` when given, else ``skeleton.load_preset``; an unknown
    model gives ``{}`` (every segment then hangs from ``world``).
    """
    given = config.get("segment_parents")
    if isinstance(given, str):
        try:
            given = json.loads(given)
        except ValueError:
            given = None
    if isinstance(given, dict):
        return dict(given)
    body = config.get("body")
    if isinstance(body, str):
        try:
            body = json.loads(body)
        except ValueError:
            body = None
    if isinstance(body, dict) and isinstance(body.get("segments"), list):
        try:
            return {str(s["name"]): s.get("parent") for s in body["segments"]}
        except (KeyError, TypeError):
            pass
    name = config.get("body_model")
    if not isinstance(name, str):
        return {}
    key = (name, 0.0)
    if key not in _PARENT_CACHE:
        try:
            import skeleton

            model = skeleton.load_preset(name)
            _PARENT_CACHE[key] = {s.name: s.parent for s in model.segments}
        except Exception:  # noqa: BLE001 — an unknown model only flattens the tree
            _PARENT_CACHE[key] = {}
    return _PARENT_CACHE[key]


# ------------------------------------------------------------------------------------------
# The writer
# ------------------------------------------------------------------------------------------

_IMU_FMT = ('{"timestamp":{"sec":%d,"nsec":%d},"t_us":%d,"seq":%d,"clock_id":%d,"recv_time_ns":%d,'
            '"gyr":{"x":%.9g,"y":%.9g,"z":%.9g},"acc":{"x":%.9g,"y":%.9g,"z":%.9g},')
_MAG_FMT = '"mag":{"x":%.9g,"y":%.9g,"z":%.9g}}'
_POSE_FMT = ('{"timestamp":{"sec":%d,"nsec":%d},"frame_id":"world","pose":{"position":{"x":0.0,"y":0.0,"z":0.0},'
             '"orientation":{"x":%r,"y":%r,"z":%r,"w":%r}}}')


class SessionWriter:
    """Writes one session file.  Not thread-safe; raises OSError when the disk fails.

    ``labels`` and ``config`` changes are remembered and written by :meth:`write_metadata`
    (the recorder calls it at each flush and at close).
    """

    def __init__(self, path: Path, *, suit: str, session_id: str, start_ns: int,
                 labels: Mapping[str, Any] | None = None, config: Mapping[str, Any] | None = None,
                 chunk_size: int = CHUNK_SIZE, versions: Mapping[str, str] | None = None,
                 zstd_level: int = 3, compress_in_thread: bool = False,
                 zstd_params: Mapping[str, int] | None = None):
        self.path = Path(path)
        self.suit = suit
        self.session_id = session_id
        self.start_ns = int(start_ns)
        self.labels: dict[str, str] = {k: v for k, v in (labels or {}).items() if v is not None}
        self.config: dict[str, Any] = dict(config or {})
        self.messages = 0
        self.raw_samples = 0
        self.segments: set[str] = set()
        self.last_ns = self.start_ns
        self._parents: dict[str, str | None] = body_parents(self.config)
        self._joint_conventions: dict[str, str] = {}  # of /joints, when written by write_frame_series
        self._status_last: tuple[list[str], list[str]] | None = None  # write_frame_series' last statuses
        self._file = open(self.path, "xb", buffering=256 * 1024)
        try:
            self._writer = LeanWriter(self._file, chunk_size=chunk_size, zstd_level=zstd_level,
                                      compress_in_thread=compress_in_thread, zstd_params=zstd_params)
            self._writer.start(profile=PROFILE, library=f"bodycap {_version()}")
            self._schemas: dict[str, int] = {}
            self._channels: dict[str, int] = {}
            session_meta = {"suit": suit, "id": session_id, "start_time_ns": str(self.start_ns),
                            "format_version": FORMAT_VERSION, **(versions or default_versions())}
            self._writer.add_metadata(META_SESSION, session_meta)
            self._dirty = {META_LABELS, META_CONFIG}
            self.write_metadata()
        except BaseException:
            if hasattr(self, "_writer"):
                self._writer.close_worker()
            self._file.close()
            raise
        self._closed = False

    # -- channels --------------------------------------------------------------------------
    def _channel(self, topic: str, schema_name: str | None, metadata: dict | None = None) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            if schema_name is None:
                cid = self._writer.register_channel(topic, RAW_ENCODING, 0, metadata or {})
            else:
                sid = self._schemas.get(schema_name)
                if sid is None:
                    schema = _skeleton_frame_schema() if schema_name == "bodycap.SkeletonFrame" else SCHEMAS[schema_name]
                    sid = self._writer.register_schema(schema_name, "jsonschema", dumps(schema))
                    self._schemas[schema_name] = sid
                cid = self._writer.register_channel(topic, "json", sid, metadata or {})
            self._channels[topic] = cid
        return cid

    def _add(self, cid: int, t_ns: int, data: bytes, seq: int = 0, publish_ns: int | None = None) -> None:
        t_ns = max(int(t_ns), 0)
        self._writer.add_message(cid, t_ns, data, t_ns if publish_ns is None else int(publish_ns),
                                 seq & 0xFFFFFFFF)
        self.messages += 1
        if t_ns > self.last_ns:
            self.last_ns = t_ns

    # -- records ---------------------------------------------------------------------------
    def write_raw(self, segment: str, payload: bytes, batch: Any, recv_ns: int) -> None:
        """One wire batch: the exact bytes on ``/raw/<segment>``, each sample on ``/imu/<segment>``.

        Plain Python per sample (no numpy call per batch): batches are small and many.
        """
        topic = "/raw/" + segment
        raw_cid = self._channels.get(topic)
        if raw_cid is None:
            meta = {"suit": self.suit, "segment": segment}
            raw_cid = self._channel(topic, None, {**meta, "format": "docs/wire-format.md"})
            self._channel("/imu/" + segment, "bodycap.ImuSample", meta)
            self.segments.add(segment)
        imu_cid = self._channels["/imu/" + segment]
        recv_ns = int(recv_ns)
        seq0 = int(batch.seq)
        self._add(raw_cid, recv_ns, bytes(payload), seq0)
        t_list = batch.t_us.tolist()
        n = len(t_list)
        if n == 0:
            return
        g, a = batch.gyr.tolist(), batch.acc.tolist()
        m = None if batch.mag is None else batch.mag.tolist()
        seqs = sample_seqs(batch, payload).tolist() if getattr(batch, "dropped", 0) else None
        clock_id = int(batch.clock_id)
        t_last = t_list[-1]
        isfinite = math.isfinite
        add = self._add
        for i in range(n):
            s_ns = recv_ns - (t_last - t_list[i]) * 1000
            if s_ns < 0:
                s_ns = 0
            seq = seq0 + i if seqs is None else seqs[i]
            gi, ai = g[i], a[i]
            mi = None if m is None else m[i]
            mag_ok = mi is not None and isfinite(mi[0] + mi[1] + mi[2])
            if isfinite(gi[0] + gi[1] + gi[2] + ai[0] + ai[1] + ai[2]):
                body = _IMU_FMT % (s_ns // 1_000_000_000, s_ns % 1_000_000_000, t_list[i], seq,
                                   clock_id, recv_ns, gi[0], gi[1], gi[2], ai[0], ai[1], ai[2])
                body += _MAG_FMT % (mi[0], mi[1], mi[2]) if mag_ok else '"mag":null}'
                data = body.encode()
            else:  # never expected (the wire drops non-finite samples); keep it valid JSON
                data = json.dumps({
                    "timestamp": stamp(s_ns), "t_us": t_list[i], "seq": seq, "clock_id": clock_id,
                    "recv_time_ns": recv_ns, "gyr": _xyz(gi), "acc": _xyz(ai),
                    "mag": _xyz(mi) if mag_ok else None}).encode()
            add(imu_cid, s_ns, data, seq, recv_ns)
        self.raw_samples += n

    def write_orientations(self, time_s: float, orientations: Mapping[str, Any]) -> None:
        """``foxglove.PoseInFrame`` per segment (frame ``world``, position 0), full float precision."""
        t_ns = int(round(float(time_s) * 1e9))
        sec, nsec = divmod(max(t_ns, 0), 1_000_000_000)
        bad = []
        for segment, q in orientations.items():
            w, x, y, z = (float(v) for v in (q.tolist() if isinstance(q, np.ndarray) else q))
            if not (math.isfinite(w) and math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
                bad.append(segment)  # never a NaN in a file (the filter contract excludes it anyway)
                continue
            cid = self._channels.get(f"/orientation/{segment}") or self._channel(
                f"/orientation/{segment}", "foxglove.PoseInFrame", {"suit": self.suit, "segment": segment})
            self._add(cid, t_ns, (_POSE_FMT % (sec, nsec, x, y, z, w)).encode())
        if bad:
            raise ValueError(f"non-finite orientation of {', '.join(bad)} not recorded")

    def write_frame(self, frame: Any, json_bytes: bytes | None = None) -> None:
        """A skeleton frame: ``/pose`` (as published), ``/skeleton`` and ``/joints``."""
        if json_bytes is None:
            json_bytes = frame.model_dump_json().encode()
        joints = {name: {"convention": j.convention, "names": list(j.names),
                         "degrees": [float(d) for d in j.degrees]} for name, j in (frame.joints or {}).items()}
        self.write_frame_parts(float(frame.time), int(frame.seq), frame.segments, joints, json_bytes)

    def write_frame_parts(self, time_s: float, seq: int, segments: Mapping[str, Any],
                          joints: Mapping[str, dict], json_bytes: bytes) -> None:
        """The same from parts: ``segments`` name → object with ``orientation``/``position``."""
        t_ns = int(round(float(time_s) * 1e9))
        self._add(self._channel("/pose", "bodycap.SkeletonFrame", {"suit": self.suit}), t_ns,
                  bytes(json_bytes), seq)
        self._add(self._channel("/skeleton", "foxglove.FrameTransforms", {"suit": self.suit}), t_ns,
                  frame_transforms_json(segments, self._parents, t_ns), seq)
        if joints:
            self._add(self._channel("/joints", "bodycap.JointAngles", {"suit": self.suit}), t_ns,
                      dumps({"timestamp": stamp(t_ns), "seq": seq, "joints": joints}), seq)

    # -- many records at once (offline writers) ----------------------------------------------
    def _block(self, cid: int, template: RowTemplate, values: list[np.ndarray], t_ns: np.ndarray,
               seq: np.ndarray | None = None) -> None:
        buf, data = message_block(len(t_ns), template.width)
        template.fill(data, values)
        self._writer.add_block(cid, buf, t_ns, None, seq)
        self.messages += len(t_ns)
        if len(t_ns):
            self.last_ns = max(self.last_ns, int(t_ns.max()))

    def write_orientation_series(self, t_ns: Any, orientations: Mapping[str, Any]) -> None:
        """:meth:`write_orientations` of many instants: ``t_ns`` (T,), segment → (T,4) w,x,y,z.

        Each segment's block goes to its channel in one call (see "Batch encoding"), numbers in
        the offline fixed-point text (:func:`compact_fields`).  A segment with a non-finite value
        is not written and raises ValueError after the others.
        """
        t_ns = np.maximum(np.asarray(t_ns, dtype=np.int64).ravel(), 0)
        T = len(t_ns)
        names = list(orientations)
        if T == 0 or not names:
            return
        Q = np.empty((T, len(names), 4))
        for i, s in enumerate(names):
            Q[:, i] = orientations[s]
        ok = np.isfinite(Q).all(axis=(0, 2))
        F = compact_fields(Q, UNIT_DECIMALS)
        W = F.shape[1]
        F = F.reshape(T, len(names), 4, W)
        sec, nsec = _stamp_fields(t_ns)
        tpl = RowTemplate([b'{"timestamp":{"sec":', sec.shape[1], b',"nsec":', 9,
                           b'},"frame_id":"world","pose":{"position":{"x":0.0,"y":0.0,"z":0.0},'
                           b'"orientation":{"x":', W, b',"y":', W, b',"z":', W, b',"w":', W, b'}}}'])
        for i, segment in enumerate(names):
            if not ok[i]:
                continue
            topic = "/orientation/" + segment
            cid = self._channels.get(topic) or self._channel(
                topic, "foxglove.PoseInFrame", {"suit": self.suit, "segment": segment})
            self._block(cid, tpl, [sec, nsec, F[:, i, 1], F[:, i, 2], F[:, i, 3], F[:, i, 0]], t_ns)
        if not ok.all():
            bad = [s for i, s in enumerate(names) if not ok[i]]
            raise ValueError(f"non-finite orientation of {', '.join(bad)} not recorded")

    def write_frame_series(self, time_s: Any, seq: Any, segments: Mapping[str, tuple[Any, Any, Any]],
                           joints: list[tuple[str, str, list[str], Any]]) -> None:
        """Skeleton frames of many instants in the offline layout: ``/skeleton`` and ``/joints``
        blocks, ``/status`` when a segment's status changes.

        ``time_s`` (T,) server time; ``seq`` (T,) frame numbers; ``segments``: name →
        ``(orientation (T,4) w,x,y,z, position (T,3), status (T,) str)``; ``joints``:
        ``[(name, convention, angle names, degrees (T,k))]``.  What :meth:`write_frame` writes
        of the same frames, laid out for files written offline (docs/sessions.md, "Files written
        offline"): no ``/pose`` (its segments are those of ``/skeleton``, its angles those of
        ``/joints``; ``sessions.load_session`` rebuilds the frames); ``/status``
        (``bodycap.SegmentStatus``) holds every segment's status from a frame on, written at the
        first frame and whenever one changes; numbers are fixed-point text
        (:func:`compact_fields`, non-finite ``null``); a ``/joints`` joint holds ``names`` and
        ``degrees``, its convention being in the channel's metadata ``conventions`` (JSON, joint
        → convention), written in the message only for a joint whose convention differs.
        """
        time_s = np.asarray(time_s, dtype=np.float64).ravel()
        T = len(time_s)
        if T == 0:
            return
        t_ns = np.maximum(np.rint(time_s * 1e9).astype(np.int64), 0)
        seq = np.asarray(seq, dtype=np.int64).ravel()
        names = list(segments)
        q = np.stack([np.asarray(segments[s][0], dtype=np.float64).reshape(T, 4) for s in names], axis=1)
        p = np.stack([np.asarray(segments[s][1], dtype=np.float64).reshape(T, 3) for s in names], axis=1)
        tf_parents, d, r = transforms_series(names, q, p, self._parents)
        # one fixed-point group for the transforms (metres, quaternion components), one for degrees
        U = compact_fields(np.concatenate([d, r[..., 1:], r[..., :1]], axis=2), UNIT_DECIMALS)
        W = U.shape[1]
        U = U.reshape(T, len(names) * 7, W)
        tf_cols = [[U[:, 7 * k + i] for i in range(7)] for k in range(len(names))]
        degs = [np.asarray(deg, dtype=np.float64).reshape(T, -1) for _, _, _, deg in joints]
        deg_cols: list[list[np.ndarray]] = [[] for _ in degs]
        WA = FIXED_WIDTH
        if degs and sum(deg.shape[1] for deg in degs):
            A = np.concatenate(degs, axis=1)
            AF = compact_fields(A, ANGLE_DECIMALS)
            WA = AF.shape[1]
            AF = AF.reshape(T, A.shape[1], WA)
            start = 0
            for i, joint_deg in enumerate(degs):
                deg_cols[i] = [AF[:, start + c] for c in range(joint_deg.shape[1])]
                start += joint_deg.shape[1]
        sec, nsec = _stamp_fields(t_ns)
        seq_f = int_fields(seq)

        # /status: the frames where a segment's status changes (and the first one)
        status = np.stack([np.asarray(segments[s][2]).astype(str) for s in names], axis=1)
        changed = np.ones(T, dtype=bool)
        changed[1:] = (status[1:] != status[:-1]).any(axis=1)
        if self._status_last is not None and self._status_last[0] == names:
            changed[0] = self._status_last[1] != status[0].tolist()
        cid = self._channel("/status", "bodycap.SegmentStatus", {"suit": self.suit})
        for k in np.flatnonzero(changed).tolist():
            self._add(cid, int(t_ns[k]), dumps({"timestamp": stamp(int(t_ns[k])), "seq": int(seq[k]),
                                                "segments": dict(zip(names, status[k].tolist()))}), int(seq[k]))
        self._status_last = (names, status[-1].tolist())

        # /skeleton
        parts = [b'{"transforms":[']
        values = []
        for k, (parent, child, tc) in enumerate(zip(tf_parents, names, tf_cols)):
            parts += [(b"," if k else b"") + b'{"timestamp":{"sec":', sec.shape[1], b',"nsec":', 9,
                      b'},"parent_frame_id":' + json.dumps(parent).encode() + b',"child_frame_id":'
                      + json.dumps(child).encode() + b',"translation":{"x":', W, b',"y":', W, b',"z":', W,
                      b'},"rotation":{"x":', W, b',"y":', W, b',"z":', W, b',"w":', W, b"}}"]
            values += [sec, nsec] + tc
        parts.append(b"]}")
        cid = self._channel("/skeleton", "foxglove.FrameTransforms", {"suit": self.suit})
        self._block(cid, RowTemplate(parts), values, t_ns, seq)

        # /joints: names and degrees; conventions once, in the channel metadata
        if not joints:
            return
        cid = self._channels.get("/joints")
        if cid is None:
            self._joint_conventions = {name: str(convention) for name, convention, _, _ in joints}
            cid = self._channel("/joints", "bodycap.JointAngles",
                                {"suit": self.suit, "conventions": json.dumps(self._joint_conventions)})
        parts = [b'{"timestamp":{"sec":', sec.shape[1], b',"nsec":', 9, b'},"seq":', seq_f.shape[1], b',"joints":{']
        values = [sec, nsec, seq_f]
        for k, ((name, convention, angle_names, _), dc) in enumerate(zip(joints, deg_cols)):
            own = b"" if self._joint_conventions.get(name) == convention else \
                b'"convention":' + json.dumps(convention).encode() + b","
            head = (b"," if k else b"") + json.dumps(name).encode() + b":{" + own + b'"names":' \
                + json.dumps(list(angle_names), separators=(",", ":")).encode() + b',"degrees":['
            for i, col in enumerate(dc):
                parts += [head if i == 0 else b",", WA]
                values.append(col)
            parts.append(head + b"]}" if not dc else b"]}")
        parts.append(b"}}")
        self._block(cid, RowTemplate(parts), values, t_ns, seq)

    def copy_messages(self, messages) -> None:
        """Copy ``(topic, mcap Message)`` of ``/raw/*`` and ``/imu/*`` channels verbatim (in one
        ``LeanWriter.add_messages`` call: log time, publish time, sequence and data as given)."""
        messages = list(messages)
        if not messages:
            return
        topics, msgs = zip(*messages)
        cids = {t: self._copy_channel(t) for t in dict.fromkeys(topics)}
        names = ("log_time", "publish_time", "sequence", "data")
        fields = dict(zip(names, zip(*msgs))) if getattr(msgs[0], "_fields", None) == names else \
            {name: [getattr(m, name) for m in msgs] for name in names}  # sessions.Msg, else e.g. mcap Message
        log = np.maximum(np.array(fields["log_time"], dtype=np.int64), 0)
        self._writer.add_messages(np.fromiter(map(cids.__getitem__, topics), dtype=np.int64, count=len(topics)),
                                  log, np.array(fields["publish_time"], dtype=np.uint64),
                                  np.array(fields["sequence"], dtype=np.int64), list(fields["data"]))
        self.messages += len(msgs)
        self.raw_samples += sum(1 for t in topics if t[1] == "i")
        self.last_ns = max(self.last_ns, int(log.max()))

    def _copy_channel(self, topic: str) -> int:
        parts = topic.split("/", 2)
        if len(parts) < 3 or parts[1] not in ("raw", "imu") or not parts[2]:
            raise ValueError(f"copy_messages copies raw channels only, not {topic}")
        segment = parts[2]
        meta = {"suit": self.suit, "segment": segment}
        if parts[1] == "raw":
            self.segments.add(segment)
            return self._channel(topic, None, {**meta, "format": "docs/wire-format.md"})
        return self._channel(topic, "bodycap.ImuSample", meta)

    def write_event(self, kind: str, data: Mapping[str, Any], t_ns: int | None = None) -> None:
        t_ns = time.time_ns() if t_ns is None else int(t_ns)
        cid = self._channel("/events", "bodycap.Event", {"suit": self.suit})
        self._add(cid, t_ns, dumps({"timestamp": stamp(t_ns), "kind": kind, "data": dict(data)}))

    # -- metadata --------------------------------------------------------------------------
    def update_labels(self, labels: Mapping[str, Any]) -> None:
        for k, v in labels.items():
            if k in LABEL_KEYS and v is not None:
                self.labels[k] = str(v)
        self._dirty.add(META_LABELS)

    def update_config(self, config: Mapping[str, Any]) -> None:
        self.config.update(config)
        if "body_model" in config or "segment_parents" in config or "body" in config:
            self._parents = body_parents(self.config)
        self._dirty.add(META_CONFIG)

    def write_metadata(self) -> None:
        """Write the labels/config records that changed since last written (last one wins)."""
        if META_LABELS in self._dirty:
            self._writer.add_metadata(META_LABELS, meta_strings(self.labels))
        if META_CONFIG in self._dirty:
            self._writer.add_metadata(META_CONFIG, meta_strings(self.config))
        self._dirty.clear()

    # -- durability ------------------------------------------------------------------------
    def flush(self) -> None:
        """Close the open chunk and hand everything to the OS (survives SIGKILL, not power loss)."""
        self.write_metadata()
        self._writer.flush()

    def close(self) -> None:
        """Finish the file (summary, indexes).  Raises OSError; the file is closed in any case."""
        if self._closed:
            return
        self._closed = True
        try:
            self.write_metadata()
            self._writer.finish()
        finally:
            self._writer.close_worker()
            self._file.close()

    def abort(self) -> None:
        """Close the file without a summary after an I/O error (what was flushed stays readable)."""
        if self._closed:
            return
        self._closed = True
        self._writer.close_worker()
        try:
            self._file.close()
        except OSError:
            pass

    def size_bytes(self) -> int:
        try:
            return self.path.stat().st_size
        except OSError:
            return 0


def sample_seqs(batch: Any, payload: bytes | None = None) -> np.ndarray:
    """Sequence number of each sample kept in ``batch`` (``seq`` + its index on the wire).

    When the decoder removed non-finite samples (``batch.dropped``), the indices of the kept
    ones are found again from the payload.
    """
    n = len(batch.t_us)
    seq0 = int(batch.seq)
    if not getattr(batch, "dropped", 0) or payload is None:
        return seq0 + np.arange(n, dtype=np.int64)
    from server.protocol import wire

    dtype = wire.DTYPE_MAG if batch.mag is not None else wire.DTYPE_NO_MAG
    samples = np.frombuffer(payload, dtype=dtype, count=int(batch.count), offset=wire.HEADER_SIZE)
    good = np.isfinite(samples["gyr"].astype(float)).all(axis=1) & np.isfinite(samples["acc"].astype(float)).all(axis=1)
    return seq0 + np.flatnonzero(good).astype(np.int64)


def _xyz(v) -> dict:
    return {"x": _finite(v[0]), "y": _finite(v[1]), "z": _finite(v[2])}


def _finite(x: float):
    return x if math.isfinite(x) else None


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("bodycap")
    except Exception:  # noqa: BLE001 — not installed (running from a checkout)
        return "0+unknown"


def default_versions() -> dict[str, str]:
    import platform

    out = {"bodycap": _version(), "python": platform.python_version()}
    try:
        from importlib.metadata import version

        out["mcap"] = version("mcap")
        out["eclipse-zenoh"] = version("eclipse-zenoh")
    except Exception:  # noqa: BLE001
        pass
    return out
