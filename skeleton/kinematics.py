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

from dataclasses import dataclass

import numpy as np

from estimators import quaternion as quat
from skeleton.model import BodyModel
from skeleton.rotations import from_sequence, unit_or_nan, unwrap_time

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


def joint_rotation(joint: Joint, anatomical_rad: np.ndarray) -> np.ndarray:
    """Relative rotation ``q_parent* ⊗ q_child`` that has the given anatomical angles (rad)."""
    return from_sequence(joint.sequence, np.asarray(anatomical_rad, dtype=float) * np.asarray(joint.signs))


def _tait_bryan(seq: str, r: np.ndarray) -> np.ndarray:
    """Intrinsic angles (rad) of rotation matrices ``(..., 3, 3)`` — as :func:`to_sequence`."""
    i, j, k = ("xyz".index(c) for c in seq)
    sgn = 1.0 if (j - i) % 3 == 1 else -1.0
    middle = np.arcsin(np.clip(sgn * r[..., i, k], -1.0, 1.0))
    first = np.arctan2(-sgn * r[..., j, k], r[..., k, k])
    third = np.arctan2(-sgn * r[..., i, j], r[..., i, i])
    return np.stack([first, middle, third], axis=-1)


def _unit_stack(q_segments: dict[str, np.ndarray], names: list[str]) -> np.ndarray:
    """``unit_or_nan`` of the named orientations stacked on axis -2: ``(..., len(names), 4)``.

    One normalisation for all segments (same arithmetic per row as one call per segment);
    inputs of different (broadcastable) leading shapes are broadcast first.
    """
    arrays = [np.asarray(q_segments[n], dtype=float) for n in names]
    shape = arrays[0].shape
    if any(a.shape != shape for a in arrays):
        arrays = np.broadcast_arrays(*arrays)
    return unit_or_nan(np.stack(arrays, axis=-2))


def joint_angles(model: BodyModel, q_segments: dict[str, np.ndarray], *, unwrap: bool = True) -> dict[str, JointAngleSeries]:
    """Angles (degrees) of every joint of ``model`` whose two segments are in ``q_segments``.

    With ``unwrap`` (default) the first and third angles are made continuous along axis 0
    (time), so a movement through ±180° gives no jump.  A zero or non-finite quaternion gives
    NaN angles for its joints (never a silent zero).  All joints are computed together (one
    normalisation of every segment, one relative rotation and one matrix per joint, stacked).
    """
    joints = [j for j in model_joints(model) if j.parent in q_segments and j.child in q_segments]
    if not joints:
        return {}
    used = list(dict.fromkeys([j.parent for j in joints] + [j.child for j in joints]))
    col = {n: i for i, n in enumerate(used)}
    unit = _unit_stack(q_segments, used)  # (..., U, 4)
    parents = unit[..., [col[j.parent] for j in joints], :]
    children = unit[..., [col[j.child] for j in joints], :]
    r = quat.to_matrix(quat.multiply(quat.conjugate(parents), children))  # (..., J, 3, 3)
    raw = np.empty(r.shape[:-2] + (3,))
    for seq in {j.sequence for j in joints}:
        cols = [n for n, j in enumerate(joints) if j.sequence == seq]
        raw[..., cols, :] = _tait_bryan(seq, r[..., cols, :, :])
    if unwrap and raw.ndim >= 3:  # (T, ..., J, 3): axis 0 is time
        raw = unwrap_time(raw)
    deg = np.degrees(raw * np.array([j.signs for j in joints]))
    return {j.name: JointAngleSeries(convention=j.convention, names=list(j.names), degrees=deg[..., n, :])
            for n, j in enumerate(joints)}


def _orientations(model: BodyModel, q_segments: dict[str, np.ndarray], lead: tuple[int, ...],
                  order: tuple[str, ...]) -> np.ndarray:
    """``(..., S, 4)`` orientations in ``order``; a missing segment takes its parent's (the
    root: identity)."""
    known = [n for n in order if n in q_segments]
    source: dict[str, int] = {}
    for name in order:  # index into [known..., identity]
        parent = model.segment(name).parent
        source[name] = known.index(name) if name in q_segments else (source[parent] if parent else len(known))
    rows = [np.asarray(q_segments[n], dtype=float) for n in known]
    if any(r.shape != lead + (4,) for r in rows):
        rows = [np.broadcast_to(r, lead + (4,)) for r in rows]
    rows.append(quat.identity(lead))
    table = np.stack(rows, axis=-2)
    table[..., :len(known), :] = unit_or_nan(table[..., :len(known), :])
    return table[..., [source[n] for n in order], :]


def forward_kinematics(model: BodyModel, q_segments: dict[str, np.ndarray],
                       root_position: np.ndarray | tuple[float, float, float] | None = None) -> dict[str, np.ndarray]:
    """Proximal-joint position (m, world frame) of every segment of ``model``.

    ``root_position`` defaults to ``(0, 0, model.root_height)``.  A segment missing from
    ``q_segments`` takes its parent's orientation (the root: identity).  Arrays broadcast over
    their leading axes, so a whole recording ``(T, 4)`` per segment gives ``(T, 3)`` positions.
    A zero or non-finite quaternion makes the positions that depend on it NaN.
    """
    if root_position is None:
        root_position = (0.0, 0.0, model.root_height)
    root_position = np.asarray(root_position, dtype=float)
    shapes = [np.shape(v)[:-1] for k, v in q_segments.items() if k in model]
    lead = np.broadcast_shapes(*shapes, root_position.shape[:-1])
    order = model.order
    r = quat.to_matrix(_orientations(model, q_segments, lead, order))  # (..., S, 3, 3)
    col = {n: i for i, n in enumerate(order)}
    rest = order[1:]
    # every segment's offset rotated by its parent at once, then summed down the tree
    pcols = [col[model.segment(n).parent] for n in rest]
    offsets = np.stack([model.offset_of(n) for n in rest]) if rest else np.zeros((0, 3))
    step = (r[..., pcols, :, :] @ offsets[:, :, None])[..., 0]  # (..., S-1, 3)
    pos: dict[str, np.ndarray] = {model.root.name: np.broadcast_to(root_position, lead + (3,)).copy()}
    for i, name in enumerate(rest):
        pos[name] = pos[model.segment(name).parent] + step[..., i, :]
    return {n: pos[n] for n in order}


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
