"""Frame assembly: from per-segment filter outputs to one skeleton frame per suit and tick.

Pieces, each usable on its own (tests, benchmarks, offline tools):

- :class:`SegmentHistory` — the recent filter outputs of one segment (server time, sensor
  orientation, gyroscope), a contiguous time-sorted window with O(1) amortised appends;
  :meth:`SegmentHistory.at` gives the orientation at any time by slerp between the two
  bracketing outputs (held at the ends), :meth:`SegmentHistory.resample` a window on a grid
  (the live calibration window).
- :class:`MountMap` — a calibration turned into one 4×4 matrix per segment, so applying it to
  every segment of every suit is one ``einsum`` (falls back to ``Calibration.apply`` when the
  calibration is not of the linear form ``q ↦ h ⊗ q ⊗ m``).
- :class:`FrameAssembler` — orientations of many suits sharing one body model → forward
  kinematics and joint angles in one batched call, then :class:`server.schemas.SkeletonFrame`
  plus its JSON bytes, encoded once per frame and shared by every consumer.

This module does arithmetic only: it must never touch zenoh, threads, the filter bank or ``api``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from estimators import quaternion as qt
from server.schemas import SkeletonFrame

_VALIDATE = SkeletonFrame.__pydantic_validator__.validate_python
_SERIALIZE = SkeletonFrame.__pydantic_serializer__.to_json

# rounding of published values: 1e-6 in a quaternion is ~1e-4 degrees; positions to 10 µm
Q_DECIMALS = 6
POS_DECIMALS = 5
ANGLE_DECIMALS = 3


class SegmentHistory:
    """Recent ``(time, q_sensor, gyr)`` of one segment; times are kept non-decreasing."""

    def __init__(self, capacity: int = 1024):
        self.capacity = int(capacity)
        self._t = np.zeros(2 * self.capacity)
        self._q = np.zeros((2 * self.capacity, 4))
        self._g = np.zeros((2 * self.capacity, 3))
        self._start = 0
        self._end = 0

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
        if len(self) > self.capacity:
            self._start = self._end - self.capacity

    def bracket(self, t: float) -> tuple[np.ndarray, np.ndarray, float]:
        """``(q0, q1, u)`` with the orientation at ``t`` = slerp(q0, q1, u); held at the ends."""
        if self._end > self._start and t >= self._t[self._end - 1]:  # the common live case
            q = self._q[self._end - 1]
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
    root_position: tuple[float, float, float] | None = None


@dataclass
class AssembledFrame:
    frame: SkeletonFrame
    json: bytes
    names: list[str]  # segments with data (their values are in frame.segments)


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

    def __init__(self, model, forward_kinematics, joint_angles):
        self.model = model
        self._fk = forward_kinematics
        self._ja = joint_angles
        self.parent = {s.name: s.parent for s in model.segments}
        self.names = _topological(self.parent)
        self.col = {name: j for j, name in enumerate(self.names)}
        self._joint_sets: dict[frozenset, frozenset] = {}

    def build(self, suits: list[SuitInput]) -> list[AssembledFrame]:
        if not suits:
            return []
        n, names = len(suits), self.names
        # calibrated orientation per suit and segment; segments without data inherit their parent's
        q_all = np.empty((n, len(names), 4))
        have = np.zeros((n, len(names)), dtype=bool)
        for k, s in enumerate(suits):
            if not s.names:
                continue
            cols = [self.col[name] for name in s.names]
            q = s.q_sensor if s.mounts is None else s.mounts.apply_rows(s.names, s.q_sensor)
            q_all[k, cols] = q
            have[k, cols] = True
        for j, name in enumerate(names):  # parents come before their children (see __init__)
            missing = ~have[:, j]
            if missing.any():
                parent = self.parent[name]
                q_all[missing, j] = q_all[missing, self.col[parent]] if parent else qt.identity()
        q_seg = {name: q_all[:, j] for j, name in enumerate(names)}
        root = suits[0].root_position
        fk = self._fk(self.model, q_seg) if root is None else self._fk(self.model, q_seg, root_position=root)
        positions = np.stack([np.broadcast_to(fk[name], (n, 3)) for name in names], axis=1)
        joints = self._ja(self.model, q_seg)
        q_list = np.round(q_all, Q_DECIMALS).tolist()
        p_list = np.round(positions, POS_DECIMALS).tolist()
        joint_rows = {j: (series.convention, list(series.names),
                          np.round(np.broadcast_to(series.degrees, (n, len(series.names))), ANGLE_DECIMALS).tolist())
                      for j, series in joints.items()}
        out = []
        for k, s in enumerate(suits):
            present = frozenset(s.names)
            allowed = self._allowed_joints(present, joints)
            seg_json = {}
            for j, name in enumerate(names):
                seg_json[name] = {"orientation": q_list[k][j], "position": p_list[k][j],
                                  "status": s.status.get(name, "missing")}
            joint_json = {jname: {"convention": convention, "names": angle_names, "degrees": rows[k]}
                          for jname, (convention, angle_names, rows) in joint_rows.items() if jname in allowed}
            doc = {"suit": s.suit, "seq": s.seq, "time": s.time, "segments": seg_json, "joints": joint_json}
            # validating the plain dict and serialising the model (both in pydantic-core) is
            # ~3x cheaper than model_construct per segment plus json.dumps, and proves the schema
            frame = _VALIDATE(doc)
            data = _SERIALIZE(frame)
            out.append(AssembledFrame(frame, data, s.names))
        return out

    def _allowed_joints(self, present: frozenset, joints: dict) -> frozenset:
        """Joints whose segments all have data (asks ``joint_angles`` once per distinct set)."""
        if len(present) == len(self.names):
            return frozenset(joints)
        cached = self._joint_sets.get(present)
        if cached is None:
            probe = {name: qt.identity() for name in present}
            cached = frozenset(self._ja(self.model, probe)) if present else frozenset()
            self._joint_sets[present] = cached
        return cached
