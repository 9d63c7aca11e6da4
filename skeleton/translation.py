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

:class:`OnlineTranslation` is the causal form the server runs on live frames, one frame at a
time with bounded state (its docstring says how its stance detection differs).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from skeleton.gait import stance_mask
from skeleton.kinematics import forward_kinematics
from skeleton.model import BodyModel

FEET = ("foot_l", "foot_r")
GRAVITY = 9.81
VELOCITY_BASELINE_S = 0.05  # OnlineTranslation: the span its root velocity is measured over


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


class OnlineTranslation:
    """The causal (live) form of :func:`root_translation`: fed one frame at a time, it returns
    the pelvis position of that frame from that frame and the ones before it only.

    :meth:`step` takes the frame time, both ankles relative to the root (the feet's proximal
    joints from forward kinematics with the root at the origin, calibrated orientations) and the
    feet's angular-rate norms (rad/s: the gyroscope norm at the frame time, NaN for a foot
    without fresh data).  The anchor rules are those of :func:`root_translation`: the stance
    foot's ankle pinned on the ground plane, the other foot taking over at its place one frame
    earlier when the holder lifts, ballistic flight from the last velocity with both feet up,
    never below the ground.

    Stance detection differs from :func:`skeleton.gait.stance_mask` in being causal, with the
    same thresholds: the norm is averaged over the last ``window_s`` (trailing, not centred),
    and a run of still frames counts as stance only once it has lasted ``min_stance_s`` — a
    contact is known 0.15 s after it began.  When no foot holds the ground at that moment the
    anchor is placed where the foot was one frame before the run began (the same place the
    offline form takes), from the root then, so the root of that frame on is what the offline
    form gives; the frames during the wait were extrapolated (ballistic) and are not revised.
    State is bounded: the smoothing window and the last ``min_stance_s + window_s`` of
    positions, nothing that grows with the session.  Unlike the offline form a flight ends
    after ``max_flight_s`` without a contact (a foot sensor gone stale, a stance the detector
    misses for long): the root then stops moving horizontally instead of drifting on for as
    long as the session lasts.

    A model without both feet keeps the fixed root ``(0, 0, root_height)``: :attr:`available`
    False, :attr:`note` says why.  A frame whose ankles are not finite holds the previous
    position (a live frame never carries a guessed or a NaN root).
    """

    def __init__(self, model: BodyModel, rate_hz: float, *, threshold_rad_s: float = 0.06,
                 window_s: float = 0.02, min_stance_s: float = 0.15, max_flight_s: float = 1.0):
        missing = [f for f in FEET if f not in model]
        self.available = not missing
        self.note = ("from foot contacts (stance foot pinned)" if self.available else
                     f"fixed: the body model has no {' or '.join(missing)}")
        self.root_height = float(model.root_height)
        self.ground = standing_ankle_height(model) if self.available else 0.0
        self.threshold = float(threshold_rad_s)
        self.min_stance_s = float(min_stance_s)
        self.max_flight_s = float(max_flight_s)
        self._contact_t = 0.0
        n = max(1, int(round(window_s * rate_hz)))
        self._norms = (deque(maxlen=n), deque(maxlen=n))
        self._still_since: list[float | None] = [None, None]  # time of the first still frame of the run
        self.stance = [False, False]
        self.anchor: int = -1           # the foot holding the ground (-1 none)
        self._spot = (0.0, 0.0, 0.0)    # world position of its ankle
        self.pos = (0.0, 0.0, self.root_height)
        self._vel = (0.0, 0.0, 0.0)
        self._contact = False           # a contact was ever made (flight needs one)
        self._last_t: float | None = None
        keep = int(math.ceil((min_stance_s + window_s) * rate_hz)) + 4
        self._past = deque(maxlen=keep)  # (t, root, ankles) of the recent frames
        self.steps = 0

    def step(self, t: float, ankle_l, ankle_r, rate_l: float, rate_r: float) -> tuple[float, float, float]:
        """The root ``(x, y, z)`` m of the frame at time ``t`` (s, non-decreasing)."""
        self.steps += 1
        if not self.available:
            return self.pos
        t = float(t)
        dt = 0.0 if self._last_t is None else max(0.0, t - self._last_t)
        self._last_t = t
        ankles = (tuple(map(float, ankle_l)), tuple(map(float, ankle_r)))
        finite = all(math.isfinite(v) for a in ankles for v in a)
        confirmed = [False, False]
        for i, rate in enumerate((rate_l, rate_r)):
            rate = float(rate)
            win = self._norms[i]
            win.append(rate if math.isfinite(rate) else 1e9)
            if sum(win) / len(win) < self.threshold:
                if self._still_since[i] is None:
                    self._still_since[i] = t
                was = self.stance[i]
                self.stance[i] = t - self._still_since[i] >= self.min_stance_s - 1e-9
                confirmed[i] = self.stance[i] and not was
            else:
                self._still_since[i] = None
                self.stance[i] = False
        if not finite:  # hold: no anchor taken or moved on a frame without the leg chain
            self._past.clear()
            return self.pos
        if self.anchor >= 0 and not self.stance[self.anchor]:
            self.anchor = -1
        if self.anchor < 0 and any(self.stance):
            if all(self.stance):
                i = 0 if ankles[0][2] <= ankles[1][2] else 1
            else:
                i = 0 if self.stance[0] else 1
            if confirmed[i] and self._past:
                # the contact began min_stance_s ago: pin the foot where it was a frame before
                # that, from the root of that frame (as the offline form does at the onset)
                since = self._still_since[i]
                before = [p for p in self._past if p[0] < since]
                _tb, root_b, ank_b = before[-1] if before else self._past[0]
            elif self._past:
                _tb, root_b, ank_b = self._past[-1]
            else:
                root_b, ank_b = self.pos, ankles
            a = ank_b[i]
            self._spot = (root_b[0] + a[0], root_b[1] + a[1], self.ground)
            self.anchor = i
        if self.anchor >= 0:
            a = ankles[self.anchor]
            new = (self._spot[0] - a[0], self._spot[1] - a[1], self._spot[2] - a[2])
            # the chain's velocity (the anchored foot is at rest: the root moves as its ankle
            # moves back), over VELOCITY_BASELINE_S so that a frame repeating the one before
            # (a live tick between two samples) does not read as a stop; no jump from the anchor
            then = None
            for entry in reversed(self._past):
                then = entry
                if t - entry[0] >= VELOCITY_BASELINE_S:
                    break
            if then is not None and t > then[0]:
                p, span = then[2][self.anchor], t - then[0]
                self._vel = ((p[0] - a[0]) / span, (p[1] - a[1]) / span, (p[2] - a[2]) / span)
            self.pos = new
            self._contact = True
            self._contact_t = t
        elif self._contact and dt > 0:  # flight: ballistic from the last contact, never below the ground
            vx, vy, vz = self._vel
            if t - self._contact_t > self.max_flight_s:  # no contact for too long: stop, do not drift
                vx = vy = 0.0
            vz -= GRAVITY * dt
            x, y, z = self.pos[0] + vx * dt, self.pos[1] + vy * dt, self.pos[2] + vz * dt
            lowest = min(ankles[0][2], ankles[1][2])
            if z + lowest < self.ground:
                z, vz = self.ground - lowest, 0.0
            self.pos, self._vel = (x, y, z), (vx, vy, vz)
        self._past.append((t, self.pos, ankles))
        return self.pos
