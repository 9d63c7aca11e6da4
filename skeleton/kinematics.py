"""Forward kinematics and joint angles of a body model, vectorised over time.

Inputs are segment orientations (segment-to-world unit quaternions ``[w, x, y, z]``, arrays of
shape ``(..., 4)``; for a recording the first axis is time).  World is any z-up frame — the
earth frame or the body heading frame of a calibration.  Joint angles are relative rotations
``q_parent* ⊗ q_child`` decomposed in a named intrinsic sequence per joint (ISB-style; the
table :data:`JOINTS` and docs/skeleton.md document each), signed so that the anatomical
direction in each name is positive on both sides of the body.

Pure numpy over ``estimators.quaternion``: this module must never import the server or the API.
"""

from __future__ import annotations

import ctypes
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from estimators import native, quaternion as quat
from estimators.native import address
from skeleton.model import BodyModel
from skeleton.rotations import unit_or_nan, unwrap_time

log = logging.getLogger(__name__)

AXES_NOTE = "segment axes in the N-pose: x anterior, y left, z up"


@dataclass(frozen=True)
class Joint:
    """How one joint's angles are defined."""

    name: str
    parent: str
    child: str
    sequence: str  # intrinsic Tait-Bryan order of the child relative to the parent, e.g. "yxz"
    names: tuple[str, str, str]
    signs: tuple[float, float, float]  # anatomical angle = sign · raw sequence angle
    basis: str  # the source of the convention

    @property
    def convention(self) -> str:
        return f"{self.sequence.upper()} intrinsic, {self.child} relative to {self.parent} ({self.basis}); {AXES_NOTE}"


def _mirror(sequence: str, signs: tuple[float, float, float]) -> tuple[float, float, float]:
    """Signs for the right side from the left side's: rotations about x and z change sign."""
    return tuple(s * (1.0 if axis == "y" else -1.0) for axis, s in zip(sequence, signs))  # type: ignore[return-value]


def _bilateral(name: str, parent: str | None, child: str, sequence: str, names: tuple[str, str, str],
               left_signs: tuple[float, float, float], basis: str) -> list[Joint]:
    out = []
    for side in ("l", "r"):
        signs = left_signs if side == "l" else _mirror(sequence, left_signs)
        p = parent if parent in ("pelvis", "torso") else f"{parent}_{side}"
        out.append(Joint(f"{name}_{side}", p, f"{child}_{side}", sequence, names, signs, basis))
    return out


JOINTS: dict[str, Joint] = {
    j.name: j
    for j in [
        *_bilateral("hip", "pelvis", "thigh", "yxz", ("flexion", "adduction", "internal_rotation"),
                    (-1.0, -1.0, -1.0), "ISB hip, Wu et al. 2002 / Grood & Suntay"),
        *_bilateral("knee", "thigh", "shank", "yxz", ("flexion", "adduction", "internal_rotation"),
                    (1.0, -1.0, -1.0), "ISB knee, Grood & Suntay 1983"),
        *_bilateral("ankle", "shank", "foot", "yxz", ("dorsiflexion", "inversion", "internal_rotation"),
                    (-1.0, -1.0, -1.0), "ISB ankle, Wu et al. 2002"),
        *_bilateral("shoulder", "torso", "upper_arm", "xyz", ("abduction", "flexion", "internal_rotation"),
                    (1.0, -1.0, -1.0), "humerus to thorax, ISB-axis XZY of Senk & Cheze 2006 instead of the ISB YXY, which locks at the arm hanging down"),
        *_bilateral("elbow", "upper_arm", "forearm", "yxz", ("flexion", "abduction", "pronation"),
                    (-1.0, 1.0, -1.0), "ISB elbow, Wu et al. 2005: flexion, carrying angle, axial rotation"),
        *_bilateral("wrist", "forearm", "hand", "xyz", ("flexion", "ulnar_deviation", "pronation"),
                    (-1.0, 1.0, -1.0), "ISB wrist, Wu et al. 2005: flexion, deviation, axial rotation"),
        Joint("trunk", "pelvis", "torso", "yxz", ("flexion", "lateral_bending", "axial_rotation"),
              (1.0, -1.0, 1.0), "ISB spine, Wu et al. 2002: flexion, lateral bending, axial rotation; bending and rotation positive to the left"),
        Joint("neck", "torso", "head", "yxz", ("flexion", "lateral_bending", "axial_rotation"),
              (1.0, -1.0, 1.0), "ISB spine, Wu et al. 2002: flexion, lateral bending, axial rotation; bending and rotation positive to the left"),
    ]
}

JOINT_OF_CHILD: dict[str, Joint] = {j.child: j for j in JOINTS.values()}


@dataclass(frozen=True)
class JointAngleSeries:
    """Angles of one joint: ``degrees[..., i]`` is the angle called ``names[i]``."""

    convention: str
    names: list[str]
    degrees: np.ndarray


def model_joints(model: BodyModel) -> list[Joint]:
    """The joints of :data:`JOINTS` that exist in ``model`` (child whose parent matches)."""
    out = []
    for j in JOINTS.values():
        if j.child in model and model.segment(j.child).parent == j.parent:
            out.append(j)
    return out


def _tait_bryan(seq: str, r: np.ndarray) -> np.ndarray:
    """Intrinsic angles (rad) of rotation matrices ``(..., 3, 3)`` — as :func:`to_sequence`."""
    i, j, k = ("xyz".index(c) for c in seq)
    sgn = 1.0 if (j - i) % 3 == 1 else -1.0
    middle = np.arcsin(np.clip(sgn * r[..., i, k], -1.0, 1.0))
    first = np.arctan2(-sgn * r[..., j, k], r[..., k, k])
    third = np.arctan2(-sgn * r[..., i, j], r[..., i, i])
    return np.stack([first, middle, third], axis=-1)


def joint_angles(model: BodyModel, q_segments: dict[str, np.ndarray], *, unwrap: bool = True) -> dict[str, JointAngleSeries]:
    """Angles (degrees) of every joint of ``model`` whose two segments are in ``q_segments``.

    With ``unwrap`` (default) the first and third angles are made continuous along axis 0
    (time), so a movement through ±180° gives no jump.  A zero or non-finite quaternion gives
    NaN angles for its joints (never a silent zero).  All joints are computed together (one
    normalisation of every segment, one relative rotation and one matrix per joint, stacked:
    :meth:`KinematicsPlan.angles`).
    """
    plan = plan_for(model)
    return _angle_series(plan, q_segments, lambda: _orientations(plan, q_segments, _lead(model, q_segments)), unwrap)


def forward_kinematics(model: BodyModel, q_segments: dict[str, np.ndarray],
                       root_position: np.ndarray | tuple[float, float, float] | None = None) -> dict[str, np.ndarray]:
    """Proximal-joint position (m, world frame) of every segment of ``model``.

    ``root_position`` defaults to ``(0, 0, model.root_height)``.  A segment missing from
    ``q_segments`` takes its parent's orientation (the root: identity).  Arrays broadcast over
    their leading axes, so a whole recording ``(T, 4)`` per segment gives ``(T, 3)`` positions.
    A zero or non-finite quaternion makes the positions that depend on it NaN.
    """
    return _positions(plan_for(model), model, q_segments, root_position)[1]


def positions_and_angles(model: BodyModel, q_segments: dict[str, np.ndarray],
                         root_position: np.ndarray | tuple[float, float, float] | None = None, *,
                         unwrap: bool = True) -> tuple[dict[str, np.ndarray], dict[str, JointAngleSeries]]:
    """:func:`forward_kinematics` and :func:`joint_angles` of the same orientations at once
    (one normalised orientation table for both): ``(positions, angles)``, the same numbers."""
    plan = plan_for(model)
    table, positions = _positions(plan, model, q_segments, root_position)
    lead = _lead(model, q_segments)

    def angle_table():  # the root position may have widened the positions' table
        return table if table.shape[:-2] == lead else _orientations(plan, q_segments, lead)
    return positions, _angle_series(plan, q_segments, angle_table, unwrap)


def _lead(model: BodyModel, q_segments: dict[str, np.ndarray], *extra: tuple[int, ...]) -> tuple[int, ...]:
    """The broadcast leading shape of the model's orientations in ``q_segments`` (and ``extra``)."""
    return np.broadcast_shapes(*[np.shape(v)[:-1] for k, v in q_segments.items() if k in model], *extra)


def _orientations(plan: KinematicsPlan, q_segments: dict[str, np.ndarray], lead: tuple[int, ...]) -> np.ndarray:
    """``(*lead, S, 4)`` unit orientations in ``plan.order``; a missing segment takes its parent's
    (the root: identity), through :meth:`KinematicsPlan.fill_missing`."""
    known = [i for i, n in enumerate(plan.order) if n in q_segments]
    table = np.empty(tuple(lead) + (len(plan.order), 4))
    for i in known:
        table[..., i, :] = np.asarray(q_segments[plan.order[i]], dtype=float)
    table[..., known, :] = unit_or_nan(table[..., known, :])
    have = np.zeros(len(plan.order), dtype=bool)
    have[known] = True
    return plan.fill_missing(table, have)


def _positions(plan: KinematicsPlan, model: BodyModel, q_segments: dict[str, np.ndarray], root_position):
    """``(orientation table, {segment: position})`` of the dict front ends."""
    root = np.asarray(plan.default_root if root_position is None else root_position, dtype=float)
    table = _orientations(plan, q_segments, _lead(model, q_segments, root.shape[:-1]))
    pos = plan.positions(table, root)
    return table, {n: pos[..., i, :] for i, n in enumerate(plan.order)}


def _angle_series(plan: KinematicsPlan, q_segments: dict[str, np.ndarray], table, unwrap: bool) -> dict[str, JointAngleSeries]:
    """The :class:`JointAngleSeries` of every joint whose two segments are in ``q_segments``;
    ``table()`` gives the orientation table (built only when some joint is there)."""
    chosen = [n for n, j in enumerate(plan.joints) if j.parent in q_segments and j.child in q_segments]
    if not chosen:
        return {}
    deg = plan.angles(table(), np.asarray(chosen, dtype=np.intp), unwrap=unwrap)
    return {plan.joints[n].name: JointAngleSeries(convention=plan.joints[n].convention, names=list(plan.joints[n].names),
                                                  degrees=deg[..., i, :])
            for i, n in enumerate(chosen)}


class KinematicsPlan:
    """One body model's index tables, for kinematics of orientation *arrays*.

    Orientations are one array ``(..., S, 4)`` of unit quaternions in :attr:`order` (``model.order``:
    parents before children), so a caller that already holds them stacked — the frame thread,
    one row per suit — pays no per-segment Python work; :func:`forward_kinematics` and
    :func:`joint_angles` are the dict front ends of the same arithmetic.
    """

    def __init__(self, model: BodyModel):
        self.model = model
        self.order = model.order
        col = {n: i for i, n in enumerate(self.order)}
        self.col = col
        rest = self.order[1:]
        self.parent_cols = np.array([col[model.segment(n).parent] for n in rest], dtype=np.intp)
        self.offsets = np.stack([model.offset_of(n) for n in rest]) if rest else np.zeros((0, 3))
        self.default_root = (0.0, 0.0, model.root_height)
        # positions summed down the tree one depth at a time: (child cols, parent cols, step rows)
        depth = {self.order[0]: 0}
        for n in rest:
            depth[n] = depth[model.segment(n).parent] + 1
        self.levels = []
        for d in range(1, max(depth.values(), default=0) + 1):
            rows = [i for i, n in enumerate(rest) if depth[n] == d]
            self.levels.append((np.array([col[rest[i]] for i in rows], dtype=np.intp),
                                self.parent_cols[rows], np.array(rows, dtype=np.intp)))
        self.joints = model_joints(model)
        self.joint_parent = np.array([col[j.parent] for j in self.joints], dtype=np.intp)
        self.joint_child = np.array([col[j.child] for j in self.joints], dtype=np.intp)
        self.signs = np.array([j.signs for j in self.joints], dtype=float).reshape(-1, 3)
        self._groups: dict[tuple[int, ...], list[tuple[str, np.ndarray]]] = {}
        # the compiled kernel's tables (skeleton/_kinematics.c); backend "numpy" forces the reference
        self.backend = "auto"
        self._parents_c = np.concatenate([[-1], self.parent_cols]).astype(np.int64)  # per segment, -1: root
        self._offsets_c = np.ascontiguousarray(np.vstack([np.zeros((1, 3)), self.offsets]))
        self._joints_c = (self.joint_parent.astype(np.int64), self.joint_child.astype(np.int64),
                          np.array([["xyz".index(c) for c in j.sequence] for j in self.joints],
                                   dtype=np.int64).reshape(-1, 3),
                          np.ascontiguousarray(self.signs))
        self._tables_c = (address(self._parents_c), address(self._offsets_c), *map(address, self._joints_c))

    def fill_missing(self, q: np.ndarray, have: np.ndarray) -> np.ndarray:
        """In place: rows of ``q`` ``(..., S, 4)`` where ``have`` (broadcast to ``(..., S)``) is
        False take their parent's orientation, the root's the identity (parents come first in
        :attr:`order`, so an inherited orientation is inherited on); returns ``q``."""
        missing = ~np.broadcast_to(have, q.shape[:-1])
        for s in np.flatnonzero(missing.reshape(-1, q.shape[-2]).any(axis=0)):
            rows = missing[..., s]
            q[..., s, :][rows] = q[..., self._parents_c[s], :][rows] if s else quat.identity()
        return q

    def positions(self, q: np.ndarray, root_position=None) -> np.ndarray:
        """Proximal-joint positions ``(..., S, 3)`` of unit orientations ``q`` ``(..., S, 4)``."""
        root = np.asarray(self.default_root if root_position is None else root_position, dtype=float)
        q = np.asarray(q, dtype=float)
        lead = np.broadcast_shapes(q.shape[:-2], root.shape[:-1])
        lib = _kernel() if self.backend != "numpy" else None
        if lib is not None:
            qc = np.ascontiguousarray(q if q.shape[:-2] == lead else np.broadcast_to(q, lead + q.shape[-2:]))
            rc = np.ascontiguousarray(root if root.ndim == 1 else np.broadcast_to(root, lead + (3,)))
            pos = np.empty(lead + (len(self.order), 3))
            lib.bodycap_kin_positions(math.prod(lead), len(self.order), address(qc),
                                      *self._tables_c[:2], address(rc),
                                      0 if root.ndim == 1 else 3, address(pos))
            return pos
        r = quat.to_matrix(q)  # (..., S, 3, 3)
        # every segment's offset rotated by its parent at once, then summed down the tree
        step = (r[..., self.parent_cols, :, :] @ self.offsets[:, :, None])[..., 0]  # (..., S-1, 3)
        pos = np.empty(lead + (len(self.order), 3))
        pos[..., 0, :] = root
        for child, parent, rows in self.levels:
            pos[..., child, :] = pos[..., parent, :] + step[..., rows, :]
        return pos

    def angles(self, q: np.ndarray, chosen: np.ndarray | None = None, *, unwrap: bool = False) -> np.ndarray:
        """Joint angles (degrees) ``(..., J, 3)`` of :attr:`joints` (or the ``chosen`` indices of
        them) from unit orientations ``q`` ``(..., S, 4)``; ``unwrap`` along axis 0 (time)."""
        every = chosen is None
        chosen = np.arange(len(self.joints)) if every else np.asarray(chosen, dtype=np.intp)
        q = np.asarray(q, dtype=float)
        lib = _kernel() if self.backend != "numpy" else None
        if lib is not None:
            qc = np.ascontiguousarray(q)
            lead = q.shape[:-2]
            deg = np.empty(lead + (len(chosen), 3))
            if every:
                tables = self._tables_c[2:]
            else:
                subset = [np.ascontiguousarray(a[chosen]) for a in self._joints_c]
                tables = tuple(map(address, subset))
            lib.bodycap_kin_angles(math.prod(lead), len(self.order), len(chosen), address(qc), *tables, address(deg))
            return unwrap_time(deg * (np.pi / 180.0)) * (180.0 / np.pi) if unwrap and deg.ndim >= 3 else deg
        parents = q[..., self.joint_parent[chosen], :]
        children = q[..., self.joint_child[chosen], :]
        r = quat.to_matrix(quat.multiply(quat.conjugate(parents), children))  # (..., J, 3, 3)
        raw = np.empty(r.shape[:-2] + (3,))
        for seq, cols in self._sequence_groups(chosen):
            raw[..., cols, :] = _tait_bryan(seq, r[..., cols, :, :])
        if unwrap and raw.ndim >= 3:  # (T, ..., J, 3): axis 0 is time
            raw = unwrap_time(raw)
        return np.degrees(raw * self.signs[chosen])

    def _sequence_groups(self, chosen: np.ndarray) -> list[tuple[str, np.ndarray]]:
        key = tuple(chosen.tolist())
        groups = self._groups.get(key)
        if groups is None:
            seqs = [self.joints[n].sequence for n in key]
            groups = [(seq, np.array([i for i, s in enumerate(seqs) if s == seq], dtype=np.intp))
                      for seq in dict.fromkeys(seqs)]
            if len(self._groups) < 256:
                self._groups[key] = groups
        return groups


_KERNEL_ABI = 1  # must equal BODYCAP_KIN_ABI in _kinematics.c


class _Kernel:
    """The compiled kinematics kernel next to this file, loaded on first use, once; when it is
    unusable the numpy path runs and one warning says why (``reason``, also :func:`kernel_status`)."""

    def __init__(self) -> None:
        self.lib = None
        self.reason = ""
        self.loaded = False

    def get(self):
        if not self.loaded:
            self.loaded = True
            self.lib, self.reason = native.load(Path(__file__).resolve().parent, "_kinematics", "bodycap_kin",
                                                _KERNEL_ABI, "compiled kinematics kernel")
            if self.lib is None:
                log.warning("skeleton kinematics run their numpy path (slower): %s", self.reason)
            else:
                i64, ptr = ctypes.c_int64, ctypes.c_void_p
                self.lib.bodycap_kin_positions.argtypes = [i64, i64, ptr, ptr, ptr, ptr, i64, ptr]
                self.lib.bodycap_kin_positions.restype = None
                self.lib.bodycap_kin_angles.argtypes = [i64, i64, i64, ptr, ptr, ptr, ptr, ptr, ptr]
                self.lib.bodycap_kin_angles.restype = None
        return self.lib


_kernel_loader = _Kernel()


def _kernel():
    return _kernel_loader.get()


def kernel_status() -> tuple[bool, str]:
    """``(available, reason)`` of the compiled kinematics kernel (reason empty when available)."""
    lib = _kernel_loader.get()
    return lib is not None, "" if lib is not None else _kernel_loader.reason


_PLANS: dict[int, KinematicsPlan] = {}


def plan_for(model: BodyModel) -> KinematicsPlan:
    """The (cached) :class:`KinematicsPlan` of ``model``."""
    plan = _PLANS.get(id(model))
    if plan is None or plan.model is not model:
        if len(_PLANS) >= 64:
            _PLANS.clear()
        plan = _PLANS[id(model)] = KinematicsPlan(model)
    return plan


def distal_positions(model: BodyModel, q_segments: dict[str, np.ndarray],
                     positions: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Distal end of every segment (``proximal + R · length · axis``), from FK positions."""
    out = {}
    orient: dict[str, np.ndarray] = {}
    for name in model.order:
        seg = model.segment(name)
        q = q_segments.get(name)
        if q is None:
            q = orient.get(seg.parent) if seg.parent else quat.identity(positions[name].shape[:-1])
        orient[name] = unit_or_nan(q)
        out[name] = positions[name] + quat.rotate(orient[name], seg.length * np.asarray(seg.axis))
    return out
