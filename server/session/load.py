"""Loading a session for offline work (replay, reprocess, analyze, export): :func:`load_session`.

Raw samples are decoded from the exact wire bytes; frames are the ``/pose`` documents of files
that have them (recorded before the uniform frame series, or written as documents), else —
live recordings and files written offline (docs/sessions.md, "File layout") — rebuilt from
``/skeleton``, ``/status`` and ``/joints``.  This module must never talk to zenoh or import the API.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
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


@dataclass
class SessionData:
    path: Path
    metadata: dict[str, dict[str, str]]
    segments: dict[str, SegmentData]
    frames: list[dict]                      # the /pose documents (or rebuilt: see the module doc)
    events: list[dict]                      # /events messages (with log time)
    orientations: dict[str, tuple[np.ndarray, np.ndarray]]  # segment → (time_s (n,), q (n,4))
    complete: bool = True
    read_error: str | None = None
    raw_messages: list | None = None        # (topic, Msg) of /raw (and /imu), with load_session(keep_raw=True)

    @property
    def suit(self) -> str:
        return self.metadata.get(layout.META_SESSION, {}).get("suit") or self.path.stem.rsplit("_", 1)[0]

    @property
    def config(self) -> dict[str, Any]:
        return layout.decode_meta(self.metadata.get(layout.META_CONFIG, {}))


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
    from estimators import quaternion as quat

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
        q_list, p_list = q.tolist(), pos.tolist()
        at = np.searchsorted([s for s, _ in status_seq], [d[0] for d in docs], side="right") - 1
        for f, (seq, log_ns, _) in enumerate(docs):
            st = status_seq[at[f]][1] if at[f] >= 0 else {}
            frames.append({"suit": suit, "seq": seq, "time": log_ns / 1e9, "segments": {
                name: {"orientation": _nulls(q_list[f][i]), "position": _nulls(p_list[f][i]),
                       "status": st.get(name, "uncalibrated")} for i, name in enumerate(names)}, "joints": {}})
    return frames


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
