"""Loading a session for offline work (replay, reprocess, analyze, export): :func:`load_session`,
:func:`load_frame_series`.

:func:`load_session`: raw samples are decoded from the exact wire bytes; frames are the ``/pose``
documents of files that have them (recorded before the uniform frame series, or written as
documents), else — live recordings and files written offline (docs/sessions.md, "File layout")
— rebuilt from ``/skeleton``, ``/status`` and ``/joints``, one dict per frame.

:func:`load_frame_series`: the same frames as arrays (:class:`FrameSeries`: times, per-segment
orientations, positions and status codes), without raw samples or a document per frame: the
fixed-width ``/skeleton`` rows of the block writer are decoded a block at a time with numpy
(rows whose text around the numbers is the same as the block's first row's; any other row is
parsed as JSON), then composed down the parents' chain like :func:`load_session`'s frames —
the same float64 values.  This module must never talk to zenoh or import the API.
"""

from __future__ import annotations

import json
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from server.session import layout
from server.session.reader import ScanResult, iter_messages

# ------------------------------------------------------------------------------------------
# Loading a session for offline work (replay, reprocess, analyze, export)
# ------------------------------------------------------------------------------------------

@dataclass
class SegmentData:
    """Raw samples of one segment, concatenated in arrival order."""

    t_us: np.ndarray            # (n,) node µs
    seq: np.ndarray             # (n,) sample sequence numbers
    time_s: np.ndarray          # (n,) estimated server time of each sample, s
    gyr: np.ndarray
    acc: np.ndarray
    mag: np.ndarray             # NaN rows where absent
    batches: int = 0
    bad_batches: int = 0


class _SessionMeta:
    """The suit and configuration of a loaded file, from its ``path`` and ``metadata``."""

    path: Path
    metadata: dict

    @property
    def suit(self) -> str:
        return self.metadata.get(layout.META_SESSION, {}).get("suit") or self.path.stem.rsplit("_", 1)[0]

    @property
    def config(self) -> dict[str, Any]:
        return layout.decode_meta(self.metadata.get(layout.META_CONFIG, {}))


@dataclass
class SessionData(_SessionMeta):
    path: Path
    metadata: dict[str, dict[str, str]]
    segments: dict[str, SegmentData]
    frames: list[dict]                      # the /pose documents (or rebuilt: see the module doc)
    events: list[dict]                      # /events messages (with log time)
    orientations: dict[str, tuple[np.ndarray, np.ndarray]]  # segment → (time_s (n,), q (n,4))
    complete: bool = True
    read_error: str | None = None
    raw_messages: list | None = None        # (topic, Msg) of /raw (and /imu), with load_session(keep_raw=True)



def load_session(path: Path, *, frames: bool = True, orientations: bool = True, keep_raw: bool = False,
                 keep_imu: bool = False) -> SessionData:
    """Read raw samples (decoded from the exact wire bytes), frames, events and orientations.

    ``keep_raw``: also keep the ``/raw`` messages themselves (and the ``/imu`` ones with
    ``keep_imu``), in file order, in ``raw_messages``: reprocessing copies them into its output
    from this one pass instead of reading the file again.
    """
    from server.protocol import wire

    path = Path(path)
    result = ScanResult()
    metadata: dict[str, dict[str, str]] = {}
    raw: dict[str, tuple[list, list]] = {}
    frame_list: list[dict] = []
    events: list[dict] = []
    ors: dict[str, list] = {}
    kept: list | None = [] if keep_raw else None
    topics = {"/events"} | ({"/pose"} if frames else set())
    prefixes = ("/raw/",) + (("/orientation/",) if orientations else ()) + (("/imu/",) if keep_raw and keep_imu else ())
    raw_of: dict[str, tuple[list, list]] = {}  # topic → its segment's (times, payloads)
    for topic, msg in iter_messages(path, topics, prefixes, metadata=metadata, result=result):
        lists = raw_of.get(topic)
        if lists is None and topic.startswith("/raw/"):
            lists = raw_of[topic] = raw.setdefault(topic[5:], ([], []))
        if lists is not None:
            lists[0].append(msg.log_time)
            lists[1].append(msg.data)
            if kept is not None:
                kept.append((topic, msg))
        elif topic.startswith("/imu/"):
            kept.append((topic, msg))  # only asked for with keep_raw and keep_imu
        elif topic == "/pose":
            frame_list.append(json.loads(msg.data))
        elif topic == "/events":
            ev = json.loads(msg.data)
            ev["log_time_ns"] = msg.log_time
            events.append(ev)
        elif topic.startswith("/orientation/"):
            m = json.loads(msg.data)
            o = m["pose"]["orientation"]
            ors.setdefault(topic[13:], []).append((msg.log_time / 1e9, o["w"], o["x"], o["y"], o["z"]))
    if frames and (not frame_list or not all(f.get("joints") for f in frame_list)):
        frame_list = _offline_frames(path, frame_list, metadata)
    segments = {seg: _segment(wire.decode_batches(payloads), times) for seg, (times, payloads) in raw.items()}
    orient = {}
    for seg, rows in ors.items():
        a = np.asarray(rows, dtype=float)
        orient[seg] = (a[:, 0], a[:, 1:5])
    return SessionData(path=path, metadata=metadata, segments=segments, frames=frame_list,
                       events=events, orientations=orient, complete=result.complete,
                       read_error=result.error, raw_messages=kept)


def _offline_frames(path: Path, frames: list[dict], metadata: Mapping[str, Mapping[str, str]]) -> list[dict]:
    """The frames of a file whose ``/pose`` frames lack joint angles or that has no ``/pose``
    (live recordings and files written offline, docs/sessions.md "File layout"): rebuilt from
    ``/skeleton`` and ``/status`` when there is no ``/pose``, joint angles from ``/joints``.
    A second read of the file, for those channels only."""
    joint_msgs: dict[int, bytes] = {}
    skeleton: list[tuple[int, int, bytes]] = []
    status: list[tuple[int, bytes]] = []
    channels: dict[str, dict[str, str]] = {}
    topics = {"/joints"} | (set() if frames else {"/skeleton", "/status"})
    for topic, msg in iter_messages(path, topics, channels=channels):
        if topic == "/joints":
            joint_msgs[msg.sequence] = msg.data
        elif topic == "/skeleton":
            skeleton.append((msg.sequence, msg.log_time, msg.data))
        else:
            status.append((msg.sequence, msg.data))
    if not frames and skeleton:
        suit = metadata.get(layout.META_SESSION, {}).get("suit") or path.stem.rsplit("_", 1)[0]
        frames = _frames_from_skeleton(suit, skeleton, status)
    if joint_msgs:
        _joints_into_frames(frames, joint_msgs, channels.get("/joints", {}))
    return frames


def _frames_from_skeleton(suit: str, skeleton: list[tuple[int, int, bytes]], status: list[tuple[int, bytes]]) -> list[dict]:
    """Frames (the ``/pose`` documents, without joints) from ``/skeleton`` transforms — each
    segment's world orientation and position composed down its parents' chain — and the
    statuses of ``/status`` (a segment without one: ``uncalibrated``)."""
    skeleton.sort(key=lambda m: m[0])
    status_seq = sorted((seq, json.loads(data).get("segments") or {}) for seq, data in status)
    frames: list[dict] = []
    # consecutive frames with the same transform tree are composed together
    k = 0
    while k < len(skeleton):
        docs = []
        tree = None
        while k < len(skeleton):
            tf = json.loads(skeleton[k][2]).get("transforms") or []
            key = tuple((t["parent_frame_id"], t["child_frame_id"]) for t in tf)
            if tree is not None and key != tree:
                break
            tree = key
            docs.append((skeleton[k][0], skeleton[k][1], tf))
            k += 1
        n, names = len(docs), [c for _, c in tree]
        rot = np.array([[[_num(t["rotation"][a]) for a in "wxyz"] for t in tf] for _, _, tf in docs]).reshape(n, len(names), 4)
        tr = np.array([[[_num(t["translation"][a]) for a in "xyz"] for t in tf] for _, _, tf in docs]).reshape(n, len(names), 3)
        q, pos = _compose(tree, rot, tr)
        q_list, p_list = q.tolist(), pos.tolist()
        at = np.searchsorted([s for s, _ in status_seq], [d[0] for d in docs], side="right") - 1
        for f, (seq, log_ns, _) in enumerate(docs):
            st = status_seq[at[f]][1] if at[f] >= 0 else {}
            frames.append({"suit": suit, "seq": seq, "time": log_ns / 1e9, "segments": {
                name: {"orientation": _nulls(q_list[f][i]), "position": _nulls(p_list[f][i]),
                       "status": st.get(name, "uncalibrated")} for i, name in enumerate(names)}, "joints": {}})
    return frames


def _compose(tree: tuple[tuple[str, str], ...], rot: np.ndarray, tr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World orientations (n,S,4) and positions (n,S,3) of the segments of ``tree`` ((parent,
    child) per transform) from their transforms ``rot`` (n,S,4) w,x,y,z and ``tr`` (n,S,3):
    each composed down its parents' chain (a segment whose parent is no child hangs from the
    world frame)."""
    from estimators import quaternion as quat

    names = [c for _, c in tree]
    q, pos = np.empty_like(rot), np.empty_like(tr)
    done: dict[str, int] = {}
    parents = {c: p for p, c in tree}
    while len(done) < len(names):  # parents before children
        progress = False
        for i, name in enumerate(names):
            if name in done:
                continue
            parent = parents[name]
            if parent not in parents:  # hangs from the world frame
                q[:, i], pos[:, i] = rot[:, i], tr[:, i]
            elif parent in done:
                j = done[parent]
                q[:, i] = quat.multiply(q[:, j], rot[:, i])
                pos[:, i] = pos[:, j] + quat.rotate(q[:, j], tr[:, i])
            else:
                continue
            done[name] = i
            progress = True
        if not progress:  # a cycle: cannot happen in files written here
            raise ValueError("the /skeleton transforms do not form a tree")
    return q, pos


def _num(v) -> float:
    return float("nan") if v is None else float(v)


def _nulls(values: list[float]) -> list:
    return [v if v == v else None for v in values]


def _joints_into_frames(frames: list[dict], joint_msgs: Mapping[int, bytes], channel_meta: Mapping[str, str]) -> None:
    """Give each ``/pose`` frame without joint angles those of the ``/joints`` message of its
    ``seq``, with each joint's convention from the message or else the channel's ``conventions``
    metadata (files written offline keep both out of the messages, docs/sessions.md)."""
    try:
        conventions = json.loads(channel_meta.get("conventions", "{}"))
    except ValueError:
        conventions = {}
    if not isinstance(conventions, dict):
        conventions = {}
    for frame in frames:
        if frame.get("joints"):
            continue
        seq = frame.get("seq")
        data = joint_msgs.get(seq & 0xFFFFFFFF) if isinstance(seq, int) else None
        if data is None:
            continue
        joints = json.loads(data).get("joints") or {}
        for name, joint in joints.items():
            joint.setdefault("convention", str(conventions.get(name, "")))
        frame["joints"] = {name: {"convention": j["convention"], "names": j.get("names", []),
                                  "degrees": j.get("degrees", [])} for name, j in joints.items()}


def _segment(dec, recv_ns: list[int]) -> SegmentData:
    """One segment's samples from its decoded payloads (``wire.decode_batches``) and their
    receive times; a payload that did not decode is counted in ``bad_batches`` (never expected
    for recorded data)."""
    n = dec.counts[dec.good]
    if len(dec.t_us):
        # server time of a sample: its batch's receive time minus how much earlier than the
        # batch's last sample it was taken (node clock)
        last = np.cumsum(dec.counts) - 1
        last_t = np.repeat(dec.t_us[last[dec.good & (dec.counts > 0)]], n[n > 0])
        recv = np.repeat(np.asarray(recv_ns, dtype=np.int64)[dec.good & (dec.counts > 0)], n[n > 0])
        time_s = (recv - (last_t - dec.t_us) * 1000) / 1e9
    else:
        time_s = np.zeros(0)
    return SegmentData(dec.t_us, dec.sample_seq, time_s, dec.gyr, dec.acc, dec.mag, int(dec.good.sum()),
                       len(dec.errors))


# ------------------------------------------------------------------------------------------
# The recorded frames as arrays (exports)
# ------------------------------------------------------------------------------------------

STATUS_NAMES = ("ok", "uncalibrated", "stale", "missing")  # the first codes of FrameSeries.status


@dataclass
class FrameSeries(_SessionMeta):
    """A session's recorded frames as arrays, ordered by frame ``seq`` (file order without it).

    ``status[k, i]`` indexes ``status_names`` (:data:`STATUS_NAMES` first, then any other
    name a ``/pose`` document holds); ``present[k, i]`` is False where frame ``k`` does not hold
    segment ``names[i]`` (then its orientation and position are NaN and its status
    ``missing``).  ``source``: ``"skeleton"`` (``/skeleton`` and ``/status``), ``"pose"``
    (``/pose`` documents) or ``"none"`` (no frames: ``t`` is empty).
    """

    path: Path
    metadata: dict[str, dict[str, str]]
    events: list[dict]                      # /events messages (with log time), as load_session gives them
    t: np.ndarray                           # (n,) server time, s
    seq: np.ndarray | None                  # (n,) frame numbers (None: a /pose document without one)
    names: list[str]                        # segments, in the order they first appear
    q: np.ndarray                           # (n, S, 4) world orientations w,x,y,z
    p: np.ndarray                           # (n, S, 3) positions, m
    status: np.ndarray                      # (n, S) int8 codes into status_names
    present: np.ndarray                     # (n, S) bool
    status_names: list[str] = field(default_factory=lambda: list(STATUS_NAMES))
    source: str = "skeleton"
    complete: bool = True
    read_error: str | None = None


    def __len__(self) -> int:
        return len(self.t)


def load_frame_series(path: Path) -> FrameSeries:
    """The recorded frames of a session file as arrays, with its metadata and events, in one
    read of the frame and event channels (no raw samples).  A file with ``/pose`` documents
    takes its frames from them (as :func:`load_session` does), else from ``/skeleton`` and
    ``/status``; a file with neither gives an empty series (``source`` ``"none"``)."""
    path = Path(path)
    result = ScanResult()
    metadata: dict[str, dict[str, str]] = {}
    skeleton = _SkeletonFrames()
    status: list[tuple[int, bytes]] = []
    docs: list[dict] = []
    events: list[dict] = []
    for topic, msg in iter_messages(path, {"/skeleton", "/status", "/events", "/pose"}, metadata=metadata,
                                    result=result):
        if topic == "/skeleton":
            skeleton.add(msg.sequence, msg.log_time, msg.data)
        elif topic == "/status":
            status.append((msg.sequence, msg.data))
        elif topic == "/pose":
            docs.append(json.loads(msg.data))
        else:
            ev = json.loads(msg.data)
            ev["log_time_ns"] = msg.log_time
            events.append(ev)
    if docs:
        series = frame_arrays(docs)
    elif skeleton.seq:
        series = skeleton.series(status)
    else:
        series = frame_arrays([])
        series.source = "none"
    series.path, series.metadata, series.events = path, metadata, events
    series.complete, series.read_error = result.complete, result.error
    return series


def frame_arrays(frames: list[dict]) -> FrameSeries:
    """A :class:`FrameSeries` of frame documents (``/pose``, or :func:`load_session`'s frames),
    ordered by ``seq`` when every frame has one (stable: equal ``seq`` keep their order)."""
    if frames and all("seq" in f for f in frames):
        frames = sorted(frames, key=lambda f: f["seq"])
        seq = np.array([f["seq"] for f in frames], dtype=np.int64)
    else:
        seq = None
    names: dict[str, int] = {}
    for f in frames:
        for s in f.get("segments", {}):
            names.setdefault(s, len(names))
    n, S = len(frames), len(names)
    q, p = np.full((n, S, 4), np.nan), np.full((n, S, 3), np.nan)
    codes = {name: k for k, name in enumerate(STATUS_NAMES)}
    status = np.full((n, S), codes["missing"], dtype=np.int8)
    present = np.zeros((n, S), dtype=bool)
    for k, f in enumerate(frames):
        for s, sp in f.get("segments", {}).items():
            i = names[s]
            q[k, i] = [_num(v) for v in sp["orientation"]]
            p[k, i] = [_num(v) for v in sp.get("position") or (None, None, None)]
            st = sp.get("status", "ok")
            status[k, i] = codes.setdefault(st, len(codes))
            present[k, i] = True
    t = np.array([f["time"] for f in frames], dtype=float)
    return FrameSeries(Path(), {}, [], t, seq, list(names), q, p, status, present, list(codes), source="pose")


def _skeleton_series(skeleton: list[tuple[int, int, bytes]], status: list[tuple[int, bytes]]) -> FrameSeries:
    """The frames of ``/skeleton`` messages ``(sequence, log time, data)`` and ``/status``
    ``(sequence, data)``: what :func:`_frames_from_skeleton` builds, as arrays."""
    frames = _SkeletonFrames()
    for seq, log_ns, data in skeleton:
        frames.add(seq, log_ns, data)
    return frames.series(status)


class _SkeletonFrames:
    """``/skeleton`` messages decoded as they come (a block of rows at a time, so the file's
    text is not all held), then put in ``seq`` order (stable) with their statuses."""

    def __init__(self):
        self.seq: list[int] = []
        self.log_ns: list[int] = []
        self.pending: list[bytes] = []
        self.runs: list[tuple[int, int, tuple, np.ndarray, np.ndarray]] = []

    def add(self, seq: int, log_ns: int, data: bytes) -> None:
        self.seq.append(seq)
        self.log_ns.append(log_ns)
        self.pending.append(data)
        if len(self.pending) >= _BLOCK_ROWS:
            self._decode()

    def _decode(self) -> None:
        at = len(self.seq) - len(self.pending)
        self.runs += [(a + at, b + at, tree, rot, tr) for a, b, tree, rot, tr in _transform_runs(self.pending)]
        self.pending = []

    def series(self, status: list[tuple[int, bytes]]) -> FrameSeries:
        self._decode()
        names: dict[str, int] = {}
        for _, _, tree, _, _ in self.runs:
            for _, child in tree:
                names.setdefault(child, len(names))
        n, S = len(self.seq), len(names)
        q, p = np.full((n, S, 4), np.nan), np.full((n, S, 3), np.nan)
        present = np.zeros((n, S), dtype=bool)
        for start, end, tree, rot, tr in self.runs:
            cols = [names[c] for _, c in tree]
            qr, pr = _compose(tree, rot, tr)
            q[start:end, cols], p[start:end, cols] = qr, pr
            present[start:end, cols] = True
        seq = np.array(self.seq, dtype=np.int64)
        order = np.argsort(seq, kind="stable")  # as list.sort by seq of the messages in file order
        seq, q, p, present = seq[order], q[order], p[order], present[order]
        log_ns = np.array(self.log_ns, dtype=np.int64)[order]
        # statuses: the /status document in force at each frame (none, or a segment it lacks: uncalibrated)
        codes = {name: k for k, name in enumerate(STATUS_NAMES)}
        docs = sorted(((s, json.loads(data).get("segments") or {}) for s, data in status), key=lambda d: d[0])
        table = np.full((len(docs) + 1, S), codes["uncalibrated"], dtype=np.int8)
        for d, (_, segs) in enumerate(docs):
            for name, st in segs.items():
                if name in names:
                    table[d + 1, names[name]] = codes.setdefault(str(st), len(codes))
        at = np.searchsorted(np.array([d[0] for d in docs], dtype=np.int64), seq, side="right")
        status_codes = table[at]
        status_codes[~present] = codes["missing"]
        return FrameSeries(Path(), {}, [], log_ns / 1e9, seq, list(names), q, p, status_codes, present, list(codes))


# /skeleton rows: the keys whose numbers are read, and the numbers (a fixed-width field keeps its padding)
_TF_KEY = re.compile(rb'"(parent_frame_id|translation|rotation|x|y|z|w)":'
                     rb'(\s*(?:-?[0-9][0-9.eE+-]*|null)\s*(?=[,}\]]))?')
_ANY_NUMBER = re.compile(rb'":(\s*(?:-?[0-9][0-9.eE+-]*|null)\s*)(?=[,}\]])')
_BLOCK_ROWS = 4096  # rows decoded together (bounds the memory of one block: rows × row width)


class _RowLayout:
    """Where the numbers of a ``/skeleton`` row are: the row's tree, a mask of the text around
    the numbers (the same in every row of a block) and the byte indices of the numbers read, per
    transform translation x, y, z then rotation w, x, y, z, a space between numbers."""

    def __init__(self, row: bytes):
        tf = json.loads(row).get("transforms") or []
        self.tree = tuple((t["parent_frame_id"], t["child_frame_id"]) for t in tf)
        slots: list[dict] = []
        part = None
        for m in _TF_KEY.finditer(row):
            key = m.group(1)
            if key == b"parent_frame_id":
                slots.append({})
                part = None
            elif key in (b"translation", b"rotation"):
                part = key
            elif m.group(2) is not None and part is not None and slots:
                slots[-1][(part, key)] = m.span(2)
        order = [(b"translation", b"x"), (b"translation", b"y"), (b"translation", b"z"),
                 (b"rotation", b"w"), (b"rotation", b"x"), (b"rotation", b"y"), (b"rotation", b"z")]
        if len(slots) != len(self.tree) or any(set(s) != set(order) for s in slots):
            raise ValueError("not a /skeleton row of the block writer's layout")
        spans = [s[k] for s in slots for k in order]
        self.row = np.frombuffer(row, np.uint8)
        self.literal = np.ones(len(row), dtype=bool)
        for m in _ANY_NUMBER.finditer(row):  # the time stamps too: numbers are not the rows' common text
            self.literal[m.start(1):m.end(1)] = False
        src, dst = [], []
        at = 0
        for a, b in spans:
            src.append(np.arange(a, b))
            dst.append(np.arange(at, at + b - a))
            at += b - a + 1
        self.src = np.concatenate(src) if src else np.zeros(0, dtype=np.intp)
        self.dst = np.concatenate(dst) if dst else np.zeros(0, dtype=np.intp)
        self.text_width = at
        self.count = len(spans)
        # the row's own numbers read this way must be its JSON numbers
        values = self.values(self.row[None, :])
        expect = np.array([[_num(t["translation"][a]) for a in "xyz"] + [_num(t["rotation"][a]) for a in "wxyz"]
                           for t in tf], dtype=float).reshape(1, -1)
        if values is None or not np.array_equal(values, expect, equal_nan=True):
            raise ValueError("the numbers of the /skeleton row do not read back")

    def values(self, rows: np.ndarray) -> np.ndarray | None:
        """(n, 7·S) numbers of ``rows`` ((n, width) uint8 of this layout), None when one is not a number."""
        text = np.full((len(rows), self.text_width), ord(" "), np.uint8)
        text[:, self.dst] = rows[:, self.src]
        buf = text.tobytes().replace(b"null", b" nan")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # a field that is not a number: fewer values, checked below
            out = np.fromstring(buf, dtype=np.float64, sep=" ")
        if out.size != len(rows) * self.count:
            return None
        return out.reshape(len(rows), self.count)


def _transform_runs(rows: list[bytes]) -> list[tuple[int, int, tuple, np.ndarray, np.ndarray]]:
    """``/skeleton`` rows → ``[(start, end, tree, rotation (m,S,4), translation (m,S,3))]`` over
    consecutive rows with one tree: blocks of rows of one layout decoded with numpy, any other
    row parsed as JSON."""
    parts: list[list] = []  # [start, end, tree, rotations, translations] of each run
    layout_cache: dict[int, _RowLayout | None] = {}
    i, n = 0, len(rows)
    while i < n:
        width = len(rows[i])
        lay = layout_cache.get(width)
        if lay is None or not np.array_equal(np.frombuffer(rows[i], np.uint8)[lay.literal], lay.row[lay.literal]):
            try:
                lay = _RowLayout(rows[i])
            except (ValueError, KeyError, TypeError, AttributeError):
                lay = None
            layout_cache[width] = lay
        values, j = None, i + 1
        if lay is not None:
            while j < n and j - i < _BLOCK_ROWS and len(rows[j]) == width:
                j += 1
            block = np.frombuffer(b"".join(rows[i:j]), np.uint8).reshape(j - i, width)
            differs = block != lay.row
            differs &= lay.literal
            other = np.flatnonzero(differs.any(axis=1))
            if len(other):
                j = i + int(other[0])
                block = block[:j - i]
            values = lay.values(block)
        if values is None:  # the rows as JSON
            decoded = []
            for k in range(i, j):
                tf = json.loads(rows[k]).get("transforms") or []
                tree = tuple((t["parent_frame_id"], t["child_frame_id"]) for t in tf)
                rot = np.array([[_num(t["rotation"][a]) for a in "wxyz"] for t in tf], dtype=float).reshape(1, len(tf), 4)
                tr = np.array([[_num(t["translation"][a]) for a in "xyz"] for t in tf], dtype=float).reshape(1, len(tf), 3)
                decoded.append((k, k + 1, tree, rot, tr))
        else:
            v = values.reshape(j - i, len(lay.tree), 7)
            decoded = [(i, j, lay.tree, v[:, :, 3:], v[:, :, :3])]
        for start, end, tree, rot, tr in decoded:
            if parts and parts[-1][2] == tree:
                parts[-1][1] = end
                parts[-1][3].append(rot)
                parts[-1][4].append(tr)
            else:
                parts.append([start, end, tree, [rot], [tr]])
        i = j
    return [(a, b, tree, np.concatenate(rot), np.concatenate(tr)) for a, b, tree, rot, tr in parts]
