"""The layout of a bodycap session file (MCAP): channels, schemas, metadata, transforms.

One MCAP file per suit session, ``<suit>_<UTC start YYYYmmddTHHMMSSZ>[-n].mcap``
(``server.session.ids``), zstd chunks.  Channels (all JSON unless said otherwise; see
docs/sessions.md):

- ``/raw/<segment>``: the wire payloads exactly as received (no schema).  Format 3: raw packs
  (encoding ``bodycap-wire-pack``, ``server.session.rawpack``), the payloads of one segment
  received within ``rawpack.WINDOW_NS`` in one message, each with its receive time; format 2
  and before (and ``SessionWriter(raw_window_ns=0)``): encoding ``bodycap-wire``, one message
  per batch, ``log_time`` = server receive time, ``sequence`` = the batch's first sample
  sequence number (mod 2**32).  ``server.session.reader.iter_messages`` yields one payload per
  message from either; replay republishes them bit for bit.
- ``/imu/<segment>`` (``bodycap.ImuSample``): one message per sample (node timestamp, sequence,
  server receive time, values, so Foxglove's Plot panel reads fields) — in files written before
  the live recording dropped it (``RECORD_IMU``; ``/raw`` holds the same samples exactly) and
  with ``SessionWriter(imu=True)``.
- ``/orientation/<segment>`` (``foxglove.PoseInFrame``): fused orientations, frame ``world``; the
  live recording keeps one per segment every ``ORIENTATION_EVERY_SAMPLES`` samples (10 Hz).
- ``/skeleton`` (``foxglove.FrameTransforms``): world→root→… transforms of every frame
  (:func:`frame_transforms`, :func:`transforms_series`).
- ``/joints`` (``bodycap.JointAngles``), ``/status`` (``bodycap.SegmentStatus``, on changes),
  ``/events`` (``bodycap.Event``).
- The live recording (the uniform frame series of ``server.live.ticker``) and files written
  offline (reprocess) have no ``/pose``: ``/skeleton``, ``/joints`` and ``/status`` hold the
  frames, written by the block writer (``SessionWriter.write_frame_series``) as fixed-point
  numbers (``server.session.numbers``; ``RECORDED_DECIMALS`` live, 9 and 7 decimals offline),
  joint conventions in the ``/joints`` channel metadata (docs/sessions.md).  ``/pose``
  (``bodycap.SkeletonFrame``, the frame JSON as published) is in files recorded before, and in
  files of frames written as documents (``SessionWriter.write_frame`` of a ``SkeletonFrame``).
- Metadata ``bodycap.session``, ``bodycap.labels``, ``bodycap.config``: written at the start and
  written again whenever they change (coalesced to one record per flush); the LAST record of a
  name is the valid one.  Values are strings; non-strings are stored as JSON
  (:func:`meta_strings`, read back by :func:`decode_meta`).

The writer is ``server.session.writer.SessionWriter``, the readers are in
``server.session.reader`` and ``server.session.load``.  This module must never touch zenoh, the
API or the filters.
"""

from __future__ import annotations

import json
import math
from typing import Any, Mapping

import numpy as np

from estimators import quaternion as quat

FORMAT_VERSION = "3"  # 3: /raw in packs; 2: the uniform frame series, no /pose or /imu in live recordings; 1: with them
PROFILE = "bodycap"
CHUNK_SIZE = 64 * 1024  # small chunks: a crash loses at most the open one (and what came since the last flush)

META_SESSION = "bodycap.session"
META_LABELS = "bodycap.labels"
META_CONFIG = "bodycap.config"
LABEL_KEYS = ("subject", "trial", "notes")

RAW_ENCODING = "bodycap-wire"
# decimals of the live recording's frame channels: quaternion components and metres, degrees
# (the precision of the published frames: 1e-6 ≈ 1e-4°; docs/sessions.md, "File layout")
RECORDED_DECIMALS = (6, 3)
# the live recording's /orientation/<segment>: a batch's filter output when at least this many
# samples of its segment came since the last one written (10 at 100 Hz: 10 Hz; every batch of
# 10 samples or more; the frame channels hold every frame, reprocess rebuilds every output)
ORIENTATION_EVERY_SAMPLES = 10
# zstd level of the live recording's chunks (9: ~10 % smaller than 3 for a few ms of writer CPU
# per second; docs/benchmarks.md, "Recorder"); offline writers keep the writer's default
RECORD_ZSTD_LEVEL = 9
# the live recording writes no /imu/<segment> (per-sample JSON of what /raw holds exactly)
RECORD_IMU = False
EVENT_KINDS = ("calibration", "node_join", "node_leave", "session_start", "session_stop", "note", "filter_health",
               "marker", "magcal")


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


SCHEMAS: dict[str, dict] = {
    "bodycap.ImuSample": IMU_SCHEMA,
    "foxglove.PoseInFrame": POSE_IN_FRAME_SCHEMA,
    "foxglove.FrameTransforms": FRAME_TRANSFORMS_SCHEMA,
    "bodycap.JointAngles": JOINTS_SCHEMA,
    "bodycap.SegmentStatus": SEGMENT_STATUS_SCHEMA,
    "bodycap.Event": EVENT_SCHEMA,
}


def stamp(t_ns: int) -> dict:
    """``{"sec", "nsec"}`` of a time in ns (negative times clamp to 0)."""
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


def json_or_text(text: str) -> Any:
    """``text`` parsed as JSON when it is JSON (numbers, true/false, objects…), else ``text`` itself."""
    try:
        return json.loads(text)
    except ValueError:
        return text


def decode_meta(strings: Mapping[str, str]) -> dict[str, Any]:
    """Inverse of :func:`meta_strings`: JSON values back to objects where they parse."""
    return {k: json_or_text(v) for k, v in strings.items()}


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

def transforms_series(names: list[str], q: np.ndarray, p: np.ndarray, parents: Mapping[str, str | None],
                      world: str = "world") -> tuple[list[str], np.ndarray, np.ndarray]:
    """The transforms of many frames: ``q`` (…,S,4) w,x,y,z and ``p`` (…,S,3) (earth frame) of
    the segments ``names`` → ``(parent of each, translation (…,S,3), rotation (…,S,4) w,x,y,z)``.

    A root segment, or one whose parent is not among ``names``, hangs from ``world`` (its
    transform is its pose); a child's transform is expressed in its parent's frame
    (``q_parent* ⊗ q``, ``q_parent* (p − p_parent) q_parent``), so the 3D panel draws the tree.
    """
    col = {n: k for k, n in enumerate(names)}
    inner = [k for k, n in enumerate(names) if parents.get(n) is not None and parents.get(n) in col]
    parent_ids = [world] * len(names)
    d, r = p.copy(), q.copy()
    if inner:
        up = [col[parents[names[k]]] for k in inner]
        inv = quat.conjugate(q[..., up, :])
        d[..., inner, :] = quat.rotate(inv, p[..., inner, :] - p[..., up, :])
        r[..., inner, :] = quat.multiply(inv, q[..., inner, :])
        for k in inner:
            parent_ids[k] = parents[names[k]]
    return parent_ids, d, r


def _frame_arrays(segments: Mapping[str, Any], parents: Mapping[str, str | None], world: str):
    names = list(segments)
    q = np.array([segments[n].orientation for n in names], dtype=np.float64).reshape(len(names), 4)
    p = np.array([segments[n].position for n in names], dtype=np.float64).reshape(len(names), 3)
    parent_ids, d, r = transforms_series(names, q, p, parents, world)
    return names, parent_ids, d.tolist(), r.tolist()


def frame_transforms(segments: Mapping[str, Any], parents: Mapping[str, str | None], t_ns: int,
                     world: str = "world") -> dict:
    """FrameTransforms for one frame (:func:`transforms_series` of one instant).

    ``segments`` maps name → object with ``orientation`` [w,x,y,z] and ``position`` [x,y,z]
    (earth frame).
    """
    ts = stamp(t_ns)
    transforms = []
    for name, parent_id, dk, rk in zip(*_frame_arrays(segments, parents, world)):
        transforms.append({
            "timestamp": ts, "parent_frame_id": parent_id, "child_frame_id": name,
            "translation": {"x": dk[0], "y": dk[1], "z": dk[2]},
            "rotation": {"x": rk[1], "y": rk[2], "z": rk[3], "w": rk[0]},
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
    sec, nsec = divmod(max(int(t_ns), 0), 1_000_000_000)
    parts = []
    dumps_ = json.dumps
    for name, parent_id, dk, rk in zip(*_frame_arrays(segments, parents, world)):
        parts.append(_TF_FMT % (sec, nsec, dumps_(parent_id), dumps_(name), num(dk[0]), num(dk[1]), num(dk[2]),
                                num(rk[1]), num(rk[2]), num(rk[3]), num(rk[0])))
    return ('{"transforms":[' + ",".join(parts) + "]}").encode()
