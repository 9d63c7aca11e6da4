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
from skeleton.rotations import from_sequence, to_sequence, unit_or_nan, unwrap_time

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


def joint_angles(model: BodyModel, q_segments: dict[str, np.ndarray], *, unwrap: bool = True) -> dict[str, JointAngleSeries]:
    """Angles (degrees) of every joint of ``model`` whose two segments are in ``q_segments``.

    With ``unwrap`` (default) the first and third angles are made continuous along axis 0
    (time), so a movement through ±180° gives no jump.  A zero or non-finite quaternion gives
    NaN angles for its joints (never a silent zero).
    """
    out: dict[str, JointAngleSeries] = {}
    for j in model_joints(model):
        if j.parent not in q_segments or j.child not in q_segments:
            continue
        qp = unit_or_nan(q_segments[j.parent])
        qc = unit_or_nan(q_segments[j.child])
        raw = to_sequence(j.sequence, quat.multiply(quat.conjugate(qp), qc))
        if unwrap:
            raw = unwrap_time(raw)
        deg = np.degrees(raw * np.asarray(j.signs))
        out[j.name] = JointAngleSeries(convention=j.convention, names=list(j.names), degrees=deg)
    return out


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
    known = {k: unit_or_nan(v) for k, v in q_segments.items() if k in model}
    shapes = [v.shape[:-1] for v in known.values()]
    lead = np.broadcast_shapes(*shapes, np.shape(root_position)[:-1]) if shapes else np.shape(root_position)[:-1]
    orient: dict[str, np.ndarray] = {}
    pos: dict[str, np.ndarray] = {}
    for name in model.order:
        seg = model.segment(name)
        if seg.parent is None:
            orient[name] = known.get(name, quat.identity(lead))
            pos[name] = np.broadcast_to(np.asarray(root_position, dtype=float), lead + (3,)).copy()
        else:
            orient[name] = known.get(name, orient[seg.parent])
            pos[name] = pos[seg.parent] + quat.rotate(orient[seg.parent], model.offset_of(name))
    return pos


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
