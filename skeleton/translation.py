"""Root (pelvis) translation from foot contacts: the stance foot pinned to the ground.

Method.  Each foot's stance intervals come from zero-velocity detection on its gyroscope
(:func:`skeleton.gait.stance_mask`).  The body's pose relative to the pelvis comes from the
fused, calibrated segment orientations through the leg chain (:func:`skeleton.forward_kinematics`
with the root at the origin), so the heading is that of the orientations.  While a foot is in
stance its ankle is held where it was when the contact began, and the pelvis is placed so the
chain reaches it: ``root(t) = anchor − ankle_rel(t)``.  When the holding foot lifts off, the
other foot (in stance by then, in walking) takes over at its current place; with both feet in
the air (running, jumping, or a stance the detector missed) the root continues ballistically
from its velocity at the last contact, but never lower than puts the lowest ankle on the ground.
Vertical position is bounded by the contacts: every new anchor is put on the ground plane (the
standing ankle height of the model), so the height cannot drift.

Limits: a body model without both feet (``foot_l``/``foot_r`` below thighs and shanks), or a
recording without a gyroscope for both feet, keeps the fixed root ``(0, 0, root_height)`` and
says so in :attr:`Translation.note`; a segment whose orientation is missing (NaN) mid-recording
makes the root NaN there, never a guessed position.  Level ground is assumed (no stairs).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from skeleton.gait import stance_mask
from skeleton.kinematics import forward_kinematics
from skeleton.model import BodyModel

FEET = ("foot_l", "foot_r")
GRAVITY = 9.81


@dataclass
class Translation:
    """``root`` (T, 3) m, world frame; ``available`` False when the root is held fixed (``note``
    says why); ``stance`` per foot (T,) bool; ``anchor`` (T,) index of the foot holding the
    ground (−1 none)."""

    root: np.ndarray
    available: bool
    note: str
    stance: dict[str, np.ndarray]
    anchor: np.ndarray


def _fixed(model: BodyModel, n: int, note: str) -> Translation:
    root = np.tile(np.array([0.0, 0.0, model.root_height]), (n, 1))
    return Translation(root, False, note, {}, np.full(n, -1))


def standing_ankle_height(model: BodyModel) -> float:
    """Ankle height of the model standing in its reference pose (m): the ground plane's offset."""
    pos = forward_kinematics(model, {})
    return float(np.asarray(pos["foot_l"])[2])


def root_translation(model: BodyModel, t: np.ndarray, q_segments: dict[str, np.ndarray],
                     foot_gyr: dict[str, np.ndarray | None], **detector) -> Translation:
    """Pelvis positions (T, 3) over a recording from its segment orientations ``q_segments``
    (name → (T, 4), calibrated) and the feet's gyroscope samples ``foot_gyr`` (name → (T, 3)
    rad/s, or None).  See the module docstring for the method and its limits."""
    t = np.asarray(t, dtype=float)
    n = t.size
    missing = [f for f in FEET if f not in model]
    if missing:
        return _fixed(model, n, f"the body model has no {' or '.join(missing)}: the root is kept fixed")
    no_gyr = [f for f in FEET if foot_gyr.get(f) is None or f not in q_segments]
    if no_gyr:
        return _fixed(model, n, f"no sensor on {' and '.join(no_gyr)}: foot contacts unknown, the root is kept fixed")
    rel = forward_kinematics(model, q_segments, root_position=(0.0, 0.0, 0.0))
    ankles = [np.asarray(rel[f], dtype=float) for f in FEET]
    stance = {f: stance_mask(t, foot_gyr[f], **detector) for f in FEET}
    if not any(s.any() for s in stance.values()):
        return _fixed(model, n, "no foot contact detected: the root is kept fixed")
    ground = standing_ankle_height(model)
    root = np.full((n, 3), np.nan)
    anchor_idx = np.full(n, -1)
    anchor = None  # (foot index, world position of its ankle)
    pos = np.array([0.0, 0.0, model.root_height])
    vel = np.zeros(3)
    last_contact_t = None
    dt = np.diff(t, prepend=t[0])
    for k in range(n):
        st = [bool(stance[f][k]) for f in FEET]
        if anchor is not None and not st[anchor[0]]:
            anchor = None
        if anchor is None and any(st):
            i = int(np.argmax(st)) if not all(st) else int(np.argmin([a[k, 2] for a in ankles]))
            j = k - 1 if k > 0 and np.all(np.isfinite(ankles[i][k - 1])) else k  # the foot is at rest: where it was
            if np.all(np.isfinite(ankles[i][j])):                                # when the root was last known
                spot = pos + ankles[i][j] if np.all(np.isfinite(pos)) else ankles[i][j].copy()
                spot[2] = ground
                anchor = (i, spot)
        if anchor is not None:
            new = anchor[1] - ankles[anchor[0]][k]
            if k > 0 and np.all(np.isfinite(root[k - 1])) and dt[k] > 0:
                vel = (new - root[k - 1]) / dt[k]
            pos = new
            last_contact_t = t[k]
            anchor_idx[k] = anchor[0]
        elif last_contact_t is not None:  # flight: ballistic from the last contact, never below the ground
            vel = vel + np.array([0.0, 0.0, -GRAVITY]) * dt[k]
            pos = pos + vel * dt[k]
            lowest = min(a[k, 2] for a in ankles)
            if np.isfinite(lowest) and pos[2] + lowest < ground:
                pos[2] = ground - lowest
                vel[2] = 0.0
        root[k] = pos
    bad = ~np.all(np.isfinite(np.stack([ankles[0], ankles[1]], axis=1).reshape(n, -1)), axis=1)
    root[bad] = np.nan
    note = "root from foot contacts (stance foot pinned)"
    if bad.any():
        note += f"; {int(bad.sum())} samples without a leg orientation left without a position"
    return Translation(root, True, note, stance, anchor_idx)


def angular_rate(q: np.ndarray, rate_hz: float) -> np.ndarray:
    """(T, 3) rad/s angular velocity (body frame) from consecutive orientations ``q`` (T, 4):
    a stand-in for the gyroscope where only orientations are at hand (its norm is what the
    stance detector uses)."""
    from estimators import quaternion as quat

    q = np.asarray(q, dtype=float)
    w = np.full((len(q), 3), np.nan)
    if len(q) >= 2:
        w[1:] = quat.log_map(quat.multiply(quat.conjugate(q[:-1]), q[1:])) * rate_hz
        w[0] = w[1]
    return w


def root_from_orientations(model: BodyModel, t: np.ndarray, q_segments: dict[str, np.ndarray],
                           rate_hz: float) -> Translation:
    """:func:`root_translation` with the feet's angular rate taken from their orientations (for
    exports, which hold orientations only).  Rows left NaN (a leg without orientation) hold the
    previous position — the held value a stale segment's orientation also has — and the note
    says how many."""
    gyr = {f: angular_rate(q_segments[f], rate_hz) if f in q_segments else None for f in FEET}
    tr = root_translation(model, t, q_segments, gyr)
    if tr.available:
        bad = ~np.all(np.isfinite(tr.root), axis=1)
        last = np.array([0.0, 0.0, model.root_height])
        for k in np.flatnonzero(bad) if bad.any() else ():
            tr.root[k] = tr.root[k - 1] if k > 0 else last
    return tr
