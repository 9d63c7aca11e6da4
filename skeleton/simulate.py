"""A simulated IMU suit: known segment motions seen through randomly mounted sensors.

The subject first stands still in the N-pose (or, with ``start_pose="t-pose"``, the T-pose)
for ``n_pose_s`` seconds, then blends (over one second) into a periodic motion — ``walk``
(gait), ``run``, ``arm-swing``, ``squat``, ``still``, ``cmj`` (countermovement jumps) or
``drop-jump`` (drop jumps off a box) — that goes on forever.  Joint motions are scripted as short Fourier series of the anatomical joint
angles of :data:`skeleton.kinematics.JOINTS`, so the truth is exact and in the same
conventions as :func:`skeleton.joint_angles`.

Each segment wears one sensor with a random mounting rotation ``q_mount`` (``q_segment =
q_sensor ⊗ q_mount``); the heading segment's sensor (pelvis) is worn as documented — its +z axis
along the model's ``sensor_normal``, random rotation about it — so a calibration can take the
heading from it.  From the true motion:

- gyroscope: angular velocity of the sensor in its own frame, from the orientation derivative;
- accelerometer: ``R_sᵀ (a + [0, 0, g])``, ``a`` the linear acceleration of the sensor's
  position (an accelerometer at rest reads +g along its up axis; ``estimators.frames.GRAVITY``);
- magnetometer: ``R_sᵀ m`` of an undisturbed earth field ``m`` (``estimators.frames.EARTH_FIELD_UT``,
  ``[0, 20, −40]`` µT, ENU);
- with ``noise=True``: white noise on every channel and a constant gyroscope bias per sensor.

:class:`SuitSimulator` streams: ``read(n)`` continues seamlessly from the previous call, and the
samples do not depend on how a recording is cut into reads.  A read is vectorised over samples
and segments (the IMU node runs it live at 100 Hz for 15 segments).

Walking: a body with both full legs walks with planted feet (two-link inverse kinematics, the
stance ankle fixed on the ground, a nearly straight stance knee, ~55° swing peak); ``speed_m_s``
and ``cadence_spm`` set the walk (default 0.495 × height m/s at 108 steps/min).  Ground truth:
:meth:`SuitSimulator.pelvis_position`, :meth:`SuitSimulator.gait_events` (initial contact and
toe-off per foot), :attr:`SuitSimulator.stride_length_m`, ``speed_m_s``, ``cadence_spm``.

Running (``run``): the same planted-foot inverse kinematics with a flight phase in every step
(see :meth:`SuitSimulator._setup_run`); default 3 m/s (× height / 1.75 m) at 170 steps/min,
knee ≈ 27° at contact, ≈ 42° at mid-stance, ≈ 26° at toe-off and ≈ 105° at its swing peak.
Jumps: ``cmj`` and ``drop-jump`` (``box_height_m``, ``contact_time_s``, ``jump_height_m``) with
their true events in :meth:`SuitSimulator.jump_events`.

This module must never import the server or the API (the IMU node in ``clients/`` reuses it).

Long file: one job — the simulated suit — whose motion geometry (walking, running and jumping
foot paths and pelvis heights, leg inverse kinematics) and streaming (tabulated steady motion)
share the motion state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from estimators import quaternion as quat
from estimators.frames import EARTH_FIELD_UT, GRAVITY
from skeleton.kinematics import JOINT_OF_CHILD
from skeleton.model import BodyModel
from skeleton.rotations import AXES, yaw_quaternion

MOTIONS = ("walk", "run", "arm-swing", "squat", "still", "cmj", "drop-jump")
CMJ_PERIOD_S = 4.0  # a countermovement jump every 4 s: stand, dip and push, fly, land, stand
CMJ_STAND_S, CMJ_PUSH_S, CMJ_LAND_S = 1.0, 0.8, 1.2
CMJ_LAND_TAU_S = 0.1  # landing: the downward velocity dies away as τ·e^(−τ/T) (peak ≈ 5 g at 0.3 m)
CMJ_TAKEOFF_DROP_M = 0.03  # the pelvis leaves the ground this far below standing (knees not locked)
CMJ_FOOT_LAG_S = 0.02  # the feet leave (and meet) the ground smoothly over this time, lagging the pelvis
RUN_CONTACT_M = 0.54  # running: the body travels this far over each stance foot (0.18 s at 3 m/s) ...
RUN_MIN_CONTACT_S = 0.18  # ... but a contact lasts at least this long; the rest of the step is flight
RUN_FORCE = (1.0, 1.0, 0.6)  # running: stance force profile, an odd sine series peaking at loading and push-off
RUN_STANCE_REACH = 0.975  # running: the stance leg's longest hip-ankle distance, share of its reach
RUN_SWING_REACH = 0.985  # running: the swing foot target is drawn in to within this share of the reach ...
RUN_REACH_SOFT_M = 0.01  # ... by a smooth limit this wide (m) ...
RUN_PULL_RAMP = 0.06  # ... that fades in after toe-off and out before contact over this share of the swing
RUN_FLOOR_RAMP = 0.02  # running: the swing knee's floor fades in after toe-off and out before contact over this share
RUN_SWING_LIFT = 0.40  # running: peak heel lift of the swing foot, per m of leg length
RUN_PELVIC_DROP_DEG = 10.0  # running: pelvic list at mid-stance, the swing side down (0 at contact and toe-off)
RUN_PELVIC_TURN_DEG = 3.0  # running: pelvic rotation, the stance hip this far forward at contact, back at toe-off
DROP_PERIOD_S = 6.0  # a drop jump every 6 s: step up on the box, stand, drop, contact, rebound, land
DROP_RISE_S, DROP_STAND_S = 1.5, 1.0
RAMP_S = 1.0  # blend from the N-pose into the motion
DIFF_H = 1e-3  # s, central differences for angular velocity and acceleration
SENSOR_SURFACE_M = 0.04  # sensor position: this far out of the segment axis
MAX_TABLE = 5000
HIP_HARMONICS = 8  # walking: the pelvis height is a Fourier series of the stride phase
SWING_RELEASE_M = 0.5  # walking: how far (m) mid-swing releases a leg from holding the hips up  # samples: longest exact repeat of a steady motion that is tabulated


@dataclass(frozen=True)
class SensorNoise:
    """White-noise standard deviations per axis and the spread of the constant gyro bias."""

    gyr_rad_s: float = 0.003
    acc_m_s2: float = 0.03
    mag_ut: float = 0.3
    gyr_bias_rad_s: float = 0.005


@dataclass(frozen=True)
class SensorChunk:
    """Samples of one sensor: ``t`` (n,) s; ``gyr`` rad/s, ``acc`` m/s², ``mag`` µT (n, 3), sensor
    frame; ``q_sensor`` and ``q_segment`` (n, 4): the true sensor- and segment-to-earth rotations."""

    t: np.ndarray
    gyr: np.ndarray
    acc: np.ndarray
    mag: np.ndarray
    q_sensor: np.ndarray
    q_segment: np.ndarray


# --- motion scripts --------------------------------------------------------------------------
# Per joint kind: angle name -> (mean°, [(harmonic, amplitude°, phase°), ...]); angle(φ) =
# mean + Σ A·sin(h·φ + phase), φ = 2π f τ (+π for the right side when the motion alternates).
# "pelvis" holds the root's intrinsic y, x, z angles (°) relative to the subject's heading.
# While walking, a body with both full legs takes its leg angles from the planted-feet inverse
# kinematics instead (SuitSimulator._leg_ik); the hip/knee/ankle series serve other bodies.
Spec = dict[str, tuple[float, list[tuple[int, float, float]]]]

_WALK: dict[str, Spec] = {
    "pelvis": {"y": (0.0, [(2, 2.0, 0.0)]), "x": (0.0, [(1, 3.0, 0.0)]), "z": (0.0, [(1, 5.0, 90.0)])},
    "hip": {"flexion": (10.0, [(1, 22.0, 90.0)]), "adduction": (0.0, [(1, 4.0, 0.0)]),
            "internal_rotation": (0.0, [(1, 3.0, 45.0)])},
    "knee": {"flexion": (22.1, [(1, 20.1, -176.0), (2, 15.9, -65.0), (3, 3.4, -7.0)]),
             "adduction": (0.0, [(1, 2.0, 0.0)]), "internal_rotation": (0.0, [(1, 4.0, 30.0)])},
    "ankle": {"dorsiflexion": (0.5, [(1, 5.0, -21.0), (2, 6.4, 157.0), (3, 3.2, -78.0)]),
              "inversion": (0.0, [(1, 3.0, 0.0)]), "internal_rotation": (0.0, [(1, 2.0, 0.0)])},
    "trunk": {"flexion": (3.0, [(2, 1.0, 0.0)]), "lateral_bending": (0.0, [(1, 2.0, 0.0)]),
              "axial_rotation": (0.0, [(1, 5.0, -90.0)])},
    "neck": {"flexion": (-3.0, [(2, 1.0, 0.0)]), "axial_rotation": (0.0, [(1, 3.0, 90.0)])},
    "shoulder": {"abduction": (6.0, [(2, 1.0, 0.0)]), "flexion": (0.0, [(1, 15.0, -90.0)]),
                 "internal_rotation": (10.0, [])},
    "elbow": {"flexion": (20.0, [(1, 10.0, -90.0)]), "pronation": (30.0, [])},
    "wrist": {"flexion": (5.0, [(1, 3.0, -90.0)])},
}
_RUN: dict[str, Spec] = {
    "pelvis": {"y": (8.0, [(2, 2.0, 0.0)]), "x": (0.0, [(1, 2.0, 0.0)]), "z": (0.0, [(1, 3.0, 90.0)])},
    "trunk": {"flexion": (5.0, [(2, 2.0, 0.0)]), "axial_rotation": (0.0, [(1, 8.0, -90.0)])},
    "neck": {"flexion": (-8.0, [(2, 1.0, 0.0)])},
    "shoulder": {"abduction": (10.0, []), "flexion": (5.0, [(1, 30.0, -90.0)]), "internal_rotation": (20.0, [])},
    "elbow": {"flexion": (85.0, [(1, 10.0, -90.0)]), "pronation": (40.0, [])},
    "wrist": {"flexion": (5.0, [])},
}
_ARM_SWING: dict[str, Spec] = {
    "trunk": {"axial_rotation": (0.0, [(1, 5.0, 0.0)])},
    "shoulder": {"abduction": (10.0, [(2, 5.0, 0.0)]), "flexion": (10.0, [(1, 45.0, 0.0)]),
                 "internal_rotation": (10.0, [(1, 10.0, 30.0)])},
    "elbow": {"flexion": (50.0, [(1, 35.0, 60.0)]), "pronation": (20.0, [(1, 15.0, 0.0)])},
    "wrist": {"flexion": (0.0, [(1, 10.0, 90.0)]), "ulnar_deviation": (0.0, [(2, 5.0, 0.0)])},
}


def _squat_wave(depth: float) -> tuple[float, list[tuple[int, float, float]]]:
    """0 at φ = 0, ``depth`` at φ = π: ``depth · (1 − cos φ) / 2``."""
    return (depth / 2.0, [(1, depth / 2.0, -90.0)])


_SQUAT: dict[str, Spec] = {
    "pelvis": {"y": _squat_wave(20.0)},
    "hip": {"flexion": _squat_wave(95.0)},
    "knee": {"flexion": _squat_wave(110.0)},
    "ankle": {"dorsiflexion": _squat_wave(30.0)},
    "trunk": {"flexion": _squat_wave(25.0)},
    "neck": {"flexion": _squat_wave(-15.0)},
    "shoulder": {"flexion": _squat_wave(80.0), "abduction": (5.0, [])},
    "elbow": {"flexion": _squat_wave(10.0)},
}

# motion -> (spec, base frequency Hz, right side half a cycle later, forward speed m/s per m of height)
_MOTIONS: dict[str, tuple[dict[str, Spec], float, bool, float]] = {
    "walk": (_WALK, 0.9, True, 0.495),
    "run": (_RUN, 85.0 / 60.0, True, 3.0 / 1.75),
    "arm-swing": (_ARM_SWING, 1.0, True, 0.0),
    "squat": (_SQUAT, 0.4, False, 0.0),
    "still": ({}, 1.0, False, 0.0),
    "cmj": ({}, 1.0 / CMJ_PERIOD_S, False, 0.0),
    "drop-jump": ({}, 1.0 / DROP_PERIOD_S, False, 0.0),
}


def _envelope(tau: np.ndarray) -> np.ndarray:
    """0 before the motion, smootherstep (C²) over RAMP_S, then 1."""
    x = np.clip(tau / RAMP_S, 0.0, 1.0)
    return x * x * x * (x * (6.0 * x - 15.0) + 10.0)


def _envelope_integral(tau: np.ndarray) -> np.ndarray:
    """∫₀^τ envelope (s): how far a unit speed has carried the subject."""
    x = np.clip(tau / RAMP_S, 0.0, 1.0)
    ramp = RAMP_S * x ** 4 * (x * (x - 3.0) + 2.5)
    return np.where(tau > RAMP_S, tau - 0.5 * RAMP_S, ramp)  # same expression as the steady branch


def _rotation_table() -> np.ndarray:
    """The constant table (16 × 9) that turns the outer product ``q_j q_k`` into the rotation
    matrix of ``q``: a matrix is then one matmul."""
    basis = np.eye(4)
    rot = np.zeros((4, 4, 9))
    for j in range(4):
        for k in range(4):
            if j == k:
                rot[j, k] = quat.to_matrix(basis[j]).ravel()
            else:  # polarisation of the quadratic form, split evenly between (j, k) and (k, j)
                both = quat.to_matrix(basis[j] + basis[k]) - quat.to_matrix(basis[j]) - quat.to_matrix(basis[k])
                rot[j, k] = 0.5 * both.ravel()
    return rot.reshape(16, 9)


_ROT_TABLE = _rotation_table()


def _matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` of quaternions ``(..., 4)``, lean."""
    outer = q[..., :, None] * q[..., None, :]
    return (outer.reshape(outer.shape[:-2] + (16,)) @ _ROT_TABLE).reshape(outer.shape[:-2] + (3, 3))


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    return quat.canonical(quat.normalize(rng.standard_normal(4)))


class SuitSimulator:
    """Streams simulated sensor samples of every segment of ``model``.

    ``mounts[segment]`` is the true ``q_mount`` (``q_segment = q_sensor ⊗ q_mount``);
    ``heading_deg`` the subject's true facing direction (degrees counter-clockwise from east).
    """

    def __init__(self, model: BodyModel, motion: str = "walk", rate_hz: float = 100.0, seed: int = 0,
                 n_pose_s: float = 3.0, noise: bool = True, sensor_noise: SensorNoise = SensorNoise(),
                 earth_field_ut: tuple[float, float, float] = EARTH_FIELD_UT, start_pose: str = "n-pose",
                 speed_m_s: float | None = None, cadence_spm: float | None = None, jump_height_m: float = 0.3,
                 box_height_m: float = 0.3, contact_time_s: float = 0.25):
        if motion not in _MOTIONS:
            raise ValueError(f"unknown motion {motion!r}; choose one of {', '.join(MOTIONS)}")
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be a positive number, got {rate_hz!r}")
        if not (math.isfinite(n_pose_s) and n_pose_s >= 0):
            raise ValueError(f"n_pose_s must be ≥ 0 s, got {n_pose_s!r}")
        if start_pose not in ("n-pose", "t-pose"):
            raise ValueError(f"start_pose must be 'n-pose' or 't-pose', got {start_pose!r}")
        for label, value in (("speed_m_s", speed_m_s), ("cadence_spm", cadence_spm)):
            if value is not None and not (math.isfinite(value) and value > 0):
                raise ValueError(f"{label} must be a positive number, got {value!r}")
        self.start_pose = start_pose
        self.model = model
        self.motion = motion
        self.rate_hz = float(rate_hz)
        self.n_pose_s = float(n_pose_s)
        self.noise = bool(noise)
        self.sensor_noise = sensor_noise
        self._k = 0  # index of the next sample
        self._table: tuple[int, np.ndarray] | bool | None = None  # see _periodic_table
        self._still: np.ndarray | None = None  # the clean sample of the held starting pose
        rng = np.random.default_rng(seed)

        names = list(model.order)
        self.segments = tuple(names)
        idx = {n: i for i, n in enumerate(names)}
        s_count = len(names)
        self._parent = np.array([idx[model.segment(n).parent] if model.segment(n).parent else -1 for n in names])
        depth = np.zeros(s_count, dtype=int)
        for i, n in enumerate(names):
            if self._parent[i] >= 0:
                depth[i] = depth[self._parent[i]] + 1
        self._levels = [np.flatnonzero(depth == d) for d in range(1, depth.max() + 1)]
        self._offsets = np.stack([model.offset_of(n) for n in names])
        self._root_height = model.root_height

        # --- motion channels: 3 angles per segment (the root's are raw y, x, z angles) -----
        spec, self._freq, alternate, speed = _MOTIONS[motion]
        if motion in ("walk", "run") and cadence_spm is not None:
            self._freq = float(cadence_spm) / 120.0  # two steps per stride
        if motion == "run":
            self._speed = speed * model.height_m if speed_m_s is None else float(speed_m_s)
        else:
            self._speed = speed * model.height_m * self._freq / 0.9 if speed_m_s is None or motion != "walk" else float(speed_m_s)
        harmonics = 3
        self._mean = np.zeros((s_count, 3))
        self._amp = np.zeros((s_count, 3, harmonics))
        self._phase = np.zeros((s_count, 3, harmonics))
        self._hnum = np.zeros((s_count, 3, harmonics))
        self._shift = np.zeros(s_count)
        self._signs = np.ones((s_count, 3))
        self._start = np.zeros((s_count, 3))  # anatomical angles of the starting pose
        onehot = np.zeros((s_count, 3, 3))
        for i, n in enumerate(names):
            joint = JOINT_OF_CHILD.get(n)
            if i == 0 or joint is None or joint.parent != model.segment(n).parent:
                seq, angle_names, kind = "yxz", ("y", "x", "z"), ("pelvis" if i == 0 else None)
            else:
                seq, angle_names, kind = joint.sequence, joint.names, joint.name.rsplit("_", 1)[0] if joint.name.endswith(("_l", "_r")) else joint.name
                self._signs[i] = joint.signs
            for slot, axis in enumerate(seq):
                onehot[i, slot, AXES[axis]] = 1.0
            if alternate and n.endswith("_r"):
                self._shift[i] = math.pi
            for slot, angle_name in enumerate(angle_names):
                if start_pose == "t-pose" and kind == "shoulder" and angle_name == "abduction":
                    self._start[i, slot] = math.pi / 2  # arms raised sideways, palms down
                mean, terms = spec.get(kind, {}).get(angle_name, (0.0, [])) if kind else (0.0, [])
                self._mean[i, slot] = math.radians(mean)
                for h, (hn, amp, ph) in enumerate(terms):
                    self._hnum[i, slot, h] = hn
                    self._amp[i, slot, h] = math.radians(amp)
                    self._phase[i, slot, h] = math.radians(ph)
        self._onehot = onehot

        # --- the subject, the sensors -----------------------------------------------------
        self.heading_deg = float(rng.uniform(-180.0, 180.0))
        self._q_heading = yaw_quaternion(math.radians(self.heading_deg))
        self._forward = quat.rotate(self._q_heading, np.array([1.0, 0.0, 0.0]))
        self._left = quat.rotate(self._q_heading, np.array([0.0, 1.0, 0.0]))
        head = model.heading_segment()
        mounts = []
        for n in names:
            seg = model.segment(n)
            if n == head.name and seg.sensor_normal is not None:
                spin = quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), rng.uniform(-math.pi, math.pi))
                sensor_to_segment = quat.multiply(quat.from_two_vectors(np.array([0.0, 0.0, 1.0]), np.asarray(seg.sensor_normal)), spin)
                mounts.append(quat.canonical(quat.conjugate(sensor_to_segment)))
            else:
                mounts.append(_random_rotation(rng))
        self._mounts = np.stack(mounts)
        self._mounts_conj = quat.conjugate(self._mounts)
        self._r_mount = quat.to_matrix(self._mounts)
        self._conj_sign = np.array([1.0, -1.0, -1.0, -1.0])
        self._level_offsets = [self._offsets[level][None, :, :, None] for level in self._levels]
        self.mounts = {n: self._mounts[i].copy() for i, n in enumerate(names)}
        surface = []
        for n in names:
            seg = model.segment(n)
            out = np.asarray(seg.sensor_normal) if seg.sensor_normal is not None else (
                np.array([0.0, 1.0, 0.0]) if n.endswith("_l") else np.array([0.0, -1.0, 0.0]) if n.endswith("_r") else np.array([-1.0, 0.0, 0.0]))
            surface.append(0.5 * seg.length * np.asarray(seg.axis) + SENSOR_SURFACE_M * out)
        self._sensor_local = np.stack(surface)[:, :, None]
        self._gyr_bias = rng.normal(0.0, sensor_noise.gyr_bias_rad_s, size=(s_count, 3)) if noise else np.zeros((s_count, 3))
        self.gyr_bias = {n: self._gyr_bias[i].copy() for i, n in enumerate(names)}
        self._field = np.asarray(earth_field_ut, dtype=float)
        self._noise_rng = np.random.default_rng(rng.integers(2**63))
        self._anchor = None
        self._run_pelvis = False  # see _run_pelvis_angles
        self._legs: list = []
        if motion == "squat" and "foot_l" in idx:
            self._anchor_index = idx["foot_l"]
            _, _, pos = self._pose(np.array([0.0]), anchored=False)
            self._anchor = pos[0, self._anchor_index].copy()
        self._legs = self._leg_chains(idx) if motion in ("walk", "cmj", "run", "drop-jump") else []
        if self._legs:
            self._setup_gait()
        self.jump_height_m = float(jump_height_m) if motion in ("cmj", "drop-jump") else 0.0
        if motion in ("cmj", "drop-jump") and not (math.isfinite(jump_height_m) and 0.0 < jump_height_m < 1.0):
            raise ValueError(f"jump_height_m must be in (0, 1) m, got {jump_height_m!r}")
        self.box_height_m = float(box_height_m) if motion == "drop-jump" else 0.0
        self.contact_time_s = float(contact_time_s) if motion == "drop-jump" else 0.0
        if motion == "drop-jump":
            if not (math.isfinite(box_height_m) and 0.05 <= box_height_m <= 1.0):
                raise ValueError(f"box_height_m must be in [0.05, 1] m, got {box_height_m!r}")
            if not (math.isfinite(contact_time_s) and 0.1 <= contact_time_s <= 0.6):
                raise ValueError(f"contact_time_s must be in [0.1, 0.6] s, got {contact_time_s!r}")
        if motion == "run" and self._legs:
            self._setup_run()

    # --- walking with planted feet --------------------------------------------------------------
    def _from_n_pose(self, gait: np.ndarray, env: np.ndarray) -> np.ndarray:
        """The pelvis path blended from the N-pose's standing height into ``gait`` by ``env``
        (forward travel as in ``gait``)."""
        pelvis = gait.copy()
        stand = np.array([0.0, self._root_height])
        pelvis[:, 1:] = np.where(env[:, None] >= 1.0, gait[:, 1:], stand + env[:, None] * (gait[:, 1:] - stand))
        return pelvis

    def _leg_chains(self, idx: dict[str, int]) -> list[tuple[int, int, int, float, float]]:
        """(thigh, shank, foot, side +1 left / −1 right, phase shift) of each full leg under the root."""
        legs = []
        root = self.model.root.name
        for side, sign, shift in (("l", 1.0, 0.0), ("r", -1.0, math.pi)):
            names = (f"thigh_{side}", f"shank_{side}", f"foot_{side}")
            parents = (root, names[0], names[1])
            if all(n in idx and self.model.segment(n).parent == p for n, p in zip(names, parents)):
                legs.append((idx[names[0]], idx[names[1]], idx[names[2]], sign, shift))
        return legs if len(legs) == 2 else []

    def _setup_gait(self) -> None:
        """Gait geometry: stride, pelvis height and bob such that both legs reach the ground.

        Each ankle stays planted (foot flat) for 60 % of the stride (initial contact at stride
        fraction 0, toe-off at 0.6) and swings forward one stride length in the other 40 %; the
        pelvis travels at stride × frequency.  The hips ride as high as the legs allow: the
        pelvis height is the smooth curve (a Fourier series of the stride phase, least squares
        then lowered until it is nowhere above) under the heights that put each leg's ankle
        target at 99.5 % of its reach (a swing leg frees the hips in mid-swing), so the limiting
        stance knee stays nearly straight and the pelvis vaults over the stance foot, lowest in
        double support; thigh, shank and foot orientations follow from two-link inverse kinematics,
        so the stance foot does not slide.
        """
        m = self.model
        thigh, shank = m.segment("thigh_l"), m.segment("shank_l")
        self._l1, self._l2 = thigh.length, shank.length
        reach = self._l1 + self._l2
        self._stride = self._speed / self._freq
        self._lift = 0.05 * m.height_m  # swing-foot clearance
        self._toe_pitch = math.radians(25.0)
        hip_z = m.offset_of("thigh_l")[2]
        self._ankle_z = self._root_height + hip_z - reach  # standing ankle height
        self._hip_y = {1.0: m.offset_of("thigh_l")[1], -1.0: m.offset_of("thigh_r")[1]}
        self._reach_margin = 0.995
        phi = np.linspace(0.0, 2.0 * math.pi, 1440, endpoint=False)
        need = self._pelvis_need(phi).min(axis=0)
        basis = np.stack([np.ones_like(phi)] + [f(h * phi) for h in range(1, HIP_HARMONICS + 1) for f in (np.cos, np.sin)], axis=1)
        coef = np.linalg.lstsq(basis, need, rcond=None)[0]
        coef[0] -= max(0.0, float(np.max(basis @ coef - need)))  # never above what the legs reach
        self._hip_coef = coef

    def _pelvis_need(self, phi: np.ndarray) -> np.ndarray:
        """Per leg (L, T): the steady gait's pelvis height that puts that leg's ankle target at
        the margin of its reach, at stride phases ``phi`` (the pelvis rotation included)."""
        angles = self._mean[0] + np.sum(self._amp[0][None] * np.sin(self._hnum[0][None] * phi[:, None, None] + self._phase[0][None]), axis=-1)
        half = 0.5 * angles * self._signs[0]
        elem = np.zeros(half.shape + (4,))
        elem[..., 0] = np.cos(half)
        elem[..., 1:] = np.sin(half)[..., None] * self._onehot[0][None]
        r_root = _matrix(quat.multiply(quat.multiply(elem[:, 0], elem[:, 1]), elem[:, 2]))
        sway = 0.0085 * self.model.height_m * np.sin(phi)
        reach2 = (self._reach_margin * (self._l1 + self._l2)) ** 2
        need = []
        for thigh, _, _, sign, shift in self._legs:
            u = np.mod((phi + shift) / (2.0 * math.pi), 1.0)
            dx, lift, _ = self._foot_path(u)
            off = r_root @ self._offsets[thigh]  # hip relative to the pelvis, heading frame
            release = SWING_RELEASE_M * np.sin(math.pi * np.clip((u - 0.6) / 0.4, 0.0, 1.0)) ** 8  # a swing leg may bend
            horizontal2 = (dx - off[:, 0]) ** 2 + (self._hip_y[sign] - sway - off[:, 1]) ** 2
            need.append(self._ankle_z + lift + release + np.sqrt(np.maximum(reach2 - horizontal2, 0.0)) - off[:, 2])
        return np.stack(need)

    def _foot_path(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """At stride fractions ``u`` (0 = initial contact, 0.6 = toe-off): the ankle's forward
        position relative to the pelvis (m), its lift above the ground (m) and the foot pitch
        (rad, toes down).  The foot pitches as sin² of the swing fraction, so it leaves and meets
        the ground turning at a clear rate, as a foot does at toe-off and contact."""
        swing = u >= 0.6
        sw = np.clip((u - 0.6) / 0.4, 0.0, 1.0)
        smooth = sw ** 3 * (sw * (6.0 * sw - 15.0) + 10.0)
        rel_x = np.where(swing, self._stride * smooth - self._stride * (u - 0.3), self._stride * (0.3 - u))
        lift = np.where(swing, self._lift * np.sin(math.pi * sw) ** 4, 0.0)
        pitch = np.where(swing, self._toe_pitch * np.sin(math.pi * sw) ** 2, 0.0)
        return rel_x, lift, pitch

    # --- countermovement jumps -------------------------------------------------------------------
    @property
    def _v0(self) -> float:
        return math.sqrt(2.0 * GRAVITY * self.jump_height_m)

    @property
    def flight_time_s(self) -> float:
        """True flight time of each simulated jump (s): ``2 v0 / g``."""
        return 2.0 * self._v0 / GRAVITY if self.motion in ("cmj", "drop-jump") else 0.0

    def _jump_height_curve(self, c: np.ndarray) -> np.ndarray:
        """Pelvis height relative to standing (m) at cycle times ``c`` (s): a quintic dip-and-push
        ending at take-off with velocity v0, a ballistic flight, a quintic landing back to stand."""
        v0, e, g = self._v0, CMJ_TAKEOFF_DROP_M, GRAVITY
        t_to = CMJ_STAND_S + CMJ_PUSH_S
        t_land = t_to + self.flight_time_s
        y = np.zeros_like(c)
        push = (c >= CMJ_STAND_S) & (c < t_to)
        sp = (c[push] - CMJ_STAND_S) / CMJ_PUSH_S  # y(0)=y'(0)=y''(0)=0, y(1)=−e, y'(1)=v0·T, y''(1)=0
        a = np.linalg.solve(np.array([[1, 1, 1], [3, 4, 5], [6, 12, 20]], float), np.array([-e, v0 * CMJ_PUSH_S, 0.0]))
        y[push] = a[0] * sp ** 3 + a[1] * sp ** 4 + a[2] * sp ** 5
        fly = (c >= t_to) & (c < t_land)
        tau = c[fly] - t_to
        y[fly] = -e + v0 * tau - 0.5 * g * tau ** 2
        land = (c >= t_land) & (c < t_land + CMJ_LAND_S)
        tl = c[land] - t_land  # an impact (upward acceleration 2·v0/T), the knees absorb it, then back up to standing
        sl = tl / CMJ_LAND_S
        y[land] = -e * (1.0 - sl ** 3 * (sl * (6.0 * sl - 15.0) + 10.0)) - v0 * tl * np.exp(-tl / CMJ_LAND_TAU_S)
        return y

    def jump_events(self, duration_s: float) -> dict[str, np.ndarray]:
        """True take-off and landing times (s) of the jumps up to ``duration_s``; for drop jumps
        also the step-off from the box (``drop_off``) and the ground contact (``drop_landing``)
        before each rebound take-off."""
        if self.motion == "drop-jump":
            start = self.n_pose_s + RAMP_S
            k = np.arange(0, int(duration_s / DROP_PERIOD_S) + 2) * DROP_PERIOD_S + start
            off, contact, takeoff, landing = (k + x for x in self._drop_times())
            keep = landing <= duration_s
            return {"drop_off": off[keep], "drop_landing": contact[keep], "takeoff": takeoff[keep], "landing": landing[keep]}
        if self.motion != "cmj":
            return {"takeoff": np.empty(0), "landing": np.empty(0)}
        start = self.n_pose_s + RAMP_S
        k = np.arange(0, int(duration_s / CMJ_PERIOD_S) + 2)
        takeoff = start + k * CMJ_PERIOD_S + CMJ_STAND_S + CMJ_PUSH_S
        landing = takeoff + self.flight_time_s
        keep = landing <= duration_s
        return {"takeoff": takeoff[keep], "landing": landing[keep]}

    def _jump_targets(self, tau: np.ndarray, env, steady: bool) -> tuple[np.ndarray, np.ndarray, list]:
        """As :meth:`_walk_targets` for jumps in place: the feet stay planted while the pelvis is
        below the take-off height and rise with it in flight (foot flat)."""
        c = np.mod(np.maximum(tau - RAMP_S, 0.0), CMJ_PERIOD_S) if not steady else np.mod(tau - RAMP_S, CMJ_PERIOD_S)
        y = np.where(tau >= RAMP_S, self._jump_height_curve(c), 0.0)
        gait = np.zeros(tau.shape + (3,))
        gait[:, 2] = self._root_height + y
        t_to = CMJ_STAND_S + CMJ_PUSH_S
        airborne = (c >= t_to) & (c < t_to + self.flight_time_s) & (tau >= RAMP_S)
        x = np.clip(np.minimum(c - t_to, t_to + self.flight_time_s - c) / CMJ_FOOT_LAG_S, 0.0, 1.0)
        lift = np.where(airborne, np.maximum(y + CMJ_TAKEOFF_DROP_M, 0.0) * x * x * (3.0 - 2.0 * x), 0.0)
        legs = []
        for thigh, shank, foot, _, _ in self._legs:
            stand = self._offsets[thigh] + self._offsets[shank] + self._offsets[foot]  # N-pose ankle, pelvis frame
            ankle = np.zeros(tau.shape + (3,))
            ankle[:, 0], ankle[:, 1] = stand[0], stand[1]
            ankle[:, 2] = self._root_height + stand[2] + lift
            legs.append((ankle, np.zeros(tau.shape), np.zeros(tau.shape)))
        return gait, gait, legs

    # --- running ----------------------------------------------------------------------------------
    def _setup_run(self) -> None:
        """Running geometry: each foot is planted (foot flat) while the body travels
        ``RUN_CONTACT_M`` over it (at least ``RUN_MIN_CONTACT_S``, at most 80 % of a step) of its stride
        (initial contact at stride fraction 0, toe-off at the duty factor ``D``), the two stances
        half a stride apart and shorter than a step, so every step ends in a flight with both feet
        off the ground.  The pelvis's vertical motion is that of a body in free fall in flight
        and pushed, in stance, by a force (a short odd sine series, ``RUN_FORCE``) whose impulse
        turns the landing velocity into the take-off velocity; its height at contact is the
        highest that keeps the stance ankle within ``RUN_STANCE_REACH`` of the leg's reach
        throughout the stance, so the stance foot never slides.  That margin leaves the leg room
        to stop lengthening after toe-off (the hips move away from a foot that leaves the ground
        at rest) without the knee passing near full extension, where the two-link solution turns
        abruptly; the knee still stops extending within a few ms of toe-off, where the thigh and
        shank sensors read their largest accelerations (≈ 30–35 g at 3 m/s).

        With a rigid foot flat on the ground for the whole contact, the stance knee is set by
        how far the hip sinks towards the planted ankle between contact and mid-stance; three
        choices keep it in a runner's range (≈ 42° at mid-stance at 3 m/s, 170 steps/min): the
        force peaks at loading and push-off (≈ 2× its mean at 14 % and 86 % of the contact,
        0.65× at mid-stance), so the pelvis sinks less than under a flat-topped force; the
        pelvis lists (``RUN_PELVIC_DROP_DEG``: the swing side drops, the stance hip rides up to
        mid-stance) and turns a little (``RUN_PELVIC_TURN_DEG``: the stance hip forward at contact
        and back at toe-off, towards the planted ankle); a contact of 0.54 m (0.18 s at 3 m/s).
        The stance knee still deepens with speed, as the contact lasts at least 0.18 s (the
        foot-flat detector of ``skeleton.gait`` needs 0.15 s), so its length grows with speed:
        ≈ 47° at 3.5 m/s, 53° at 4 m/s, 65° at 5 m/s (docs/skeleton.md)."""
        f = self._freq
        step = 0.5 / f
        self._run_tc = min(max(RUN_CONTACT_M / self._speed, RUN_MIN_CONTACT_S), 0.8 * step)
        self._duty = self._run_tc * f
        self._amp[0, 1:] = 0.0  # the pelvis's list and rotation follow the stances instead (_run_pelvis_angles)
        self._run_pelvis = True
        self._stride = self._speed / f
        self._lift = RUN_SWING_LIFT * (self._l1 + self._l2)
        self._toe_pitch = math.radians(35.0)
        tc, g = self._run_tc, GRAVITY
        self._run_v = 0.5 * g * (step - tc)  # vertical landing (and take-off) speed
        ks = np.arange(1, 2 * len(RUN_FORCE), 2, dtype=float)
        impulse = tc * sum(c * 2.0 / (k * math.pi) for c, k in zip(RUN_FORCE, ks))
        self._run_p = (2.0 * self._run_v + g * tc) / impulse  # force peak scale (m/s²)
        phi = np.linspace(0.0, 2.0 * math.pi, 1440, endpoint=False)
        r_root = self._steady_root_rotation(phi)
        reach2 = (RUN_STANCE_REACH * (self._l1 + self._l2)) ** 2
        rel_z = self._run_height(phi / (2.0 * math.pi * f))
        sway = self._run_sway(phi)
        need = []
        self._run_zc = self._root_height  # provisional: only the stance's forward places are used here
        for thigh, _, _, sign, shift in self._legs:
            u = np.mod((phi + shift) / (2.0 * math.pi), 1.0)
            stance = u < self._duty
            dx, _, _ = self._run_foot_path(u)
            off = r_root @ self._offsets[thigh]
            horizontal2 = (dx - off[:, 0]) ** 2 + (self._hip_y[sign] - sway - off[:, 1]) ** 2
            z = self._ankle_z + np.sqrt(np.maximum(reach2 - horizontal2, 0.0)) - off[:, 2] - rel_z
            need.append(z[stance])
        self._run_zc = float(min(n.min() for n in need))

    def _run_pelvis_angles(self, phi: np.ndarray) -> np.ndarray:
        """The running pelvis's list and rotation (T, 3; root y, x, z angles, rad) at stride
        phases ``phi``, added to its scripted angles: in each stance (stance progress σ) the pelvis
        lists by ``RUN_PELVIC_DROP_DEG`` · 16 σ² (1 − σ)² towards the stance side (its hip up,
        the swing side down) and turns from ``RUN_PELVIC_TURN_DEG`` (the stance hip forward) to
        the opposite (hip back) along a smootherstep; in flight it holds still, so the pelvis
        sensor reads free fall in flight."""
        u = np.mod(phi / (2.0 * math.pi), 1.0)
        side = np.where(u < 0.5, 1.0, -1.0)  # +1 from the left foot's contact to the right's
        sigma = np.clip(np.mod(u, 0.5) / self._duty, 0.0, 1.0)
        smooth = sigma ** 3 * (sigma * (6.0 * sigma - 15.0) + 10.0)
        out = np.zeros(phi.shape + (3,))
        out[..., 1] = side * math.radians(RUN_PELVIC_DROP_DEG) * 16.0 * (sigma * (1.0 - sigma)) ** 2
        out[..., 2] = -side * math.radians(RUN_PELVIC_TURN_DEG) * (1.0 - 2.0 * smooth)
        return out

    def _steady_root_rotation(self, phi: np.ndarray) -> np.ndarray:
        """Rotation matrices (T, 3, 3) of the root relative to the heading in the steady motion
        at phases ``phi``."""
        angles = self._mean[0] + np.sum(self._amp[0][None] * np.sin(self._hnum[0][None] * phi[:, None, None] + self._phase[0][None]), axis=-1)
        if self._run_pelvis:
            angles = angles + self._run_pelvis_angles(phi)
        half = 0.5 * angles * self._signs[0]
        elem = np.zeros(half.shape + (4,))
        elem[..., 0] = np.cos(half)
        elem[..., 1:] = np.sin(half)[..., None] * self._onehot[0][None]
        return _matrix(quat.multiply(quat.multiply(elem[:, 0], elem[:, 1]), elem[:, 2]))

    def _run_sway(self, phi: np.ndarray) -> np.ndarray:
        return 0.004 * self.model.height_m * np.sin(phi)

    def _run_height(self, tau: np.ndarray) -> np.ndarray:
        """Pelvis height relative to its height at contact (m) at times ``tau`` of the steady run."""
        f, tc, g, v, p = self._freq, self._run_tc, GRAVITY, self._run_v, self._run_p
        w = np.mod(tau * f, 0.5) / f  # time since the last initial contact (either foot)
        stance = w < tc
        ws = np.minimum(w, tc)
        z_st = -v * ws - 0.5 * g * ws ** 2
        for i, c in enumerate(RUN_FORCE):
            kp = (2 * i + 1) * math.pi / tc
            z_st = z_st + p * c / kp * (ws - np.sin(kp * ws) / kp)
        wf = w - tc
        return np.where(stance, z_st, v * wf - 0.5 * g * wf ** 2)

    def _run_foot_path(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """At stride fractions ``u`` (0 = initial contact, the duty factor ``D`` = toe-off): the
        ankle's forward position relative to the pelvis (m), its height relative to the pelvis
        in swing (m; stance: the ankle is on the ground) and the foot pitch (rad, toes down).
        The swing is a cubic Hermite curve, relative to the pelvis, from the stance's end (place
        and velocity at toe-off) to the next stance's start (at contact), so the foot leaves and
        meets the ground at rest, plus a heel kick (a smooth bump that folds the knee)."""
        d, f, v, speed = self._duty, self._freq, self._run_v, self._speed
        half = 0.5 * speed * self._run_tc
        z0 = self._ankle_z - self._run_zc
        s = np.clip((u - d) / (1.0 - d), 0.0, 1.0)
        span = (1.0 - d) / f  # swing duration (s)
        h00, h10 = 2 * s ** 3 - 3 * s ** 2 + 1, s ** 3 - 2 * s ** 2 + s
        h01, h11 = -2 * s ** 3 + 3 * s ** 2, s ** 3 - s ** 2
        x_sw = -half * h00 - speed * span * h10 + half * h01 - speed * span * h11
        z_sw = z0 * (h00 + h01) - v * span * h10 + v * span * h11
        z_sw = z_sw + self._lift * np.sin(math.pi * s) ** 2 * (1.0 + 0.6 * np.cos(math.pi * s))  # the heel peaks early
        stance = u < d
        rel_x = np.where(stance, half - speed * u / f, x_sw)
        rel_z = np.where(stance, z0, z_sw)
        pitch = np.where(stance, 0.0, self._toe_pitch * np.sin(math.pi * s) ** 2)
        return rel_x, rel_z, pitch

    def _run_targets(self, tau: np.ndarray, env, steady: bool) -> tuple[np.ndarray, np.ndarray, list]:
        """As :meth:`_walk_targets` for running."""
        f = self._freq
        travel = (tau - 0.5 * RAMP_S) if steady else _envelope_integral(tau)
        tt = tau if steady else np.maximum(tau, 0.0)
        phi = 2.0 * math.pi * f * tt
        gait = np.empty(tau.shape + (3,))
        gait[:, 0] = self._stride * f * travel
        gait[:, 1] = self._run_sway(phi)
        gait[:, 2] = self._run_zc + self._run_height(tt)
        pelvis = gait if steady else self._from_n_pose(gait, env)
        legs = []
        r_root = self._steady_root_rotation(phi)
        limit = RUN_SWING_REACH * (self._l1 + self._l2)
        for thigh, _, _, sign, shift in self._legs:
            u = np.mod((phi + shift) / (2.0 * math.pi), 1.0)
            rel_x, rel_z, pitch = self._run_foot_path(u)
            ankle = np.empty(tau.shape + (3,))
            ankle[:, 0] = gait[:, 0] + rel_x
            ankle[:, 1] = self._hip_y[sign]
            ankle[:, 2] = np.where(u < self._duty, self._ankle_z, gait[:, 2] + rel_z)
            # the swing curve reaches out of the leg's reach behind the body after toe-off and in
            # front of it before contact: in swing only, the target is drawn in towards the hip,
            # smoothly, to within RUN_SWING_REACH (the pull fades in and out at the swing's ends)
            hip = gait + r_root @ self._offsets[thigh]
            v = ankle - hip
            dist = np.linalg.norm(v, axis=-1, keepdims=True)
            drawn = limit - RUN_REACH_SOFT_M * np.logaddexp(0.0, (limit - dist) / RUN_REACH_SOFT_M)
            x = np.clip(np.minimum(u - self._duty, 1.0 - u) / ((1.0 - self._duty) * RUN_PULL_RAMP), 0.0, 1.0)
            w = np.where(u >= self._duty, x ** 3 * (x * (6.0 * x - 15.0) + 10.0), 0.0)[:, None]
            ankle = hip + v * (1.0 + w * (drawn / dist - 1.0))
            # and the leg inverse kinematics keeps a swing knee off full extension (its smooth floor,
            # see _leg_ik), faded in over RUN_FLOOR_RAMP of the swing: the target runs away from
            # the hip faster after toe-off than the draw-in fades in
            xf = np.clip(np.minimum(u - self._duty, 1.0 - u) / ((1.0 - self._duty) * RUN_FLOOR_RAMP), 0.0, 1.0)
            legs.append((ankle, pitch, np.where(u >= self._duty, xf ** 3 * (xf * (6.0 * xf - 15.0) + 10.0), 0.0)))
        return pelvis, gait, legs

    # --- drop jumps ---------------------------------------------------------------------------------
    @property
    def fall_time_s(self) -> float:
        """True fall time from the box to the ground (s): ``√(2 h_box / g)``; 0 for other motions."""
        return math.sqrt(2.0 * self.box_height_m / GRAVITY) if self.motion == "drop-jump" else 0.0

    def _drop_times(self) -> tuple[float, float, float, float]:
        """Cycle times (s) of the step-off, the ground contact, the rebound take-off and landing."""
        off = DROP_RISE_S + DROP_STAND_S
        contact = off + self.fall_time_s
        takeoff = contact + self.contact_time_s
        return off, contact, takeoff, takeoff + self.flight_time_s

    def _drop_curve(self, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pelvis height relative to standing and the feet's lift above the ground (m) at cycle
        times ``c``: step up on the box (slow quintic), stand on it (knees as at take-off), drop
        in free fall from rest, a ground contact of ``contact_time_s`` (a quintic from the
        landing velocity to the take-off velocity), a ballistic rebound, the landing of a cmj."""
        e, g, box, v0 = CMJ_TAKEOFF_DROP_M, GRAVITY, self.box_height_m, self._v0
        t_off, t_contact, t_to, t_land = self._drop_times()
        y = np.zeros_like(c)
        lift = np.zeros_like(c)
        rise = c < DROP_RISE_S
        s = c[rise] / DROP_RISE_S
        smooth = s ** 3 * (s * (6.0 * s - 15.0) + 10.0)
        y[rise], lift[rise] = (box - e) * smooth, box * smooth
        stand = (c >= DROP_RISE_S) & (c < t_off)
        y[stand], lift[stand] = box - e, box
        fall = (c >= t_off) & (c < t_contact)
        tf = c[fall] - t_off
        y[fall] = box - e - 0.5 * g * tf ** 2
        xl = np.clip((t_contact - c[fall]) / CMJ_FOOT_LAG_S, 0.0, 1.0)
        lift[fall] = (y[fall] + e) * xl * xl * (3.0 - 2.0 * xl)
        push = (c >= t_contact) & (c < t_to)
        tc = self.contact_time_s
        v_in = g * self.fall_time_s
        sp = (c[push] - t_contact) / tc  # y(0)=−e, y'(0)=−v_in, y''(0)=0, y(1)=−e, y'(1)=v0, y''(1)=0
        a = np.linalg.solve(np.array([[1, 1, 1], [3, 4, 5], [6, 12, 20]], float),
                            np.array([v_in * tc, v0 * tc + v_in * tc, 0.0]))
        y[push] = -e - v_in * tc * sp + a[0] * sp ** 3 + a[1] * sp ** 4 + a[2] * sp ** 5
        fly = (c >= t_to) & (c < t_land)
        tau = c[fly] - t_to
        y[fly] = -e + v0 * tau - 0.5 * g * tau ** 2
        x = np.clip(np.minimum(tau, t_land - c[fly]) / CMJ_FOOT_LAG_S, 0.0, 1.0)
        lift[fly] = np.maximum(y[fly] + e, 0.0) * x * x * (3.0 - 2.0 * x)
        land = (c >= t_land) & (c < t_land + CMJ_LAND_S)
        tl = c[land] - t_land
        sl = tl / CMJ_LAND_S
        y[land] = -e * (1.0 - sl ** 3 * (sl * (6.0 * sl - 15.0) + 10.0)) - v0 * tl * np.exp(-tl / CMJ_LAND_TAU_S)
        return y, lift

    def _drop_targets(self, tau: np.ndarray, env, steady: bool) -> tuple[np.ndarray, np.ndarray, list]:
        """As :meth:`_jump_targets` for drop jumps from a box in front of the landing spot's
        height (the box is under the feet where they stand)."""
        c = np.mod(np.maximum(tau - RAMP_S, 0.0), DROP_PERIOD_S) if not steady else np.mod(tau - RAMP_S, DROP_PERIOD_S)
        y, lift = self._drop_curve(c)
        y = np.where(tau >= RAMP_S, y, 0.0)
        lift = np.where(tau >= RAMP_S, lift, 0.0)
        gait = np.zeros(tau.shape + (3,))
        gait[:, 2] = self._root_height + y
        legs = []
        for thigh, shank, foot, _, _ in self._legs:
            stand = self._offsets[thigh] + self._offsets[shank] + self._offsets[foot]
            ankle = np.zeros(tau.shape + (3,))
            ankle[:, 0], ankle[:, 1] = stand[0], stand[1]
            ankle[:, 2] = self._root_height + stand[2] + lift
            legs.append((ankle, np.zeros(tau.shape), np.zeros(tau.shape)))
        return gait, gait, legs

    def _walk_targets(self, tau: np.ndarray, env, steady: bool) -> tuple[np.ndarray, np.ndarray, list]:
        """Heading-frame pelvis position actually taken (blended in by ``env``, (T, 3)), the
        pelvis position of the full gait (T, 3), and per leg the full-gait ankle target (T, 3)
        and foot pitch (T,)."""
        f = self._freq
        travel = (tau - 0.5 * RAMP_S) if steady else _envelope_integral(tau)
        phi = 2.0 * math.pi * f * (tau if steady else np.maximum(tau, 0.0))
        gait = np.empty(tau.shape + (3,))
        gait[:, 0] = self._stride * f * travel
        gait[:, 1] = 0.0085 * self.model.height_m * np.sin(phi)  # lateral sway over the stance foot
        gait[:, 2] = self._hip_coef[0] + sum(self._hip_coef[2 * h - 1] * np.cos(h * phi) + self._hip_coef[2 * h] * np.sin(h * phi)
                                             for h in range(1, HIP_HARMONICS + 1))
        pelvis = gait if steady else self._from_n_pose(gait, env)
        legs = []
        for _, _, _, sign, shift in self._legs:
            u = np.mod((phi + shift) / (2.0 * math.pi), 1.0)  # stride fraction, 0 = heel strike
            rel_x, lift, pitch = self._foot_path(u)
            ankle = np.empty(tau.shape + (3,))
            ankle[:, 0] = gait[:, 0] + rel_x
            ankle[:, 1] = self._hip_y[sign]
            ankle[:, 2] = self._ankle_z + lift
            legs.append((ankle, pitch, np.sin(math.pi * np.clip((u - 0.6) / 0.4, 0.0, 1.0)) ** 2))
        return pelvis, gait, legs

    def _leg_ik(self, q: np.ndarray, env, steady: bool, gait_world: np.ndarray, legs: list) -> None:
        """Thigh, shank and foot orientations by two-link IK on the full gait, blended in from
        the N-pose by ``env`` (joint by joint, along the shortest arc); written into ``q``."""
        y_axis = np.array([0.0, 1.0, 0.0])
        r_h = quat.to_matrix(self._q_heading)
        q_root = q[:, 0]
        r_root = _matrix(q_root)
        reach = self._l1 + self._l2
        for (thigh, shank, foot, sign, _), (ankle_h, pitch, swing) in zip(self._legs, legs):
            hip = gait_world + r_root @ self._offsets[thigh]
            d = (np.swapaxes(r_root, -1, -2) @ ((ankle_h @ r_h.T) - hip)[..., None])[..., 0]  # pelvis frame
            length = np.linalg.norm(d, axis=-1, keepdims=True)
            dn = d / length
            # out of reach (mid-swing): the slack reach − length is floored smoothly (knee ≥ ~16°),
            # so the knee angle, which goes as √slack, never moves abruptly
            slack = reach - length
            s_min, eps = reach * (1.0 - math.cos(math.radians(8.0))), 5e-3
            floored = 0.5 * (slack + s_min + np.sqrt((slack - s_min) ** 2 + eps ** 2))
            slack = slack + swing[:, None] * (floored - slack)  # swing only: a stance foot stays exactly planted
            length = np.maximum(reach - slack, abs(self._l1 - self._l2) + 1e-6)
            k = y_axis - np.sum(dn * y_axis, axis=-1, keepdims=True) * dn  # knee axis ⊥ hip-ankle line
            k /= np.linalg.norm(k, axis=-1, keepdims=True)
            cos_a = np.clip((self._l1 ** 2 + length ** 2 - self._l2 ** 2) / (2.0 * self._l1 * length), -1.0, 1.0)
            u = cos_a * dn - np.sqrt(1.0 - cos_a ** 2) * np.cross(k, dn)  # thigh, knee forward
            w = dn * length - self._l1 * u
            w /= np.linalg.norm(w, axis=-1, keepdims=True)  # shank
            frames = [np.stack([np.cross(k, -v), k, -v], axis=-1) for v in (u, w)]  # axes in the pelvis frame
            q_thigh = quat.from_matrix(frames[0])  # relative to the pelvis
            q_shank = quat.from_matrix(np.swapaxes(frames[0], -1, -2) @ frames[1])  # relative to the thigh
            q_foot_w = quat.multiply(self._q_heading, quat.from_axis_angle(y_axis, pitch))
            q_foot = quat.multiply(quat.conjugate(quat.multiply(q_root, quat.multiply(q_thigh, q_shank))), q_foot_w)  # relative to the shank
            rels = [q_thigh, q_shank, quat.canonical(q_foot)]
            if not steady:
                blend = env[:, None]
                rels = [np.where(blend >= 1.0, rel, quat.exp_map(blend * quat.log_map(rel))) for rel in rels]
            q[:, thigh] = quat.multiply(q_root, rels[0])
            q[:, shank] = quat.multiply(q[:, thigh], rels[1])
            q[:, foot] = quat.multiply(q[:, shank], rels[2])

    # --- the true motion -----------------------------------------------------------------------
    def _pose(self, t: np.ndarray, anchored: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Segment orientations (T, S, 4), their rotation matrices (T, S, 3, 3) and
        proximal-joint positions (T, S, 3) at times ``t``."""
        tau = t - self.n_pose_s
        steady = tau.size > 0 and tau.min() >= RAMP_S  # the motion has fully started: no blending
        phi = 2.0 * math.pi * self._freq * (tau if steady else np.maximum(tau, 0.0))
        arg = self._hnum[None] * (phi[:, None, None, None] + self._shift[None, :, None, None]) + self._phase[None]
        angles = self._mean[None] + np.sum(self._amp[None] * np.sin(arg), axis=-1)
        if self._run_pelvis:
            angles[:, 0] += self._run_pelvis_angles(phi)
        if steady:
            env = 1.0
            dist = self._speed * (tau - 0.5 * RAMP_S)
        else:
            env = _envelope(tau)
            angles = env[:, None, None] * angles
            if self.start_pose != "n-pose":
                angles = angles + (1.0 - env)[:, None, None] * self._start[None]
            dist = self._speed * _envelope_integral(tau)
        half = (0.5 * angles) * self._signs[None]  # (T, S, 3), per slot of each segment's sequence
        elem = np.empty(half.shape + (4,))
        elem[..., 0] = np.cos(half)
        elem[..., 1:] = np.sin(half)[..., None] * self._onehot[None]
        rel = quat.multiply(quat.multiply(elem[:, :, 0], elem[:, :, 1]), elem[:, :, 2])  # (T, S, 4)

        q = np.empty_like(rel)
        q[:, 0] = quat.multiply(self._q_heading, rel[:, 0])
        for level in self._levels:
            q[:, level] = quat.multiply(q[:, self._parent[level]], rel[:, level])
        pos = np.empty(rel.shape[:-1] + (3,))
        if self._legs:
            targets = {"cmj": self._jump_targets, "run": self._run_targets, "drop-jump": self._drop_targets}.get(self.motion, self._walk_targets)
            pelvis_h, gait_h, legs = targets(tau, env, steady)
            r_h = quat.to_matrix(self._q_heading)
            pos[:, 0] = pelvis_h @ r_h.T
            self._leg_ik(q, env, steady, gait_h @ r_h.T, legs)
        r = _matrix(q)
        if not self._legs:
            pos[:, 0] = dist[:, None] * self._forward + np.array([0.0, 0.0, self._root_height])
            if self.motion == "walk":  # a body without legs: the pelvis just bobs and sways
                bob = env * (-0.02 + 0.02 * np.cos(2.0 * phi))
                sway = env * 0.015 * np.sin(phi)
                pos[:, 0, 2] += bob
                pos[:, 0] += sway[:, None] * self._left
        for level, offsets in zip(self._levels, self._level_offsets):
            parents = self._parent[level]
            pos[:, level] = pos[:, parents] + (r[:, parents] @ offsets)[..., 0]
        if anchored and self._anchor is not None:
            pos += (self._anchor - pos[:, self._anchor_index])[:, None, :]
        return q, r, pos

    # --- ground truth ----------------------------------------------------------------------------
    def pelvis_position(self, t: np.ndarray) -> np.ndarray:
        """True pelvis (root) positions (T, 3) m, earth frame, at times ``t`` s."""
        return self._pose(np.asarray(t, dtype=float))[2][:, 0]

    def gait_events(self, duration_s: float) -> dict[str, dict[str, np.ndarray]]:
        """True foot contact events of the walk up to ``duration_s``: ``{"foot_l": {"ic": times,
        "to": times}, ...}`` (s). Initial contact is at stride fraction 0, toe-off at 0.6; only
        events of the steady gait (after the blend from the starting pose) are listed."""
        if not self._legs:
            return {}
        f = self._freq
        start = self.n_pose_s + RAMP_S
        out = {}
        for (_, _, foot, _, shift) in self._legs:
            name = self.segments[foot]
            events = {}
            for key, frac in (("ic", 0.0), ("to", self._duty if self.motion == "run" else 0.6)):
                k = np.arange(0, int(duration_s * f) + 2)
                times = self.n_pose_s + (k + frac - shift / (2.0 * math.pi)) / f
                events[key] = times[(times >= start) & (times <= duration_s)]
            out[name] = events
        return out

    @property
    def stride_length_m(self) -> float:
        """True stride length of the walk (m); 0 for other motions."""
        return float(self._stride) if self._legs else 0.0

    @property
    def cadence_spm(self) -> float:
        """True cadence (steps per minute) of an alternating motion."""
        return 120.0 * self._freq

    @property
    def speed_m_s(self) -> float:
        """True forward speed (m/s) of the steady motion."""
        return float(self._stride * self._freq) if self._legs else float(self._speed)

    # --- streaming ---------------------------------------------------------------------------
    def _clean(self, k: np.ndarray) -> np.ndarray:
        """Noise-free samples of sample indices ``k``: (n, S, 17) = gyr, acc, mag, q_sensor,
        q_segment, computed from the motion."""
        n = len(k)
        t = k / self.rate_hz
        h = DIFF_H
        q_seg, r_seg, pos = self._pose(np.concatenate([t - h, t, t + h]))
        out = np.empty((n, len(self.segments), 17))
        # sensor position: proximal joint + R_seg · (its place on the segment)
        p_sensor = pos + (r_seg @ self._sensor_local[None])[..., 0]
        q0 = q_seg[n:2 * n]
        out[..., 9:13] = quat.multiply(q0, self._mounts_conj[None])  # q_sensor = q_segment ⊗ q_mount*
        out[..., 13:17] = q0
        # R_sensorᵀ = R_mount · R_segmentᵀ maps earth vectors into the sensor frame
        to_sensor = self._r_mount[None] @ np.swapaxes(r_seg[n:2 * n], -1, -2)
        omega_seg = quat.log_map(quat.multiply(q_seg[:n] * self._conj_sign, q_seg[2 * n:])) / (2.0 * h)
        out[..., 0:3] = (self._r_mount[None] @ omega_seg[..., None])[..., 0]
        lin_acc = (p_sensor[2 * n:] - 2.0 * p_sensor[n:2 * n] + p_sensor[:n]) / (h * h)
        lin_acc[..., 2] += GRAVITY
        out[..., 3:6] = (to_sensor @ lin_acc[..., None])[..., 0]
        out[..., 6:9] = to_sensor @ self._field
        return out

    def _periodic_table(self) -> tuple[int, np.ndarray] | None:
        """Once the motion runs steadily it repeats exactly every ``m / f`` seconds; when that is
        a whole number of samples (≤ MAX_TABLE), the clean samples of one repeat are computed
        once and later reads index them.  Returns (first steady sample, table) or None."""
        if self._table is None:
            length = None
            for m in range(1, 51):
                exact = m * self.rate_hz / self._freq
                if abs(exact - round(exact)) < 1e-9 * max(1.0, exact):
                    length = int(round(exact))
                    break
            if length is None or length > MAX_TABLE:
                self._table = False
            else:
                k0 = int(math.ceil((self.n_pose_s + RAMP_S + DIFF_H) * self.rate_hz)) + 1
                self._table = (k0, self._clean(k0 + np.arange(length)))
        return self._table or None

    def read(self, n: int) -> dict[str, SensorChunk]:
        """The next ``n`` samples of every sensor (continues where the last read stopped)."""
        n = int(n)
        if n < 0:
            raise ValueError(f"n must be ≥ 0, got {n}")
        k = self._k + np.arange(n)
        self._k += n
        t = k / self.rate_hz
        clean = np.empty((n, len(self.segments), 17))
        # the held starting pose is one constant sample; the steady motion comes from its table
        still = k < int(math.floor((self.n_pose_s - DIFF_H) * self.rate_hz))
        if still.any():
            if self._still is None:
                self._still = self._clean(np.zeros(1))[0]
            clean[still] = self._still
        todo = ~still
        if todo.any():
            table = self._periodic_table()
            if table is not None:
                k0, values = table
                late = todo & (k >= k0)
                clean[late] = values[(k[late] - k0) % len(values)]
                todo &= ~late
            if todo.any():
                clean[todo] = self._clean(k[todo])
        gyr, acc, mag = clean[..., 0:3], clean[..., 3:6], clean[..., 6:9]
        if self.noise:
            w = self._noise_rng.standard_normal((n, len(self.segments), 9))
            nz = self.sensor_noise
            gyr = gyr + self._gyr_bias[None] + nz.gyr_rad_s * w[..., 0:3]
            acc = acc + nz.acc_m_s2 * w[..., 3:6]
            mag = mag + nz.mag_ut * w[..., 6:9]
        return {
            name: SensorChunk(t, gyr[:, i], acc[:, i], mag[:, i], clean[:, i, 9:13], clean[:, i, 13:17])
            for i, name in enumerate(self.segments)
        }

    @property
    def time_s(self) -> float:
        """Time of the next sample to be read."""
        return self._k / self.rate_hz


def simulate_suit(model: BodyModel, motion: str, duration_s: float, rate_hz: float = 100.0, seed: int = 0,
                  **kwargs) -> dict[str, SensorChunk]:
    """A whole recording of ``duration_s`` (N-pose first, then the motion): the same samples a
    :class:`SuitSimulator` with these arguments streams."""
    sim = SuitSimulator(model, motion, rate_hz=rate_hz, seed=seed, **kwargs)
    return sim.read(int(round(duration_s * rate_hz)))
