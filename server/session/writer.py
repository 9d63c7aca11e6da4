"""The synchronous writer of a session file (the layout: ``server.session.layout``).

:class:`SessionWriter` is single-threaded and raises ``OSError`` on I/O failure; the recorder's
thread (``server.session.recorder``) writes raw batches into raw packs (``server.session.rawpack``:
a segment's payloads of a short window in one message, written when the window is over and at
each flush), orientations message by message and the live recording's frames (``GridFrame``
arrays) a block at a time, offline reprocessing writes
blocks of frames at once (:meth:`SessionWriter.write_orientation_series` /
:meth:`SessionWriter.write_frame_series`: fixed-width JSON rows built with numpy,
``server.session.numbers``).  The block writers give the per-frame documents with fixed-point
numbers, no ``/pose`` (``/status`` for the statuses), conventions in the ``/joints`` channel
metadata (docs/sessions.md, "File layout"); ``server.session.load.load_session`` reads them and
the ``/pose`` documents of older files alike.  The live and the offline writers share one class
because they share the file: its channels, schemas, metadata and counters.  This module must
never touch zenoh, the API or the filters.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from server.session.body import body_parents
from server.session.layout import (
    CHUNK_SIZE, FORMAT_VERSION, LABEL_KEYS, META_CONFIG, META_LABELS, META_SESSION,
    ORIENTATION_EVERY_SAMPLES, PROFILE, RAW_ENCODING, RECORD_IMU, RECORDED_DECIMALS, SCHEMAS, dumps, frame_transforms_json, meta_strings, stamp,
    transforms_series,
)
from server.session import rawpack
from server.session.mcap_writer import LeanWriter, message_block
from server.session.numbers import (
    ANGLE_DECIMALS, FIXED_WIDTH, UNIT_DECIMALS, RowTemplate, compact_fields, int_fields, stamp_fields,
)


def _skeleton_frame_schema() -> dict:
    from server.schemas import SkeletonFrame

    return {"title": "bodycap.SkeletonFrame", **SkeletonFrame.model_json_schema()}


_IMU_FMT = ('{"timestamp":{"sec":%d,"nsec":%d},"t_us":%d,"seq":%d,"clock_id":%d,"recv_time_ns":%d,'
            '"gyr":{"x":%.9g,"y":%.9g,"z":%.9g},"acc":{"x":%.9g,"y":%.9g,"z":%.9g},')
_MAG_FMT = '"mag":{"x":%.9g,"y":%.9g,"z":%.9g}}'
_POSE_FMT = ('{"timestamp":{"sec":%d,"nsec":%d},"frame_id":"world","pose":{"position":{"x":0.0,"y":0.0,"z":0.0},'
             '"orientation":{"x":%.9f,"y":%.9f,"z":%.9f,"w":%.9f}}}')
GRID_FRAMES_PER_BLOCK = 100  # frames of arrays written together (at the latest at each flush)


class SessionWriter:
    """Writes one session file.  Not thread-safe; raises OSError when the disk fails.

    ``labels`` and ``config`` changes are remembered and written by :meth:`write_metadata`
    (the recorder calls it at each flush and at close).
    """

    def __init__(self, path: Path, *, suit: str, session_id: str, start_ns: int,
                 labels: Mapping[str, Any] | None = None, config: Mapping[str, Any] | None = None,
                 chunk_size: int = CHUNK_SIZE, versions: Mapping[str, str] | None = None,
                 zstd_level: int = 3, compress_in_thread: bool = False,
                 zstd_params: Mapping[str, int] | None = None, imu: bool = RECORD_IMU,
                 orientation_every: int = ORIENTATION_EVERY_SAMPLES, raw_window_ns: int = rawpack.WINDOW_NS):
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
        self._grid: list = []  # frames of arrays not written yet (write_frame)
        self.imu = bool(imu)  # write_raw also writes /imu/<segment>, one JSON message per sample
        self.orientation_every = int(orientation_every)
        self._since_orientation: dict[str, int] = {}  # segment → samples since its last /orientation
        # /raw: packs of the payloads of ``raw_window_ns`` (server.session.rawpack); 0: one message
        # per payload (the layout of format 2 and before)
        self._packer = rawpack.Packer(raw_window_ns) if raw_window_ns else None
        self._raw_encoding = rawpack.ENCODING if self._packer is not None else RAW_ENCODING
        self._file = open(self.path, "xb", buffering=256 * 1024)
        try:
            self._writer = LeanWriter(self._file, chunk_size=chunk_size, zstd_level=zstd_level,
                                      compress_in_thread=compress_in_thread, zstd_params=zstd_params)
            self._writer.start(profile=PROFILE, library=f"bodycap {writer_version()}")
            self._schemas: dict[str, int] = {}
            self._channels: dict[str, int] = {}
            session_meta = {"suit": suit, "id": session_id, "start_time_ns": str(self.start_ns),
                            "format_version": FORMAT_VERSION if self._packer is not None else "2", **(versions or default_versions())}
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
                cid = self._writer.register_channel(topic, self._raw_encoding, 0, metadata or {})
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
        """One wire batch: the exact bytes on ``/raw/<segment>`` (in the segment's open pack,
        written when its window is over and at the latest at :meth:`flush`; or a message of its
        own with ``raw_window_ns`` 0) and, with ``imu``, each sample on ``/imu/<segment>``.

        Plain Python per sample (no numpy call per batch): batches are small and many.
        """
        topic = "/raw/" + segment
        raw_cid = self._channels.get(topic)
        if raw_cid is None:
            meta = {"suit": self.suit, "segment": segment}
            raw_cid = self._channel(topic, None, {**meta, "format": "docs/wire-format.md"})
            if self.imu:
                self._channel("/imu/" + segment, "bodycap.ImuSample", meta)
            self.segments.add(segment)
        recv_ns = int(recv_ns)
        seq0 = int(batch.seq)
        if self._packer is None:
            self._add(raw_cid, recv_ns, bytes(payload), seq0)
        else:
            for times, payloads in self._packer.add(segment, recv_ns, bytes(payload)):
                self._write_pack(raw_cid, times, payloads)
        t_list = batch.t_us.tolist()
        n = len(t_list)
        self.raw_samples += n
        self._since_orientation[segment] = self._since_orientation.get(segment, 0) + n
        if n == 0 or not self.imu:
            return
        imu_cid = self._channels["/imu/" + segment]
        g, a = batch.gyr.tolist(), batch.acc.tolist()
        m = None if batch.mag is None else batch.mag.tolist()
        wraps = seq0 + n > 1 << 64
        seqs = sample_seqs(batch, payload).view(np.uint64).tolist() if getattr(batch, "dropped", 0) or wraps else None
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

    def _write_pack(self, cid: int, times: list[int], payloads: list[bytes]) -> None:
        log_time, first, data = rawpack.pack(times, payloads)
        self._add(cid, log_time, data, rawpack.payload_sequence(payloads[0]), first)

    def _write_packs(self) -> None:
        """Every open raw pack (at a flush and at close)."""
        if self._packer is not None and len(self._packer):
            for segment, times, payloads in self._packer.drain():
                self._write_pack(self._channels["/raw/" + segment], times, payloads)

    def write_orientations(self, time_s: float, orientations: Mapping[str, Any]) -> None:
        """``foxglove.PoseInFrame`` per segment (frame ``world``, position 0), components with 9
        decimals (error ≤ 5e-10): a segment's first, then one whenever ``orientation_every``
        samples of it came (:meth:`write_raw`) since the last written; the others are dropped
        (every output is reproduced from ``/raw`` by ``bodycap reprocess``; the frame channels
        hold every frame).  ``orientation_every`` 0: every one."""
        t_ns = int(round(float(time_s) * 1e9))
        sec, nsec = divmod(max(t_ns, 0), 1_000_000_000)
        bad = []
        since, every = self._since_orientation, self.orientation_every
        for segment, q in orientations.items():
            w, x, y, z = (float(v) for v in (q.tolist() if isinstance(q, np.ndarray) else q))
            if not (math.isfinite(w) and math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
                bad.append(segment)  # never a NaN in a file (the filter contract excludes it anyway)
                continue
            cid = self._channels.get(f"/orientation/{segment}")
            if cid is not None and since.get(segment, 0) < every:
                continue
            since[segment] = 0
            cid = cid or self._channel(f"/orientation/{segment}", "foxglove.PoseInFrame",
                                       {"suit": self.suit, "segment": segment})
            self._add(cid, t_ns, (_POSE_FMT % (sec, nsec, x, y, z, w)).encode())
        if bad:
            raise ValueError(f"non-finite orientation of {', '.join(bad)} not recorded")

    def write_frame(self, frame: Any, json_bytes: bytes | None = None) -> None:
        """A skeleton frame.

        A frame of arrays (the live recording's frames, ``server.live.frames.GridFrame``: it has
        ``time_ns``) is kept and written with the next ``GRID_FRAMES_PER_BLOCK`` of them, at the
        latest at :meth:`flush`, by the block writer (:meth:`write_frame_series`: ``/skeleton``,
        ``/joints``, ``/status`` on changes, fixed-point numbers, no ``/pose``).  A frame
        document (``server.schemas.SkeletonFrame``) is written at once as ``/pose`` (the JSON as
        published), ``/skeleton`` and ``/joints`` (shortest exact numbers).
        """
        if hasattr(frame, "time_ns"):
            self._grid.append(frame)
            if len(self._grid) >= GRID_FRAMES_PER_BLOCK:
                self._write_grid()
            return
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

    def _write_grid(self) -> None:
        """The kept frames of arrays, as blocks of frames with the same segments and joints."""
        frames, self._grid = self._grid, []
        start = 0
        while start < len(frames):
            first = frames[start]
            end = start + 1
            while end < len(frames) and frames[end].names == first.names and frames[end].joints == first.joints:
                end += 1
            run = frames[start:end]
            start = end
            t_ns = np.fromiter((f.time_ns for f in run), dtype=np.int64, count=len(run))
            seq = np.fromiter((f.seq for f in run), dtype=np.int64, count=len(run))
            q = np.stack([f.orientation for f in run])
            p = np.stack([f.position for f in run])
            status = np.array([f.status for f in run], dtype=str).reshape(len(run), len(first.names))
            segments = {name: (q[:, i], p[:, i], status[:, i]) for i, name in enumerate(first.names)}
            degrees = np.stack([np.asarray(f.degrees, dtype=np.float64) for f in run]).reshape(len(run), -1)
            joints, col = [], 0
            for name, convention, angle_names in first.joints:
                joints.append((name, convention, list(angle_names), degrees[:, col:col + len(angle_names)]))
                col += len(angle_names)
            self.write_frame_series(None, seq, segments, joints, t_ns=t_ns, decimals=RECORDED_DECIMALS)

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
        sec, nsec = stamp_fields(t_ns)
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
                           joints: list[tuple[str, str, list[str], Any]], *, t_ns: Any = None,
                           decimals: tuple[int, int] = (UNIT_DECIMALS, ANGLE_DECIMALS)) -> None:
        """Skeleton frames of many instants in the offline layout: ``/skeleton`` and ``/joints``
        blocks, ``/status`` when a segment's status changes.

        ``time_s`` (T,) server time (or ``t_ns`` (T,) in integer ns, exact; then ``time_s`` is
        not used); ``seq`` (T,) frame numbers; ``segments``: name →
        ``(orientation (T,4) w,x,y,z, position (T,3), status (T,) str)``; ``joints``:
        ``[(name, convention, angle names, degrees (T,k))]``; ``decimals``: of the unit values
        (quaternion components, metres; |x| < 10) and of the angles (degrees; |x| < 1000), the
        offline layout's 9 and 7 by default.  What :meth:`write_frame` writes
        of the same frames, laid out for files written offline (docs/sessions.md, "Files written
        offline"): no ``/pose`` (its segments are those of ``/skeleton``, its angles those of
        ``/joints``; ``server.session.load.load_session`` rebuilds the frames); ``/status``
        (``bodycap.SegmentStatus``) holds every segment's status from a frame on, written at the
        first frame and whenever one changes; numbers are fixed-point text
        (:func:`compact_fields`, non-finite ``null``); a ``/joints`` joint holds ``names`` and
        ``degrees``, its convention being in the channel's metadata ``conventions`` (JSON, joint
        → convention), written in the message only for a joint whose convention differs.
        """
        if t_ns is None:
            t_ns = np.rint(np.asarray(time_s, dtype=np.float64).ravel() * 1e9).astype(np.int64)
        t_ns = np.maximum(np.asarray(t_ns, dtype=np.int64).ravel(), 0)
        T = len(t_ns)
        if T == 0:
            return
        seq = np.asarray(seq, dtype=np.int64).ravel()
        names = list(segments)
        q = np.stack([np.asarray(segments[s][0], dtype=np.float64).reshape(T, 4) for s in names], axis=1)
        p = np.stack([np.asarray(segments[s][1], dtype=np.float64).reshape(T, 3) for s in names], axis=1)
        tf_parents, d, r = transforms_series(names, q, p, self._parents)
        # one fixed-point group for the transforms (metres, quaternion components), one for degrees
        unit_decimals, angle_decimals = decimals
        U = compact_fields(np.concatenate([d, r[..., 1:], r[..., :1]], axis=2), unit_decimals, 1)
        W = U.shape[1]
        U = U.reshape(T, len(names) * 7, W)
        tf_cols = [[U[:, 7 * k + i] for i in range(7)] for k in range(len(names))]
        degs = [np.asarray(deg, dtype=np.float64).reshape(T, -1) for _, _, _, deg in joints]
        deg_cols: list[list[np.ndarray]] = [[] for _ in degs]
        WA = FIXED_WIDTH
        if degs and sum(deg.shape[1] for deg in degs):
            A = np.concatenate(degs, axis=1)
            AF = compact_fields(A, angle_decimals, 3)
            WA = AF.shape[1]
            AF = AF.reshape(T, A.shape[1], WA)
            start = 0
            for i, joint_deg in enumerate(degs):
                deg_cols[i] = [AF[:, start + c] for c in range(joint_deg.shape[1])]
                start += joint_deg.shape[1]
        sec, nsec = stamp_fields(t_ns)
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
        """Copy ``(topic, message)`` of ``/raw/*`` and ``/imu/*`` channels (as
        ``server.session.reader.iter_messages`` yields them: one wire payload per ``/raw``
        message).  ``/imu`` messages and, with ``raw_window_ns`` 0, ``/raw`` ones are copied
        verbatim in one ``LeanWriter.add_messages`` call (log time, publish time, sequence and
        data as given); otherwise the ``/raw`` payloads go into packs by their log times."""
        messages = list(messages)
        if not messages:
            return
        if self._packer is not None:
            kept = []
            for topic, msg in messages:
                if topic.startswith("/raw/"):
                    cid = self._copy_channel(topic)
                    for times, payloads in self._packer.add(topic[5:], max(int(msg.log_time), 0), bytes(msg.data)):
                        self._write_pack(cid, times, payloads)
                else:
                    kept.append((topic, msg))
            self._write_packs()
            messages = kept
            if not messages:
                return
        topics, msgs = zip(*messages)
        cids = {t: self._copy_channel(t) for t in dict.fromkeys(topics)}
        names = ("log_time", "publish_time", "sequence", "data")
        fields = dict(zip(names, zip(*msgs))) if getattr(msgs[0], "_fields", None) == names else \
            {name: [getattr(m, name) for m in msgs] for name in names}  # reader.Msg, else e.g. mcap Message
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
        """Write the open raw packs and frames, close the open chunk and hand everything to the OS
        (survives SIGKILL, not power loss)."""
        self._write_packs()
        if self._grid:
            self._write_grid()
        self.write_metadata()
        self._writer.flush()

    def close(self) -> None:
        """Finish the file (summary, indexes).  Raises OSError; the file is closed in any case."""
        if self._closed:
            return
        self._closed = True
        try:
            self._write_packs()
            if self._grid:
                self._write_grid()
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
    """Sequence number of each sample kept in ``batch`` (``seq`` + its index on the wire, modulo
    2**64 like the wire's), as int64 holding the uint64 bits (``wire.decode_batches``'
    ``sample_seq`` convention; ``.view(np.uint64)`` gives the numbers).

    When the decoder removed non-finite samples (``batch.dropped``), the indices of the kept
    ones are found again from the payload.
    """
    n = len(batch.t_us)
    seq0 = np.uint64(int(batch.seq))  # uint64 on the wire: ≥ 2**63 fits, wraps like the wire
    if not getattr(batch, "dropped", 0) or payload is None:
        return (seq0 + np.arange(n, dtype=np.uint64)).view(np.int64)
    from server.protocol import wire

    dtype = wire.DTYPE_MAG if batch.mag is not None else wire.DTYPE_NO_MAG
    samples = np.frombuffer(payload, dtype=dtype, count=int(batch.count), offset=wire.HEADER_SIZE)
    good = np.isfinite(samples["gyr"].astype(float)).all(axis=1) & np.isfinite(samples["acc"].astype(float)).all(axis=1)
    return (seq0 + np.flatnonzero(good).astype(np.uint64)).view(np.int64)


def _xyz(v) -> dict:
    return {"x": _finite(v[0]), "y": _finite(v[1]), "z": _finite(v[2])}


def _finite(x: float):
    return x if math.isfinite(x) else None


def writer_version() -> str:
    """The installed bodycap version (``0+unknown`` when running from a checkout)."""
    try:
        from importlib.metadata import version

        return version("bodycap")
    except Exception:  # noqa: BLE001 — not installed (running from a checkout)
        return "0+unknown"


def default_versions() -> dict[str, str]:
    import platform

    out = {"bodycap": writer_version(), "python": platform.python_version()}
    try:
        from importlib.metadata import version

        out["mcap"] = version("mcap")
        out["eclipse-zenoh"] = version("eclipse-zenoh")
    except Exception:  # noqa: BLE001
        pass
    return out
