"""Leg segment lengths estimated from a recorded walk (the idea of SlimeVR's AutoBone).

Method.  In double support both feet are flat on the ground (zero-velocity detection on the
foot gyroscopes, :func:`skeleton.gait.stance_mask`), so the vector from the right ankle to the
left ankle, computed through both leg chains from the calibrated segment orientations,

    d(t) = R_pelvis(t)·(hip_l − hip_r) + Σ_left L_j·R_j(t)·a_j − Σ_right L_j·R_j(t)·a_j

(``L_j`` the thigh and shank lengths, ``a_j`` their axes, ``hip_*`` the hip offsets on the
pelvis), must stay constant over each double-support interval.  That is linear in the four
lengths, so every sample of every double-support interval gives three linear equations (d(t)
minus its mean over the interval); their least-squares solution under the scale constraint
below gives thigh and shank of each side.  That the ankles are level in double support (d_z =
0) is not used: it holds the absolute orientations, which keep a constant error of a degree or
two after calibration, and with it the estimate on filtered orientations was biased by up to
4.6 % (without it: within 2.2 %, docs/skeleton.md).  The residual is pooled per interval
(samples within one interval are strongly correlated), so the standard error counts intervals,
not samples, and it never falls below what an orientation error of 0.3° on every sample would
give (so weak excitation shows as a large uncertainty); the estimate on each half of the
recording is computed too, and the uncertainty reported per length is the larger of the
standard error and half the difference of the halves.

Observability.  Orientations do not give the overall scale robustly: every length × k keeps
the ankles still just as well, except for the hip offsets (known from the height model), which
break the symmetry only through the small pelvis rotations — exact orientations give the scale
that way, but on filtered orientations the scale found so came out too short in simulated walks.  The scale is anchored with the body
height: the sum of the four leg lengths is held at the height model's sum, and the recording
gives how it divides between thighs and shanks and left and right.  A subject whose legs are as
a whole longer or shorter than the height model says is therefore not detected; this is stated
in :attr:`LengthEstimate.scale`.  The accelerometers are not used.  Pelvis width, feet and the
whole upper body move too little relative to each other in walking to be observed: they stay
from the height model and are listed in :attr:`LengthEstimate.not_observable` with the reason.

Nothing is invented: a body model without both full legs, a recording without both foot
gyroscopes, without walking (too few double supports of each leading foot) or whose estimate is
too uncertain gives :attr:`LengthEstimate.available` False or per-length ``observable`` False,
with the reason, and the height-model lengths.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from estimators import quaternion as quat
from skeleton.gait import stance_mask
from skeleton.model import BodyModel

LEGS = (("thigh_l", "shank_l", "foot_l"), ("thigh_r", "shank_r", "foot_r"))
ESTIMATED = ("thigh_l", "shank_l", "thigh_r", "shank_r")
MIN_DOUBLE_SUPPORTS = 6   # per leading foot: fewer is "no walking"
MIN_INTERVAL_S = 0.05     # a double support shorter than this (after trimming) is not used
TRIM_S = 0.02             # taken off both ends of a double support (contact edges)
ORIENTATION_FLOOR_RAD = 0.005  # 0.3°: the least orientation error assumed on every sample (uncertainty floor)
MAX_RELATIVE_UNCERTAINTY = 0.05  # an estimate less certain than this share of its length is refused


@dataclass(frozen=True)
class LengthValue:
    """One segment length: ``value_m`` (the estimate, or the height model's when not observable),
    ``model_m`` (the height model's), ``uncertainty_m`` (``None`` when not estimated),
    ``observable`` and ``note`` (why not, or how it was found)."""

    name: str
    value_m: float
    model_m: float
    uncertainty_m: float | None
    observable: bool
    note: str


@dataclass
class LengthEstimate:
    """The result of :func:`estimate_lengths`; see the module docstring."""

    available: bool
    note: str
    lengths: dict[str, LengthValue] = field(default_factory=dict)
    scale: str = ""
    double_supports: int = 0
    residual_m: float | None = None

    @property
    def estimated(self) -> dict[str, float]:
        """Segment → metres of the observable lengths only (what a body file may carry)."""
        return {n: v.value_m for n, v in self.lengths.items() if v.observable}

    @property
    def not_observable(self) -> dict[str, str]:
        """Segment → reason for every length kept from the height model."""
        return {n: v.note for n, v in self.lengths.items() if not v.observable}

    def to_dict(self) -> dict[str, Any]:
        return {
            "available": self.available, "note": self.note, "scale": self.scale,
            "double_supports": self.double_supports, "residual_m": self.residual_m,
            "lengths": {n: {"value_m": round(v.value_m, 4), "model_m": round(v.model_m, 4),
                            "uncertainty_m": None if v.uncertainty_m is None else round(v.uncertainty_m, 4),
                            "observable": v.observable, "note": v.note} for n, v in self.lengths.items()},
        }


def _kept(model: BodyModel, reason: str, names=None) -> dict[str, LengthValue]:
    return {n: LengthValue(n, model.segment(n).length, model.segment(n).length, None, False, reason)
            for n in (names if names is not None else model.names)}


def refused(model: BodyModel, note: str, scale: str = "") -> LengthEstimate:
    """The estimate that estimates nothing: every length the height model's, ``note`` the reason."""
    return LengthEstimate(False, note, _kept(model, note), scale)


def _intervals(mask: np.ndarray, t: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) index ranges of the runs of ``mask``, trimmed by TRIM_S at both ends."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    out = []
    for s, e in zip(edges[::2], edges[1::2]):
        if s == 0 or e == mask.size:
            continue  # cut by the recording's ends: not a whole double support
        keep = (t >= t[s] + TRIM_S) & (t <= t[e - 1] - TRIM_S)
        idx = np.flatnonzero(keep[s:e]) + s
        if idx.size >= 3 and t[idx[-1]] - t[idx[0]] >= MIN_INTERVAL_S:
            out.append((int(idx[0]), int(idx[-1]) + 1))
    return out


def _equations(u: np.ndarray, b: np.ndarray, spans: list[tuple[int, int]]) -> tuple[list, list]:
    """Per interval: rows (A, y) of ``A x = y``: d(t) minus its mean over the interval."""
    rows_a, rows_y = [], []
    for s, e in spans:
        uu, bb = u[s:e], b[s:e]  # (n, 3, 4), (n, 3)
        a = (uu - uu.mean(axis=0)).reshape(-1, 4)
        y = -(bb - bb.mean(axis=0)).reshape(-1)
        rows_a.append(a)
        rows_y.append(y)
    return rows_a, rows_y


def _solve(rows_a: list, rows_y: list, total: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Least squares under sum(x) = total: (x, covariance, rms residual), the covariance from the
    residual pooled per interval."""
    a = np.concatenate(rows_a)
    y = np.concatenate(rows_y)
    x_p = np.full(4, total / 4.0)
    basis = np.linalg.svd(np.ones((1, 4)))[2][1:].T  # (4, 3): the null space of the sum
    m = a @ basis
    z, *_ = np.linalg.lstsq(m, y - a @ x_p, rcond=None)
    x = x_p + basis @ z
    res = y - a @ x
    rms = float(np.sqrt(np.mean(res ** 2)))
    # per-interval scores: an interval is one independent observation
    scores = []
    start = 0
    for ra in rows_a:
        n = ra.shape[0]
        scores.append((a[start:start + n] @ basis).T @ res[start:start + n])
        start += n
    s = np.stack(scores)
    sv = np.linalg.svd(m, compute_uv=False)
    if sv[-1] <= 1e-9 * max(sv[0], 1e-300):
        return x, np.full((4, 4), np.inf), rms
    bread = np.linalg.inv(m.T @ m)
    meat = s.T @ s * len(scores) / max(len(scores) - 3, 1)
    # a floor: independent orientation errors of ORIENTATION_FLOOR_RAD on every sample (weak excitation shows)
    floor = (ORIENTATION_FLOOR_RAD * total / 2.0) ** 2 * bread
    cov_z = bread @ meat @ bread + floor
    return x, basis @ cov_z @ basis.T, rms


def estimate_lengths(model: BodyModel, t: np.ndarray, q_segments: dict[str, np.ndarray],
                     foot_gyr: dict[str, np.ndarray | None], **detector) -> LengthEstimate:
    """Thigh and shank lengths of both legs from a walk: calibrated segment orientations
    ``q_segments`` (name → (T, 4)) at times ``t`` and the feet's gyroscope samples ``foot_gyr``
    (name → (T, 3) rad/s, or None); ``detector``: the :func:`skeleton.gait.stance_mask`
    settings.  ``model`` is the height model: the scale anchor and the lengths kept where the
    recording says nothing.  See the module docstring for the method and its limits."""
    t = np.asarray(t, dtype=float)
    scale = (f"sum of the four leg lengths held at the height model's "
             f"({sum(model.segment(n).length for n in ESTIMATED if n in model):.3f} m, height {model.height_m:.2f} m)")
    needed = [n for leg in LEGS for n in leg]
    missing = [n for n in needed if n not in model]
    if missing:
        return refused(model, f"the body model has no {', '.join(missing)}: leg lengths not observable")
    root = model.root.name
    if any(model.segment(th).parent != root or model.segment(sh).parent != th for th, sh, _ in LEGS):
        return refused(model, "the legs do not hang from the root as thigh → shank → foot: not observable")
    no_seg = [n for n in (root,) + ESTIMATED if n not in q_segments]
    if no_seg:
        return refused(model, f"no orientations of {', '.join(no_seg)}: leg lengths not observable")
    no_gyr = [f for _, _, f in LEGS if foot_gyr.get(f) is None]
    if no_gyr:
        return refused(model, f"no gyroscope on {' and '.join(no_gyr)}: foot contacts unknown, leg lengths not observable")
    n = t.size
    q = {k: np.asarray(q_segments[k], dtype=float) for k in (root,) + ESTIMATED}
    if any(v.shape != (n, 4) for v in q.values()):
        return refused(model, "orientations and times differ in length: not observable")
    stance = [stance_mask(t, foot_gyr[f], **detector) for _, _, f in LEGS]
    finite = np.all(np.stack([np.all(np.isfinite(v), axis=1) for v in q.values()]), axis=0)
    both = stance[0] & stance[1] & finite

    # d(t) = b(t) + u(t) @ x,  x = (thigh_l, shank_l, thigh_r, shank_r)
    qs = {k: np.where(np.all(np.isfinite(v), axis=1, keepdims=True), v, quat.identity()) for k, v in q.items()}
    hip = model.offset_of("thigh_l") - model.offset_of("thigh_r")
    b = quat.rotate(qs[root], np.broadcast_to(hip, (n, 3)))
    cols = []
    for name, sign in zip(ESTIMATED, (1.0, 1.0, -1.0, -1.0)):
        axis = np.asarray(model.segment(name).axis, dtype=float)
        cols.append(sign * quat.rotate(qs[name], np.broadcast_to(axis, (n, 3))))
    u = np.stack(cols, axis=-1)  # (T, 3, 4)

    spans = _intervals(both, t)
    # the leading foot of a double support: the one whose stance began last
    lead = []
    for s, _ in spans:
        k = s
        while k > 0 and stance[0][k - 1] and stance[1][k - 1]:
            k -= 1
        left_start = k
        while left_start > 0 and stance[0][left_start - 1]:
            left_start -= 1
        right_start = k
        while right_start > 0 and stance[1][right_start - 1]:
            right_start -= 1
        lead.append(0 if left_start > right_start else 1)
    counts = [lead.count(0), lead.count(1)]
    if min(counts) < MIN_DOUBLE_SUPPORTS:
        return refused(model, f"{counts[0]} double supports with the left foot leading, {counts[1]} with the right: "
                              f"fewer than {MIN_DOUBLE_SUPPORTS} each — no walking detected, leg lengths not observable", scale)
    total = float(sum(model.segment(n).length for n in ESTIMATED))
    rows_a, rows_y = _equations(u, b, spans)
    x, cov, rms = _solve(rows_a, rows_y, total)
    half = len(spans) // 2
    x1 = _solve(rows_a[:half], rows_y[:half], total)[0]
    x2 = _solve(rows_a[half:], rows_y[half:], total)[0]
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    unc = np.maximum(se, 0.5 * np.abs(x1 - x2))

    lengths = _kept(model, "not observable from walking (moves too little relative to the feet): kept from the height model")
    doubtful = []
    for i, name in enumerate(ESTIMATED):
        ref = model.segment(name).length
        ok = bool(np.isfinite(x[i]) and x[i] > 0 and unc[i] <= MAX_RELATIVE_UNCERTAINTY * x[i])
        if ok:
            lengths[name] = LengthValue(name, float(x[i]), ref, float(unc[i]), True,
                                        f"from {len(spans)} double supports")
        else:
            doubtful.append(name)
            lengths[name] = LengthValue(name, ref, ref, float(unc[i]) if np.isfinite(unc[i]) else None, False,
                                        f"estimate {x[i]:.3f} ± {unc[i]:.3f} m too uncertain: kept from the height model")
    note = f"thigh and shank lengths from {len(spans)} double supports (residual {1000 * rms:.1f} mm)"
    if doubtful:
        note += f"; {', '.join(doubtful)} too uncertain, kept from the height model"
    return LengthEstimate(len(doubtful) < len(ESTIMATED), note, lengths, scale, len(spans), rms)
