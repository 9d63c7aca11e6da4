"""Frame assembly: from per-segment filter outputs to one skeleton frame per suit and tick.

Pieces, each usable on its own (tests, benchmarks, offline tools):

- :class:`SegmentHistory` — the recent filter outputs of one segment (server time, sensor
  orientation, gyroscope), a contiguous time-sorted window with O(1) amortised appends;
  :meth:`SegmentHistory.at` gives the orientation at any time by slerp between the two
  bracketing outputs (held at the ends), :meth:`SegmentHistory.around` /
  :meth:`SegmentHistory.around_many` the same with what it is (data, held, none yet: the
  recorded frames), :meth:`SegmentHistory.resample` a window on a grid (the live calibration
  window).
- :class:`MountMap` — a calibration turned into one 4×4 matrix per segment, so applying it to
  every segment of every suit is one ``einsum`` (falls back to ``Calibration.apply`` when the
  calibration is not of the linear form ``q ↦ h ⊗ q ⊗ m``).
- :class:`FrameAssembler` — orientations of many suits sharing one body model → forward
  kinematics and joint angles in one batched call, then each frame's JSON bytes filled into a
  template (:class:`FrameEncoder`, equal to the :class:`server.schemas.SkeletonFrame` encoding)
  and a :class:`LazySkeletonFrame` over them, encoded once per frame and shared by every
  consumer; no pydantic model is built per frame unless a consumer reads its segments;
  :meth:`FrameAssembler.grid_frames` gives the recorded frames as arrays (:class:`GridFrame`).
  A suit given a live translation (``SuitInput.translation``, a
  :class:`skeleton.translation.OnlineTranslation`) has its root placed by it from the frame's
  ankles and the feet's angular rates (:meth:`SegmentHistory.rate_at`), stepped once per frame in
  the order given; the frame's ``translation`` field says how the root is placed.

This module does arithmetic only: it must never touch zenoh, threads, the filter bank or ``api``.

Long file: one job — turning segment outputs into frames — whose pieces (history, calibration
matrices, JSON template, batched assembly) share the frame's layout and are tested together.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np
from pydantic import PrivateAttr

from estimators import quaternion as qt
from skeleton.kinematics import plan_for
from skeleton.rotations import unit_or_nan
from server.schemas import SkeletonFrame

_VALIDATE = SkeletonFrame.__pydantic_validator__.validate_python
_SERIALIZE = SkeletonFrame.__pydantic_serializer__.to_json

# rounding of published values: 1e-6 in a quaternion is ~1e-4 degrees; positions to 10 µm
Q_DECIMALS = 6
POS_DECIMALS = 5
ANGLE_DECIMALS = 3

_ORIGIN = np.zeros(3)

# what SegmentHistory.sample says of an orientation at a time
DATA, NO_DATA_YET, HELD = 0, 1, 2


class SegmentHistory:
    """Recent ``(time, q_sensor, gyr)`` of one segment; times are kept non-decreasing."""

    def __init__(self, capacity: int = 1024):
        self.capacity = int(capacity)
        self._t = np.zeros(2 * self.capacity)
        self._q = np.zeros((2 * self.capacity, 4))
        self._g = np.zeros((2 * self.capacity, 3))
        self._start = 0
        self._end = 0
        self.appended = 0  # outputs ever appended (more than len(self): older ones fell out)
        # the newest output as a Python float and a row view (the frame thread's fast path);
        # +inf while empty so that path is never taken then
        self.last_t = float("inf")
        self.last_q = self._q[0]

    def __len__(self) -> int:
        return self._end - self._start

    @property
    def times(self) -> np.ndarray:
        return self._t[self._start:self._end]

    @property
    def quats(self) -> np.ndarray:
        return self._q[self._start:self._end]

    @property
    def gyros(self) -> np.ndarray:
        return self._g[self._start:self._end]

    @property
    def latest_time(self) -> float | None:
        return float(self._t[self._end - 1]) if self._end > self._start else None

    @property
    def latest(self) -> np.ndarray | None:
        return self._q[self._end - 1] if self._end > self._start else None

    def append(self, t: np.ndarray, q: np.ndarray, gyr: np.ndarray) -> None:
        """Add outputs (``t`` (n,), ``q`` (n,4), ``gyr`` (n,3)); older ones fall out past capacity."""
        n = len(t)
        if n == 0:
            return
        if n > self.capacity:
            t, q, gyr = t[-self.capacity:], q[-self.capacity:], gyr[-self.capacity:]
            n = self.capacity
        # keep time non-decreasing even if the clock estimate stepped back a little
        if self._end > self._start and t[0] < self._t[self._end - 1]:
            t = np.maximum(t, self._t[self._end - 1])
        if n > 1 and np.any(t[1:] < t[:-1]):
            t = np.maximum.accumulate(t)
        if self._end + n > 2 * self.capacity:
            keep = min(len(self), self.capacity - n)
            src = slice(self._end - keep, self._end)
            self._t[:keep] = self._t[src]
            self._q[:keep] = self._q[src]
            self._g[:keep] = self._g[src]
            self._start, self._end = 0, keep
        self._t[self._end:self._end + n] = t
        self._q[self._end:self._end + n] = q
        self._g[self._end:self._end + n] = gyr
        self._end += n
        self.appended += n
        if len(self) > self.capacity:
            self._start = self._end - self.capacity
        self.last_t = float(self._t[self._end - 1])
        self.last_q = self._q[self._end - 1]

    def append_one(self, t: float, q: np.ndarray, gyr: np.ndarray) -> None:
        """:meth:`append` of one output (``t`` a float, ``q`` (4,), ``gyr`` (3,)), without arrays."""
        end = self._end
        if end > self._start and t < self.last_t:
            t = self.last_t  # keep time non-decreasing even if the clock estimate stepped back
        if end + 1 > 2 * self.capacity:
            keep = min(end - self._start, self.capacity - 1)
            src = slice(end - keep, end)
            self._t[:keep] = self._t[src]
            self._q[:keep] = self._q[src]
            self._g[:keep] = self._g[src]
            self._start, end = 0, keep
        self._t[end] = t
        self._q[end] = q
        self._g[end] = gyr
        self._end = end = end + 1
        self.appended += 1
        if end - self._start > self.capacity:
            self._start = end - self.capacity
        self.last_t = float(t)
        self.last_q = self._q[end - 1]

    def bracket(self, t: float) -> tuple[np.ndarray, np.ndarray, float]:
        """``(q0, q1, u)`` with the orientation at ``t`` = slerp(q0, q1, u); held at the ends."""
        if t >= self.last_t:  # the common live case (never while empty: last_t is +inf then)
            q = self.last_q
            return q, q, 0.0
        times = self.times
        i = int(np.searchsorted(times, t, side="right"))
        if i >= len(times):
            q = self._q[self._end - 1]
            return q, q, 0.0
        if i == 0:
            q = self._q[self._start]
            return q, q, 0.0
        t0, t1 = times[i - 1], times[i]
        u = 0.0 if t1 <= t0 else (t - t0) / (t1 - t0)
        return self._q[self._start + i - 1], self._q[self._start + i], u

    def at(self, t: float) -> np.ndarray:
        q0, q1, u = self.bracket(t)
        return q0.copy() if u == 0.0 else qt.slerp(q0, q1, u)

    def around(self, t: float, max_gap_s: float) -> tuple[np.ndarray, np.ndarray, float, int]:
        """``(q0, q1, u, state)`` at one time ``t``: the orientation is slerp(q0, q1, u) (``q0``,
        ``q1`` copies).  ``state`` is :data:`DATA` where ``t`` lies between two outputs at most
        ``max_gap_s`` apart or on an output; :data:`NO_DATA_YET` before the first output ever
        appended; :data:`HELD` elsewhere (after the newest output, inside a longer gap, before the
        oldest output kept when older ones fell out): the output before ``t`` is held."""
        start, end = self._start, self._end
        if end == start:
            nan = np.full(4, np.nan)
            return nan, nan, 0.0, NO_DATA_YET
        if t >= self.last_t:  # past the newest output: held (on it exactly: data)
            q = self.last_q.copy()
            return q, q, 0.0, DATA if t == self.last_t else HELD
        i = int(np.searchsorted(self._t[start:end], t, side="right"))
        if i == 0:
            q = self._q[start].copy()
            return q, q, 0.0, HELD if self.appended > end - start else NO_DATA_YET
        t0, t1 = float(self._t[start + i - 1]), float(self._t[start + i])
        q0 = self._q[start + i - 1].copy()
        if t == t0:
            return q0, q0, 0.0, DATA
        if t1 - t0 > max_gap_s:
            return q0, q0, 0.0, HELD
        return q0, self._q[start + i].copy(), (t - t0) / (t1 - t0), DATA

    def around_many(self, grid: np.ndarray, max_gap_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`around` of many increasing times: ``(q0 (n,4), q1 (n,4), u (n,), state (n,))``."""
        grid = np.asarray(grid, dtype=np.float64)
        n, times = len(grid), self.times
        m = len(times)
        if m == 0:
            nan = np.full((n, 4), np.nan)
            return nan, nan.copy(), np.zeros(n), np.full(n, NO_DATA_YET, dtype=np.int8)
        i = np.searchsorted(times, grid, side="right")  # outputs at or before each t
        has_prev = i > 0
        prev = np.maximum(i - 1, 0)
        nxt = np.minimum(i, m - 1)
        t0, t1 = times[prev], times[nxt]
        on = has_prev & (grid == t0)
        bracket = has_prev & (i < m) & (t1 - t0 <= max_gap_s) & ~on
        state = np.where(bracket | on, DATA, np.where(has_prev | (self.appended > m), HELD, NO_DATA_YET))
        quats = self.quats
        q0 = quats[prev]  # copies (fancy indexing): the output before t (the oldest kept one)
        q1 = q0.copy()
        q1[bracket] = quats[nxt[bracket]]
        u = np.zeros(n)
        u[bracket] = (grid[bracket] - t0[bracket]) / (t1[bracket] - t0[bracket])
        return q0, q1, u, state.astype(np.int8)

    def rate_at(self, t: float) -> float:
        """Norm of the gyroscope (rad/s) at time ``t``: linear between the two outputs around it,
        the newest held after it (NaN while empty) — what the live stance detector reads."""
        start, end = self._start, self._end
        if end == start:
            return float("nan")
        if t >= self.last_t or end - start == 1:
            g = self._g[end - 1]
        else:
            i = int(np.searchsorted(self._t[start:end], t, side="right"))
            if i == 0:
                g = self._g[start]
            else:
                t0, t1 = self._t[start + i - 1], self._t[start + i]
                u = 0.0 if t1 <= t0 else (t - t0) / (t1 - t0)
                g = self._g[start + i - 1] + (self._g[start + i] - self._g[start + i - 1]) * u
        return math.sqrt(float(g[0]) ** 2 + float(g[1]) ** 2 + float(g[2]) ** 2)

    def rates_at(self, grid: np.ndarray) -> np.ndarray:
        """:meth:`rate_at` of many times (n,)."""
        times, gyros = self.times, self.gyros
        m = len(times)
        if m == 0:
            return np.full(len(grid), np.nan)
        i = np.searchsorted(times, grid, side="right")
        i0, i1 = np.clip(i - 1, 0, m - 1), np.clip(i, 0, m - 1)
        span = times[i1] - times[i0]
        u = np.clip((grid - times[i0]) / np.where(span > 0, span, 1.0), 0.0, 1.0) * (span > 0)
        g = gyros[i0] + (gyros[i1] - gyros[i0]) * u[:, None]
        return np.sqrt((g * g).sum(axis=1))

    def resample(self, grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Orientations (slerp) and gyroscope (linear) at the times ``grid`` (held at the ends)."""
        times = self.times
        i = np.clip(np.searchsorted(times, grid, side="right"), 1, len(times) - 1) if len(times) > 1 else None
        if i is None:
            return np.repeat(self.quats[:1], len(grid), 0), np.repeat(self.gyros[:1], len(grid), 0)
        t0, t1 = times[i - 1], times[i]
        span = np.where(t1 > t0, t1 - t0, 1.0)
        u = np.clip((grid - t0) / span, 0.0, 1.0)
        q = qt.slerp(self.quats[i - 1], self.quats[i], u)
        g = self.gyros[i - 1] + (self.gyros[i] - self.gyros[i - 1]) * u[:, None]
        return q, g


def slerp_many(q0: np.ndarray, q1: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Row-wise slerp; rows with ``u == 0`` are returned as ``q0`` exactly (no round trip)."""
    out = np.array(q0, dtype=np.float64)
    moving = u > 0.0
    if moving.any():
        out[moving] = qt.slerp(q0[moving], q1[moving], u[moving])
    return out


class MountMap:
    """Applies a ``skeleton`` Calibration to sensor orientations of many segments at once.

    ``Calibration.apply(segment, q)`` is ``h ⊗ q ⊗ m`` (common heading ``h``, mount ``m``), a
    linear map of ``q``; probing it with the four basis quaternions gives its matrix.  The probe
    is verified on a random rotation; a calibration that is not of that form is applied through
    its own ``apply`` instead (slower, still right).
    """

    def __init__(self, calibration, segments: list[str]):
        self.calibration = calibration
        self.segments = [s for s in segments if s in calibration.segments]
        self.index = {s: i for i, s in enumerate(self.segments)}
        self.matrices: np.ndarray | None = None
        self._stacked: dict[tuple[str, ...], np.ndarray] = {}
        if not self.segments:
            return
        basis = np.eye(4)
        probe = qt.normalize(np.array([0.3, -0.5, 0.7, 0.2]))
        mats = []
        for s in self.segments:
            cols = np.asarray(calibration.apply(s, basis), dtype=np.float64)  # (4,4): row j = f(e_j)
            mat = cols.T
            expected = np.asarray(calibration.apply(s, probe), dtype=np.float64)
            if cols.shape != (4, 4) or qt.angle_between(mat @ probe, expected) > 1e-9:
                return  # not linear (e.g. canonicalised): keep matrices None
            mats.append(mat)
        self.matrices = np.stack(mats)

    def apply(self, segment: str, q: np.ndarray) -> np.ndarray:
        i = self.index.get(segment)
        if i is None:
            return q
        if self.matrices is None:
            return np.asarray(self.calibration.apply(segment, q), dtype=np.float64)
        return q @ self.matrices[i].T

    def apply_rows(self, names: list[str], q: np.ndarray) -> np.ndarray:
        """``q`` (m,4) sensor orientations of segments ``names`` → segment orientations (m,4);
        uncalibrated segments pass through unchanged."""
        if self.matrices is None:
            return np.stack([self.apply(n, row) for n, row in zip(names, q)]) if len(q) else q
        key = tuple(names)
        mats = self._stacked.get(key)
        if mats is None:
            eye = np.eye(4)
            mats = np.stack([self.matrices[self.index[n]] if n in self.index else eye for n in names])
            if len(self._stacked) < 64:
                self._stacked[key] = mats
        return np.einsum("nij,nj->ni", mats, q)


@dataclass
class SuitInput:
    """What the assembler needs of one suit for one frame."""

    suit: str
    seq: int
    time: float
    names: list[str]                  # segments with data (fresh or stale), in assembler order
    q_sensor: np.ndarray              # (len(names), 4) their sensor orientations at the frame time
    status: dict[str, str]            # every segment of the model → status name
    mounts: MountMap | None           # calibration, or None
    root_position: tuple[float, float, float] | None = None  # fixed root (default (0, 0, root_height))
    # the live root: a skeleton.translation.OnlineTranslation stepped with this frame (its root
    # replaces root_position), with the feet's angular-rate norms (rad/s, NaN: no fresh data)
    translation: object | None = None
    foot_rate: tuple[float, float] = (float("nan"), float("nan"))
    translation_note: str | None = None  # the frame's ``translation`` field


class LazySkeletonFrame(SkeletonFrame):
    """A :class:`SkeletonFrame` made from its published JSON, its segments parsed on first use.

    The frame thread builds the JSON bytes directly (:class:`FrameEncoder`); consumers that only
    need ``suit``/``seq``/``time`` (routing, decimation) never pay for a pydantic model of every
    segment, and the first access to ``segments`` or ``joints`` (the recorder thread, a stream
    selecting segments) validates the JSON against the schema once.  Everything else — dumping,
    copying, comparing — sees a fully validated frame.
    """

    _json: bytes = PrivateAttr(default=b"")

    @classmethod
    def from_json(cls, suit: str, seq: int, time: float, data: bytes) -> LazySkeletonFrame:
        # what model_construct does, without its per-call signature inspection (~30 µs)
        frame = cls.__new__(cls)
        setattr_ = object.__setattr__
        setattr_(frame, "__dict__", {"suit": suit, "seq": seq, "time": time})  # segments/joints: on use
        setattr_(frame, "__pydantic_fields_set__", {"suit", "seq", "time"})
        setattr_(frame, "__pydantic_extra__", None)
        setattr_(frame, "__pydantic_private__", {"_json": data})
        return frame

    def materialize(self) -> LazySkeletonFrame:
        if "segments" not in self.__dict__:
            full = SkeletonFrame.model_validate_json(self._json)
            self.__dict__.update(full.__dict__)
            self.__pydantic_fields_set__ = set(full.__pydantic_fields_set__)
        return self

    def __getattr__(self, name):
        if name in ("segments", "joints"):
            return self.materialize().__dict__[name]
        return super().__getattr__(name)

    def model_dump(self, **kwargs):
        return super(LazySkeletonFrame, self.materialize()).model_dump(**kwargs)

    def model_dump_json(self, **kwargs):
        return super(LazySkeletonFrame, self.materialize()).model_dump_json(**kwargs)

    def model_copy(self, **kwargs):
        return super(LazySkeletonFrame, self.materialize()).model_copy(**kwargs)

    def __eq__(self, other):  # equal to the plain frame of the same content
        if not isinstance(other, SkeletonFrame):
            return NotImplemented
        return self.model_dump() == other.model_dump()

    __hash__ = None

    def __repr_args__(self):
        return super(LazySkeletonFrame, self.materialize()).__repr_args__()

    def full(self) -> SkeletonFrame:
        """A plain :class:`SkeletonFrame` (validated from the JSON), e.g. for the REST API."""
        return SkeletonFrame.model_validate_json(self._json)


@dataclass
class GridFrame:
    """A recorded frame at a grid time, as arrays (read by ``SessionWriter.write_frame``): ``seq``
    the grid index, ``time_ns`` the exact grid time, ``names`` every segment of the body model
    (frame order) with ``orientation`` (S,4) w,x,y,z, ``position`` (S,3) (earth frame) and
    ``status`` (S,); ``joints`` ``((name, convention, angle names), …)`` present, ``degrees`` flat."""

    suit: str
    seq: int
    time_ns: int
    names: list[str]
    orientation: np.ndarray
    position: np.ndarray
    status: tuple[str, ...]
    joints: tuple
    degrees: np.ndarray

    @property
    def time(self) -> float:
        return self.time_ns / 1e9


@dataclass
class AssembledFrame:
    frame: SkeletonFrame
    json: bytes
    names: list[str]  # segments with data (their values are in frame.segments)
    orientations: list | None = None  # rounded [w,x,y,z] of each of ``names`` (as published)
    status: dict[str, str] | None = None


_NOTES: dict[str | None, str] = {}


def _note_literal(note: str | None) -> str:
    """The JSON of a frame's ``translation`` note (a handful of distinct strings: cached)."""
    lit = _NOTES.get(note)
    if lit is None:
        lit = json.dumps(note, ensure_ascii=False)
        if len(_NOTES) < 64:
            _NOTES[note] = lit
    return lit


def _lit(value) -> str:
    """A JSON literal for a template (``%`` escaped for %-formatting)."""
    return json.dumps(value, separators=(",", ":")).replace("%", "%%")


class FrameEncoder:
    """The frame JSON, built directly from arrays with one ``%``-template per joint set.

    The output is the JSON of ``SkeletonFrame.model_validate(doc).model_dump_json()`` — same keys
    in the same order, same float values, spelt with fixed decimals (``%.6f`` of a value already
    rounded to 6 decimals parses back to exactly that double; twice as fast as ``repr``; pydantic
    spells the same number ``0.5``, we ``0.500000``) — proven by
    tests/test_pipeline_units.py.  Non-finite values (which pydantic writes as ``null``) are the
    caller's to route to the pydantic path.
    """

    def __init__(self, names: list[str]):
        self.names = list(names)
        self._templates: dict[tuple, str] = {}

    def template(self, joints: tuple) -> str:
        """``joints``: ``((name, convention, angle_names), ...)`` in output order."""
        t = self._templates.get(joints)
        if t is None:
            q, p, a = f"%.{Q_DECIMALS}f", f"%.{POS_DECIMALS}f", f"%.{ANGLE_DECIMALS}f"
            segs = ",".join(f'{_lit(n)}:{{"orientation":[{q},{q},{q},{q}],"position":[{p},{p},{p}],"status":"%s"}}'
                            for n in self.names)
            js = ",".join(f'{_lit(j)}:{{"convention":{_lit(c)},"names":{_lit(list(names))},"degrees":['
                          + ",".join([a] * len(names)) + "]}" for j, c, names in joints)
            t = '{"suit":"%s","seq":%d,"time":%r,"segments":{' + segs + '},"joints":{' + js + '},"translation":%s}'
            if len(self._templates) < 256:
                self._templates[joints] = t
        return t


def _topological(parent: dict[str, str | None]) -> list[str]:
    """Segment names with every parent before its children (model order kept otherwise)."""
    order: list[str] = []
    placed: set[str] = set()
    pending = list(parent)
    while pending:
        rest = [n for n in pending if parent[n] is not None and parent[n] not in placed]
        for n in pending:
            if n not in rest:
                order.append(n)
                placed.add(n)
        if len(rest) == len(pending):
            raise ValueError(f"body model has no root for segments {rest}")
        pending = rest
    return order


class FrameAssembler:
    """Builds frames for suits that share one body model (batched kinematics)."""

    def __init__(self, model, *, pydantic_encoding: bool = False):
        self.model = model
        self.pydantic_encoding = pydantic_encoding  # True: every frame through pydantic (the reference)
        self.kinematics = plan_for(model)
        self.parent = {s.name: s.parent for s in model.segments}
        self.names = _topological(self.parent)
        self.col = {name: j for j, name in enumerate(self.names)}
        # frame order (self.names) ↔ the kinematics' order (model.order)
        self._to_kin = np.array([self.col[n] for n in self.kinematics.order], dtype=np.intp)
        self._from_kin = np.array([self.kinematics.col[n] for n in self.names], dtype=np.intp)
        self._joints = self.kinematics.joints
        self._jnames = [j.name for j in self._joints]
        self._widths = [len(j.names) for j in self._joints]
        self._joint_sets: dict[frozenset, frozenset] = {}
        self._plans: dict[tuple, tuple[str, np.ndarray]] = {}
        self._cols: dict[tuple[str, ...], list[int]] = {}
        self._encoder = FrameEncoder(self.names)
        self._feet = (self.col["foot_l"], self.col["foot_r"]) if {"foot_l", "foot_r"} <= set(self.col) else None

    def build(self, suits: list[SuitInput]) -> list[AssembledFrame]:
        if not suits:
            return []
        n, names = len(suits), self.names
        q_all, positions, deg = self._arrays(suits)
        qr = np.round(q_all, Q_DECIMALS)
        pr = np.round(positions, POS_DECIMALS)
        deg = np.round(deg.reshape(n, -1), ANGLE_DECIMALS)
        finite_qp = np.isfinite(qr).all(axis=(1, 2)) & np.isfinite(pr).all(axis=(1, 2))
        finite_deg = np.isfinite(deg)
        # one object table (floats and status strings in template order) for every suit at once
        table = np.empty((n, len(names), 8), dtype=object)
        table[..., :4] = qr
        table[..., 4:7] = pr
        table[..., 7] = [[s.status.get(name, "missing") for name in names] for s in suits]
        out = []
        for k, s in enumerate(suits):
            present = frozenset(s.names)
            allowed = self._allowed_joints(present)
            template, dcols = self._plan(allowed)
            rows = self._columns(s.names)
            if finite_qp[k] and finite_deg[k, dcols].all() and not self.pydantic_encoding:
                data = (template % (s.suit, int(s.seq), float(s.time), *table[k].ravel().tolist(),
                                    *deg[k, dcols].tolist(), _note_literal(s.translation_note))).encode()
                frame = LazySkeletonFrame.from_json(s.suit, int(s.seq), float(s.time), data)
            else:  # NaN/inf somewhere: pydantic's own encoding (null) — rare, exact
                frame, data = self._pydantic_frame(s, k, qr, pr, deg, allowed)
            out.append(AssembledFrame(frame, data, s.names, qr[k, rows].tolist(), s.status))
        return out

    def grid_frames(self, suits: list[SuitInput], t_ns: list[int]) -> list[GridFrame]:
        """The recorded form of the same frames: arrays, unrounded, no JSON (``t_ns``: each
        frame's time in integer ns, exact on the recording grid)."""
        if not suits:
            return []
        q_all, positions, deg = self._arrays(suits)
        deg = deg.reshape(len(suits), -1)
        out = []
        for k, s in enumerate(suits):
            joints, dcols = self._joint_table(self._allowed_joints(frozenset(s.names)))
            out.append(GridFrame(s.suit, int(s.seq), int(t_ns[k]), self.names, q_all[k], positions[k],
                                 tuple(s.status.get(name, "missing") for name in self.names), joints,
                                 deg[k, dcols]))
        return out

    def _arrays(self, suits: list[SuitInput]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Orientations (n,S,4) and positions (n,S,3) in frame order, joint angles (n,J,3)."""
        n, names = len(suits), self.names
        # calibrated orientation per suit and segment; segments without data inherit their parent's
        q_all = np.empty((n, len(names), 4))
        have = np.zeros((n, len(names)), dtype=bool)
        complete = True
        for k, s in enumerate(suits):
            if not s.names:
                complete = False
                continue
            cols = self._columns(s.names)
            q = s.q_sensor if s.mounts is None else s.mounts.apply_rows(s.names, s.q_sensor)
            q_all[k, cols] = q
            have[k, cols] = True
            complete = complete and len(cols) == len(names)
        q_kin = q_all[:, self._to_kin]
        if not complete:  # segments without data inherit their parent's orientation
            q_all = self.kinematics.fill_missing(q_kin, have[:, self._to_kin])[:, self._from_kin]
        q_kin = unit_or_nan(q_kin)
        if any(s.translation is not None for s in suits):  # the live root: the chain first, then the root
            positions = self.kinematics.positions(q_kin, _ORIGIN)[:, self._from_kin]
            positions += self._roots(suits, positions)[:, None, :]
        else:
            roots = [s.root_position for s in suits]
            root = None if all(r is None for r in roots) else np.array(
                [self.kinematics.default_root if r is None else r for r in roots], dtype=np.float64)
            positions = self.kinematics.positions(q_kin, root)[:, self._from_kin]
        deg = self.kinematics.angles(q_kin)  # (n, J, 3), joints in self._jnames order
        return q_all, positions, deg

    def _roots(self, suits: list[SuitInput], rel: np.ndarray) -> np.ndarray:
        """Each suit's root (n, 3): its translation stepped with the ankles of ``rel`` (the
        positions with the root at the origin), else its fixed root; in list order, so frames of
        one suit given in time order step its translation in time order."""
        roots = np.empty((len(suits), 3))
        feet = self._feet
        for k, s in enumerate(suits):
            tr = s.translation
            if tr is not None and feet is not None:
                roots[k] = tr.step(s.time, rel[k, feet[0]], rel[k, feet[1]], *s.foot_rate)
            else:
                roots[k] = self.kinematics.default_root if s.root_position is None else s.root_position
        return roots

    def _joint_table(self, allowed: frozenset) -> tuple[tuple, np.ndarray]:
        """``((name, convention, angle names), …)`` of the allowed joints and their angle columns."""
        key = ("grid", allowed)
        plan = self._plans.get(key)
        if plan is None:
            chosen, cols, start = [], [], 0
            for j, w in zip(self._joints, self._widths):
                if j.name in allowed:
                    chosen.append((j.name, j.convention, tuple(j.names)))
                    cols.extend(range(start, start + w))
                start += w
            plan = (tuple(chosen), np.array(cols, dtype=np.intp))
            if len(self._plans) < 512:
                self._plans[key] = plan
        return plan

    def _columns(self, names: list[str]) -> list[int]:
        key = tuple(names)
        cols = self._cols.get(key)
        if cols is None:
            cols = [self.col[name] for name in names]
            if len(self._cols) < 256:
                self._cols[key] = cols
        return cols

    def _plan(self, allowed: frozenset) -> tuple[str, np.ndarray]:
        """The template and the columns of the flat angle table for one set of allowed joints."""
        plan = self._plans.get(allowed)
        if plan is None:
            chosen, cols = self._joint_table(allowed)
            plan = (self._encoder.template(chosen), cols)
            if len(self._plans) < 256:
                self._plans[allowed] = plan
        return plan

    def _pydantic_frame(self, s: SuitInput, k: int, qr, pr, deg, allowed: frozenset):
        """The reference encoding: a plain dict validated and serialised by pydantic-core."""
        seg_json = {name: {"orientation": qr[k, j].tolist(), "position": pr[k, j].tolist(),
                           "status": s.status.get(name, "missing")} for j, name in enumerate(self.names)}
        joint_json, start = {}, 0
        for j, w in zip(self._joints, self._widths):
            if j.name in allowed:
                joint_json[j.name] = {"convention": j.convention, "names": list(j.names),
                                      "degrees": deg[k, start:start + w].tolist()}
            start += w
        doc = {"suit": s.suit, "seq": s.seq, "time": s.time, "segments": seg_json, "joints": joint_json,
               "translation": s.translation_note}
        frame = _VALIDATE(doc)
        return frame, _SERIALIZE(frame)

    def _allowed_joints(self, present: frozenset) -> frozenset:
        """Joints whose two segments both have data (as ``skeleton.joint_angles`` chooses them)."""
        if len(present) == len(self.names):
            return frozenset(self._jnames)
        cached = self._joint_sets.get(present)
        if cached is None:
            cached = frozenset(j.name for j in self._joints if j.parent in present and j.child in present)
            if len(self._joint_sets) < 256:
                self._joint_sets[present] = cached
        return cached
