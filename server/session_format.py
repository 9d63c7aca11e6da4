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
- Metadata ``bodycap.session``, ``bodycap.labels``, ``bodycap.config``: written at the start and
  written again whenever they change (coalesced to one record per flush); the LAST record of a
  name is the valid one.

:class:`SessionWriter` is single-threaded and raises ``OSError`` on I/O failure; the recorder's
thread (``server.recorder``) and offline reprocessing use it.  This module must never touch
zenoh, the API or the filters.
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

from server.mcap_writer import LeanWriter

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
                 chunk_size: int = CHUNK_SIZE, versions: Mapping[str, str] | None = None):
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
        self._file = open(self.path, "xb", buffering=256 * 1024)
        try:
            self._writer = LeanWriter(self._file, chunk_size=chunk_size)
            self._writer.start(profile=PROFILE, library=f"bodycap {_version()}")
            self._schemas: dict[str, int] = {}
            self._channels: dict[str, int] = {}
            session_meta = {"suit": suit, "id": session_id, "start_time_ns": str(self.start_ns),
                            "format_version": FORMAT_VERSION, **(versions or default_versions())}
            self._writer.add_metadata(META_SESSION, session_meta)
            self._dirty = {META_LABELS, META_CONFIG}
            self.write_metadata()
        except BaseException:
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

    def copy_messages(self, messages) -> None:
        """Copy ``(topic, mcap Message)`` of ``/raw/*`` and ``/imu/*`` channels verbatim."""
        for topic, msg in messages:
            segment = topic.split("/", 2)[2]
            meta = {"suit": self.suit, "segment": segment}
            if topic.startswith("/raw/"):
                cid = self._channel(topic, None, {**meta, "format": "docs/wire-format.md"})
                self.segments.add(segment)
            elif topic.startswith("/imu/"):
                cid = self._channel(topic, "bodycap.ImuSample", meta)
                self.raw_samples += 1
            else:
                raise ValueError(f"copy_messages copies raw channels only, not {topic}")
            self._add(cid, msg.log_time, msg.data, msg.sequence, msg.publish_time)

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
            self._file.close()

    def abort(self) -> None:
        """Close the file without a summary after an I/O error (what was flushed stays readable)."""
        if self._closed:
            return
        self._closed = True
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
    from server import wire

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
