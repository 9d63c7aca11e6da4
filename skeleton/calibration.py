"""Sensor-to-segment calibration (N-pose, T-pose) and heading reset.

Convention (docs/skeleton.md): a sensor's estimate ``q_sensor`` rotates sensor-frame vectors
into the earth frame (ENU).  The mounting rotation ``q_mount`` rotates segment-frame vectors into
the sensor frame, so the segment orientation in the earth frame is
``q_segment_earth = q_sensor ⊗ q_mount``.  A calibration also holds one common heading
``q_heading`` (a rotation about the vertical by ``heading_deg``); the segment orientation in the
body heading frame (x = the subject's forward at calibration, z up) is
``q_segment = q_heading* ⊗ q_sensor ⊗ q_mount`` — what :meth:`Calibration.apply` returns by
default.

Calibrating from a window in which the subject holds a known pose: every segment then has the
pose orientation ``q_heading ⊗ P_pose(segment)`` (``P`` is the identity for every segment in
the N-pose; the arms are raised sideways in the T-pose), which fixes ``q_mount``.  The heading
comes from one sensor worn with a known face direction (the pelvis sensor's +z axis out of the
back: ``Segment.sensor_normal``).  A calibration is refused, with a reason a user can act on,
when a sensor is missing, the data are not finite, or the subject moves.

Pure numpy; this module must never import the server or the API.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from estimators import quaternion as quat
from skeleton.model import BodyModel
from skeleton.rotations import axis_rotation, mean_quaternion, tilt_angle, unit_or_nan, yaw_of_direction, yaw_quaternion

POSES = ("n-pose", "t-pose")
DEFAULT_MAX_STILLNESS_DPS = 10.0
DEFAULT_MAX_TILT_SPREAD_DEG = 5.0
DEFAULT_MIN_SAMPLES = 10
MIN_HORIZONTAL = 0.5  # |horizontal part| of a unit vector below this (within 30° of vertical) gives no heading


class CalibrationError(ValueError):
    """Calibration refused or invalid; ``str(err)`` is a reason the user can act on."""


def pose_orientation(pose: str, segment: str) -> np.ndarray:
    """``P_pose(segment)``: the segment frame relative to the heading frame in the pose.

    N-pose: identity for every segment (standing, arms hanging, palms facing the thighs).
    T-pose: the arms (``upper_arm_*``, ``forearm_*``, ``hand_*``) are raised sideways to the
    horizontal, palms down — a rotation of +90° about x for the left side, −90° for the right.
    """
    pose = _check_pose(pose)
    if pose == "t-pose" and segment.rsplit("_", 1)[0] in ("upper_arm", "forearm", "hand"):
        if segment.endswith("_l"):
            return axis_rotation(0, math.pi / 2)
        if segment.endswith("_r"):
            return axis_rotation(0, -math.pi / 2)
    return quat.identity()


def _check_pose(pose: str) -> str:
    p = str(pose).strip().lower().replace("_", "-")
    if p not in POSES:
        raise CalibrationError(f"unknown calibration pose {pose!r}; use 'n-pose' or 't-pose'")
    return p


def _as_array(data: Any, width: int, what: str, segment: str) -> np.ndarray:
    try:
        a = np.asarray(data, dtype=float)
    except (TypeError, ValueError):
        raise CalibrationError(f"{what} of segment {segment!r} are not numbers") from None
    if a.ndim == 1 and a.shape[0] == width:
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] != width or a.shape[0] == 0:
        raise CalibrationError(f"{what} of segment {segment!r} must have shape (N, {width}), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise CalibrationError(f"{what} of segment {segment!r} contain NaN or inf; check that sensor")
    return a


@dataclass(frozen=True)
class Calibration:
    """Mounting rotations of every segment's sensor plus one common heading: a value.

    ``quality[segment] = (residual_tilt_deg, stillness_dps)``: the RMS tilt of the sensor
    about its window mean, and the mean gyroscope norm over the window.
    """

    pose: str
    model: str
    heading_segment: str
    heading_deg: float
    mounts: dict[str, np.ndarray]
    quality: dict[str, tuple[float, float]] = field(default_factory=dict)

    @property
    def segments(self) -> set[str]:
        return set(self.mounts)

    @property
    def q_heading(self) -> np.ndarray:
        return yaw_quaternion(math.radians(self.heading_deg))

    def apply(self, segment: str, q_sensor: np.ndarray, frame: Literal["heading", "earth"] = "heading") -> np.ndarray:
        """Segment orientation from sensor orientation(s) ``(..., 4)``.

        ``frame="heading"`` (default): ``q_heading* ⊗ q_sensor ⊗ q_mount`` (body heading frame);
        ``frame="earth"``: ``q_sensor ⊗ q_mount``.  A zero or non-finite ``q_sensor`` gives NaN.
        """
        try:
            mount = self.mounts[segment]
        except KeyError:
            raise CalibrationError(f"segment {segment!r} is not calibrated (calibrated: {', '.join(sorted(self.mounts))})") from None
        q = quat.multiply(np.asarray(q_sensor, dtype=float), mount)
        if frame == "heading":
            q = quat.multiply(quat.conjugate(self.q_heading), q)
        elif frame != "earth":
            raise ValueError(f"frame must be 'heading' or 'earth', got {frame!r}")
        return unit_or_nan(q)

    def apply_all(self, sensor_quats: dict[str, np.ndarray], frame: Literal["heading", "earth"] = "heading") -> dict[str, np.ndarray]:
        """:meth:`apply` for every calibrated segment present in ``sensor_quats``."""
        return {s: self.apply(s, q, frame) for s, q in sensor_quats.items() if s in self.mounts}

    def apply_stacked(self, segments: list[str], q_sensor: np.ndarray,
                      frame: Literal["heading", "earth"] = "heading") -> np.ndarray:
        """:meth:`apply` of many segments at once: ``q_sensor`` ``(..., S, 4)`` with column ``k``
        the sensor orientations of ``segments[k]`` (every one calibrated) → ``(..., S, 4)``, the
        numbers of :meth:`apply` to rounding (1e-15).

        ``q ↦ h* ⊗ q ⊗ m`` is linear in ``q``: one 4×4 matrix per segment (:meth:`apply`'s
        product on the basis quaternions) applied to every row, then normalised as there.
        """
        missing = [s for s in segments if s not in self.mounts]
        if missing:
            raise CalibrationError(f"segments {', '.join(missing)} are not calibrated (calibrated: {', '.join(sorted(self.mounts))})")
        if frame not in ("heading", "earth"):
            raise ValueError(f"frame must be 'heading' or 'earth', got {frame!r}")
        q = np.asarray(q_sensor, dtype=float)
        basis = np.eye(4)
        maps = []
        for s in segments:  # column j of a map: the product of the basis quaternion e_j
            cols = quat.multiply(basis, self.mounts[s])
            if frame == "heading":
                cols = quat.multiply(quat.conjugate(self.q_heading), cols)
            maps.append(cols.T)
        m = np.stack(maps) if maps else np.zeros((0, 4, 4))   # (S, 4, 4)
        out = np.empty(np.broadcast_shapes(q.shape, (len(segments), 4)))
        for i in range(4):
            out[..., i] = (m[:, i, 0] * q[..., 0] + m[:, i, 1] * q[..., 1]) + (m[:, i, 2] * q[..., 2] + m[:, i, 3] * q[..., 3])
        return unit_or_nan(out)

    def heading_reset(self, sensor_quats: dict[str, np.ndarray]) -> "Calibration":
        """A calibration with the same mounts whose heading is the current forward direction
        (x axis) of the heading segment, from a short window of its sensor orientations."""
        seg = self.heading_segment
        if seg not in sensor_quats:
            raise CalibrationError(f"heading reset needs the sensor of segment {seg!r}; it sent no data")
        q = _as_array(sensor_quats[seg], 4, "sensor orientations", seg)
        q_seg = quat.multiply(mean_quaternion(quat.normalize(q)), self.mounts[seg])
        forward = quat.rotate(q_seg, np.array([1.0, 0.0, 0.0]))
        if math.hypot(forward[0], forward[1]) < MIN_HORIZONTAL:
            raise CalibrationError(
                f"heading reset refused: the {seg} points its forward axis within 30° of vertical; stand upright and retry")
        return Calibration(self.pose, self.model, seg, math.degrees(float(yaw_of_direction(forward))),
                           dict(self.mounts), dict(self.quality))

    # --- serialisation ------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {
            "format": "bodycap.calibration",
            "version": 1,
            "pose": self.pose,
            "model": self.model,
            "heading_segment": self.heading_segment,
            "heading_deg": self.heading_deg,
            "mounts": {s: [float(c) for c in q] for s, q in self.mounts.items()},
            "quality": {s: {"residual_tilt_deg": t, "stillness_dps": g} for s, (t, g) in self.quality.items()},
        }

    @classmethod
    def from_dict(cls, d: Any) -> "Calibration":
        try:
            doc = _CalibrationDoc.model_validate(d)
        except ValidationError as err:
            problems = "; ".join(f"{'.'.join(str(p) for p in e['loc']) or 'document'}: {e['msg']}" for e in err.errors())
            raise CalibrationError(f"invalid calibration document: {problems}") from None
        mounts = {}
        for s, q in doc.mounts.items():
            n = math.sqrt(sum(c * c for c in q))
            if abs(n - 1.0) > 1e-3:
                raise CalibrationError(f"invalid calibration document: mounts.{s} is not a unit quaternion (norm {n:.4f})")
            mounts[s] = np.asarray(q, dtype=float) / n
        if doc.heading_segment not in mounts:
            raise CalibrationError(f"invalid calibration document: heading_segment {doc.heading_segment!r} has no mount")
        quality = {s: (q.residual_tilt_deg, q.stillness_dps) for s, q in doc.quality.items()}
        return cls(doc.pose, doc.model, doc.heading_segment, doc.heading_deg, mounts, quality)


class _Quality(BaseModel):
    model_config = ConfigDict(extra="forbid")
    residual_tilt_deg: float = Field(ge=0.0, allow_inf_nan=False)
    stillness_dps: float = Field(ge=0.0, allow_inf_nan=False)


class _CalibrationDoc(BaseModel):
    model_config = ConfigDict(extra="forbid")
    format: Literal["bodycap.calibration"]
    version: Literal[1]
    pose: Literal["n-pose", "t-pose"]
    model: str
    heading_segment: str
    heading_deg: float = Field(allow_inf_nan=False)
    mounts: dict[str, tuple[float, float, float, float]] = Field(min_length=1)
    quality: dict[str, _Quality] = Field(default_factory=dict)


def calibrate(model: BodyModel, pose: str, sensor_quats: dict[str, np.ndarray], gyr: dict[str, np.ndarray], *,
              max_stillness_dps: float = DEFAULT_MAX_STILLNESS_DPS,
              max_tilt_spread_deg: float = DEFAULT_MAX_TILT_SPREAD_DEG,
              min_samples: int = DEFAULT_MIN_SAMPLES,
              heading_deg: float | None = None) -> Calibration:
    """Calibrate every segment of ``model`` from a window (≈ 2 s) of a held pose.

    ``sensor_quats[segment]``: (N, 4) sensor-to-earth estimates; ``gyr[segment]``: (M, 3) rad/s
    over the same window.  Every segment of the model needs both; sensors of segments the model
    does not have are ignored (they get no mount).  ``heading_deg`` overrides the heading taken from the heading
    segment's sensor (the subject's forward direction, degrees counter-clockwise from east).
    Raises :class:`CalibrationError` naming what is wrong and what to do.
    """
    pose = _check_pose(pose)
    names = list(model.order)
    missing = [s for s in names if s not in sensor_quats or s not in gyr]
    if missing:
        raise CalibrationError(
            f"calibration refused: no data from the sensor of {', '.join(missing)}; "
            f"body model {model.name!r} needs a sensor on each of its {len(names)} segments")
    # sensors of segments the body model does not have are not calibrated (and not an error)

    means: dict[str, np.ndarray] = {}
    quality: dict[str, tuple[float, float]] = {}
    moving: list[str] = []
    short: list[str] = []
    for s in names:
        q = quat.normalize(_as_array(sensor_quats[s], 4, "sensor orientations", s))
        g = _as_array(gyr[s], 3, "gyroscope samples", s)
        if len(q) < min_samples or len(g) < min_samples:
            short.append(f"{s} ({min(len(q), len(g))})")
            continue
        mean = mean_quaternion(q)
        tilt = float(np.degrees(np.sqrt(np.mean(tilt_angle(q, mean) ** 2))))
        still = float(np.degrees(np.mean(np.linalg.norm(g, axis=1))))
        means[s] = mean
        quality[s] = (tilt, still)
        if still > max_stillness_dps or tilt > max_tilt_spread_deg:
            moving.append(f"{s} ({still:.1f} °/s, tilt spread {tilt:.1f}°)")
    if short:
        raise CalibrationError(
            f"calibration refused: too few samples from {', '.join(short)}; need at least {min_samples} "
            f"(hold the pose for about 2 s)")
    if moving:
        raise CalibrationError(
            f"calibration refused: the subject is moving — {', '.join(moving)} "
            f"(limits {max_stillness_dps:g} °/s mean gyroscope norm, {max_tilt_spread_deg:g}° tilt spread); "
            f"hold the {pose} still for about 2 s and retry")

    head = model.heading_segment()
    if heading_deg is None:
        if head.sensor_normal is None:
            raise CalibrationError(
                f"calibration refused: body model {model.name!r} does not say how the {head.name} sensor is worn "
                f"(sensor_normal); add it to the model or pass heading_deg")
        d = quat.rotate(pose_orientation(pose, head.name), np.asarray(head.sensor_normal))
        e = quat.rotate(means[head.name], np.array([0.0, 0.0, 1.0]))
        if math.hypot(d[0], d[1]) < MIN_HORIZONTAL:
            raise CalibrationError(
                f"calibration refused: the {head.name} sensor_normal of body model {model.name!r} is near vertical "
                f"in the {pose}; it gives no heading (pass heading_deg)")
        if math.hypot(e[0], e[1]) < MIN_HORIZONTAL:
            raise CalibrationError(
                f"calibration refused: the {head.name} sensor's z axis is within 30° of vertical, so it gives no heading; "
                f"wear it flat on the body with its z axis pointing out of the skin and retry")
        heading = float(yaw_of_direction(e) - yaw_of_direction(d))
    else:
        if not math.isfinite(float(heading_deg)):
            raise CalibrationError(f"heading_deg must be finite, got {heading_deg!r}")
        heading = math.radians(float(heading_deg))
    heading = math.atan2(math.sin(heading), math.cos(heading))
    q_h = yaw_quaternion(heading)
    mounts = {
        s: quat.normalize(quat.multiply(quat.conjugate(means[s]), quat.multiply(q_h, pose_orientation(pose, s))))
        for s in names
    }
    return Calibration(pose, model.name, head.name, math.degrees(heading), mounts, quality)
