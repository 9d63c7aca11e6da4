"""Magnetometer calibration: hard- and soft-iron ellipsoid fit, its refusals, and slow online
tracking of the hard-iron offset.

A magnetometer fixed to a body with iron near it reads ``raw = S·b + o`` instead of the field
``b``: ``o`` is the hard-iron offset (µT), ``S`` the soft-iron matrix (scale, cross-axis).  Turned
through all directions in a constant field, the raw samples lie on an ellipsoid centred on ``o``.
:func:`fit` fits that ellipsoid and returns a :class:`MagCalibration` with

    corrected = matrix @ (raw - offset)

Method (numpy only):

1. Non-finite samples are removed and counted; the samples are centred and scaled to unit RMS
   for conditioning.
2. Algebraic fit of the general quadric ``xᵀA x + 2bᵀx + d = 0`` under the Li & Griffiths (2004)
   constraint ``4J − I² = 1`` (a generalised eigenproblem whose solution is an ellipsoid whenever
   the data allow one); the unconstrained total least-squares quadric is the fallback.  The
   centre is ``o = −A⁻¹b``; ``(x−o)ᵀ(A/k)(x−o) = 1`` with ``k = oᵀAo − d``.
3. ``L`` = the symmetric positive-definite square root of ``A/k``, so ``|L(x−o)| = 1`` on the
   ellipsoid.  A symmetric correction adds no rotation: it cannot undo a rotation of the
   magnetometer's axes against the sensor frame (that part of a non-symmetric ``S`` is not
   observable from magnetometer samples alone), and it does not invent one.  The fit is then
   repeated with direction-balanced weights: each sample weighs ``1 / (samples in its direction
   bin)`` (26 bins of the corrected direction, floored at a quarter of an even share), so that
   samples clustered in a few directions — the sensor held still, where the field of a real room
   differs by a µT from elsewhere — do not pull the ellipsoid.
4. Optional (``refine=True``, off by default): a few Gauss-Newton iterations on the weighted
   radial residual ``|L(x−o)| − 1`` over the 9 parameters (offset and the 6 entries of ``L``),
   kept only while they lower the cost.  In simulation it lowers the matrix error at high noise
   (1 µT, hand-turned path: worst of 20 seeds 1.4 % → 0.55 %), but on real recordings it fits
   the room's field inhomogeneity into the soft-iron matrix and makes the filter's heading worse
   (BROAD trial 07: heading RMSE 0.87° → 2.07°, docs/accuracy.md); the algebraic fit is the
   default.
5. Normalisation: ``matrix = L / det(L)^(1/3)`` (``det(matrix) = 1``: the correction preserves
   volume) and ``field_norm_ut = 1 / det(L)^(1/3)``, the geometric mean of the ellipsoid's semi-
   axes, so ``|corrected| = field_norm_ut`` — estimated from the data, no field strength is assumed.
   For a true soft-iron matrix ``S`` this ``matrix`` equals ``(S Sᵀ)^(−1/2)`` scaled to det 1.

Refusals (:class:`MagCalibrationError`, a ``ValueError``, whose message says why): more than
``MAX_NONFINITE_FRACTION`` non-finite samples; fewer than ``MIN_SAMPLES`` finite ones; a dead
axis (spread below ``DEAD_AXIS_STD_UT`` or one value in more than ``STUCK_FRACTION`` of the
samples); a saturated axis (more than ``RAIL_FRACTION`` of the samples at the axis's extreme
value); samples hardly apart (RMS distance from their mean below ``MIN_RADIUS_UT``: the sensor
was not turned); a degenerate spread (``sqrt(λmin/λmax)`` of the centred covariance below ``MIN_SPREAD``:
turned about one axis only); a quadric that is not an ellipsoid; a field norm outside
``FIELD_NORM_RANGE_UT`` (not the earth's field); coverage below ``MIN_COVERAGE`` of the 26
direction bins; a relative RMS residual above ``MAX_RESIDUAL_REL``.

:class:`HardIronTracker` follows a slow drift of the offset online: each plausible sample
(``|corrected|`` within ``norm_tol`` of the fitted norm) moves the offset by a bounded gradient
step on the squared radial residual ``(|matrix·(m − o)| − norm)²``.  :func:`track_step` is the
same step for many independent trackers at once (one row each, numpy over the rows) with each
row's own ``dt``: the live server and reprocessing track with it.

Never imports the server, the API or the skeleton.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "fit",
    "MagCalibration",
    "MagCalibrationError",
    "HardIronTracker",
    "track_step",
    "TRACK_TIME_CONSTANT_S",
    "TRACK_NORM_TOL",
    "TRACK_MAX_DRIFT_UT_S",
    "direction_bins",
    "coverage",
    "MIN_SAMPLES",
    "MAX_NONFINITE_FRACTION",
    "DEAD_AXIS_STD_UT",
    "STUCK_FRACTION",
    "RAIL_FRACTION",
    "MIN_SPREAD",
    "MIN_RADIUS_UT",
    "MIN_COVERAGE",
    "FIELD_NORM_RANGE_UT",
    "MAX_RESIDUAL_REL",
]

MIN_SAMPLES = 100
"""fewest finite samples a fit accepts."""
MAX_NONFINITE_FRACTION = 0.1
"""largest share of non-finite (NaN/inf) samples accepted; they are removed before the fit."""
DEAD_AXIS_STD_UT = 0.5
"""an axis whose standard deviation is below this (µT) is dead: turning moves every axis by tens of µT."""
STUCK_FRACTION = 0.5
"""an axis showing one single value in more than this share of the samples is stuck."""
RAIL_FRACTION = 0.05
"""an axis at its own maximum or minimum value in more than this share of the samples is saturated."""
MIN_SPREAD = 0.2
"""least ``sqrt(λmin/λmax)`` of the centred sample covariance (1 on a sphere, ≈ 0 on a circle)."""
MIN_RADIUS_UT = 10.0
"""least RMS distance (µT) of the samples from their mean: below it the sensor was hardly turned."""
MIN_COVERAGE = 0.5
"""least share of the 26 direction bins that must each hold ``MIN_BIN_SAMPLES`` corrected samples."""
MIN_BIN_SAMPLES = 3
FIELD_NORM_RANGE_UT = (20.0, 70.0)
"""plausible range of the earth's field (µT); a fitted norm outside it is refused."""
MAX_RESIDUAL_REL = 0.03
"""largest RMS of ``(|corrected| − norm) / norm`` accepted."""
GAUSS_NEWTON_ITERATIONS = 5
TRACK_TIME_CONSTANT_S = 60.0
"""time constant (s) of the online hard-iron tracking (:class:`HardIronTracker`, :func:`track_step`)."""
TRACK_NORM_TOL = 0.15
"""a sample moves the tracked offset only when its corrected norm is within this share of the fitted norm."""
TRACK_MAX_DRIFT_UT_S = 1.0
"""the tracked offset moves at most this fast (µT/s)."""


class MagCalibrationError(ValueError):
    """A calibration movement that does not allow a trustworthy fit; the message says why."""


def direction_bins() -> np.ndarray:
    """The 26 unit directions of the bins: a cube's faces, edges and corners seen from its centre."""
    d = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1) if (i, j, k) != (0, 0, 0)], dtype=float)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


_BINS = direction_bins()


def coverage(vectors: np.ndarray, min_count: int = MIN_BIN_SAMPLES) -> float:
    """Share of the 26 direction bins (nearest bin direction) holding at least ``min_count`` of
    the vectors ``(N,3)`` (directions only; the vectors need not be unit)."""
    v = np.asarray(vectors, dtype=float).reshape(-1, 3)
    if len(v) == 0:
        return 0.0
    counts = np.bincount(np.argmax(v @ _BINS.T, axis=1), minlength=len(_BINS))
    return float(np.mean(counts >= min_count))


class MagCalibration:
    """A fitted magnetometer calibration: ``corrected = matrix @ (raw - offset)``, µT.

    Attributes: ``offset`` (3,), ``matrix`` (3,3) symmetric positive definite with det 1,
    ``field_norm_ut`` (the norm of every corrected sample on the fitted ellipsoid), quality
    figures ``coverage`` (0-1, share of 26 direction bins), ``residual_ut`` and ``residual_rel``
    (RMS of ``|corrected| − field_norm_ut``, in µT and relative), ``spread`` (``sqrt(λmin/λmax)``
    of the raw samples' covariance), ``samples`` (used) and ``nonfinite`` (removed), and the
    caller's optional ``node_id``/``clock_id``.
    """

    def __init__(self, offset, matrix, field_norm_ut: float, *, coverage: float = float("nan"),
                 residual_ut: float = float("nan"), residual_rel: float = float("nan"),
                 spread: float = float("nan"), samples: int = 0, nonfinite: int = 0,
                 node_id: str | None = None, clock_id: str | None = None):
        self.offset = np.array(offset, dtype=float).reshape(3)
        self.matrix = np.array(matrix, dtype=float).reshape(3, 3)
        self.field_norm_ut = float(field_norm_ut)
        self.coverage = float(coverage)
        self.residual_ut = float(residual_ut)
        self.residual_rel = float(residual_rel)
        self.spread = float(spread)
        self.samples = int(samples)
        self.nonfinite = int(nonfinite)
        self.node_id = node_id
        self.clock_id = clock_id

    def apply(self, mag) -> np.ndarray:
        """Corrected field (µT) of raw samples ``(N,3)`` or one sample ``(3,)`` (same shape back)."""
        m = np.asarray(mag, dtype=float)
        if m.shape[-1:] != (3,) or m.ndim not in (1, 2):
            raise ValueError(f"mag must be (3,) or (N,3); got {m.shape}")
        return (m - self.offset) @ self.matrix.T

    def to_dict(self) -> dict:
        """JSON-safe dict (plain floats and lists); non-finite quality figures become ``None``."""

        def num(x: float):
            return float(x) if math.isfinite(x) else None

        return {
            "offset_ut": [float(v) for v in self.offset],
            "matrix": [[float(v) for v in row] for row in self.matrix],
            "field_norm_ut": float(self.field_norm_ut),
            "coverage": num(self.coverage),
            "residual_ut": num(self.residual_ut),
            "residual_rel": num(self.residual_rel),
            "spread": num(self.spread),
            "samples": self.samples,
            "nonfinite": self.nonfinite,
            "node_id": self.node_id,
            "clock_id": self.clock_id,
        }

    @classmethod
    def from_dict(cls, data: dict) -> "MagCalibration":
        """The inverse of :meth:`to_dict`; raises ``ValueError`` on a malformed dict."""
        try:
            offset = np.array(data["offset_ut"], dtype=float)
            matrix = np.array(data["matrix"], dtype=float)
            norm = float(data["field_norm_ut"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"not a magnetometer calibration: {exc!r}") from None
        if offset.shape != (3,) or matrix.shape != (3, 3):
            raise ValueError(f"not a magnetometer calibration: offset {offset.shape}, matrix {matrix.shape}")
        if not (np.all(np.isfinite(offset)) and np.all(np.isfinite(matrix)) and math.isfinite(norm)):
            raise ValueError("not a magnetometer calibration: non-finite offset, matrix or norm")

        def num(key):
            v = data.get(key)
            return float("nan") if v is None else float(v)

        return cls(offset, matrix, norm, coverage=num("coverage"), residual_ut=num("residual_ut"),
                   residual_rel=num("residual_rel"), spread=num("spread"), samples=int(data.get("samples", 0)),
                   nonfinite=int(data.get("nonfinite", 0)), node_id=data.get("node_id"), clock_id=data.get("clock_id"))

    def __repr__(self) -> str:
        return (f"MagCalibration(offset={np.round(self.offset, 2).tolist()}, norm={self.field_norm_ut:.2f} µT, "
                f"coverage={self.coverage:.2f}, residual={self.residual_ut:.3f} µT, samples={self.samples})")


# --- the fit -----------------------------------------------------------------------------------


def _design(x: np.ndarray) -> np.ndarray:
    """Rows ``[x², y², z², 2yz, 2xz, 2xy, 2x, 2y, 2z, 1]`` of the general quadric."""
    X, Y, Z = x[:, 0], x[:, 1], x[:, 2]
    one = np.ones(len(x))
    return np.stack([X * X, Y * Y, Z * Z, 2 * Y * Z, 2 * X * Z, 2 * X * Y, 2 * X, 2 * Y, 2 * Z, one], axis=1)


def _quadric_li_griffiths(D: np.ndarray) -> np.ndarray | None:
    """Li & Griffiths (2004) ellipsoid-specific fit, k = 4; ``None`` without a positive eigenvalue."""
    S = D.T @ D
    S11, S12, S22 = S[:6, :6], S[:6, 6:], S[6:, 6:]
    try:
        S22_inv_S21 = np.linalg.solve(S22, S12.T)
    except np.linalg.LinAlgError:
        return None
    T = S11 - S12 @ S22_inv_S21
    C = np.zeros((6, 6))
    C[:3, :3] = np.array([[-1.0, 1.0, 1.0], [1.0, -1.0, 1.0], [1.0, 1.0, -1.0]])
    C[3:, 3:] = -np.eye(3)
    w, V = np.linalg.eig(np.linalg.solve(C, T))
    w = np.real(w)
    V = np.real(V)
    if not np.any(w > 0):
        return None
    v1 = V[:, int(np.argmax(w))]
    v2 = -S22_inv_S21 @ v1
    return np.concatenate([v1, v2])


def _quadric_tls(D: np.ndarray) -> np.ndarray:
    """The unconstrained quadric: the right singular vector of the smallest singular value."""
    return np.linalg.svd(D, full_matrices=False)[2][-1]


def _ellipsoid(v: np.ndarray):
    """``(centre, A/k)`` of quadric coefficients, or ``None`` when they do not describe an ellipsoid."""
    a, b, c, f, g, h, p, q, r, d = v
    A = np.array([[a, h, g], [h, b, f], [g, f, c]])
    bvec = np.array([p, q, r])
    try:
        centre = -np.linalg.solve(A, bvec)
    except np.linalg.LinAlgError:
        return None
    k = centre @ A @ centre - d
    if k == 0 or not np.isfinite(k):
        return None
    Q = A / k
    Q = 0.5 * (Q + Q.T)
    if np.linalg.eigvalsh(Q)[0] <= 0:
        return None
    return centre, Q


def _algebraic(x: np.ndarray, mean: np.ndarray, scale: float, weights: np.ndarray | None):
    """``(offset, L)`` of the algebraic fit of samples ``x`` (conditioned by ``mean`` and ``scale``),
    rows weighted by ``weights``; ``None`` when no ellipsoid fits."""
    D = _design((x - mean) / scale)
    if weights is not None:
        D = D * np.sqrt(weights)[:, None]
    ell = None
    v = _quadric_li_griffiths(D)
    if v is not None:
        ell = _ellipsoid(v)
    if ell is None:
        ell = _ellipsoid(_quadric_tls(D))
    if ell is None:
        return None
    centre_n, Q_n = ell
    return mean + scale * centre_n, _sqrtm_spd(Q_n) / scale


def _balance_weights(directions: np.ndarray) -> np.ndarray:
    """Per-sample weight ``1 / max(count of its bin, floor)``, mean 1: each well-filled direction
    bin carries the same total weight; the floor (a quarter of an even share) keeps a bin with a
    few stray samples from weighing as much as a full one."""
    bins = np.argmax(directions @ _BINS.T, axis=1)
    counts = np.bincount(bins, minlength=len(_BINS)).astype(float)
    floor = 0.25 * len(directions) / len(_BINS)
    w = 1.0 / np.maximum(counts[bins], floor)
    return w / w.mean()


def _sqrtm_spd(Q: np.ndarray) -> np.ndarray:
    w, V = np.linalg.eigh(Q)
    return (V * np.sqrt(w)) @ V.T


_SYM = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))


def _pack(L: np.ndarray) -> np.ndarray:
    return np.array([L[i, j] for i, j in _SYM])


def _unpack(p: np.ndarray) -> np.ndarray:
    L = np.empty((3, 3))
    for v, (i, j) in zip(p, _SYM):
        L[i, j] = L[j, i] = v
    return L


def _radial(x, o, L):
    u = (x - o) @ L.T
    return np.linalg.norm(u, axis=1) - 1.0


def _gauss_newton(x: np.ndarray, o: np.ndarray, L: np.ndarray, iterations: int, weights: np.ndarray | None = None):
    """Refine offset and symmetric ``L`` on ``|L(x−o)| − 1`` (weighted least squares); each step
    kept only if it lowers the weighted cost."""
    sw = np.ones(len(x)) if weights is None else np.sqrt(weights)
    cost = float(np.mean((sw * _radial(x, o, L)) ** 2))
    for _ in range(iterations):
        y = x - o
        u = y @ L.T
        n = np.linalg.norm(u, axis=1)
        n = np.where(n > 1e-12, n, 1e-12)
        r = n - 1.0
        J = np.empty((len(x), 9))
        J[:, :3] = -(u @ L) / n[:, None]
        for col, (i, j) in enumerate(_SYM):
            J[:, 3 + col] = (u[:, i] * y[:, j] + (u[:, j] * y[:, i] if i != j else 0.0)) / n
        step, *_ = np.linalg.lstsq(J * sw[:, None], -r * sw, rcond=None)
        o_new = o + step[:3]
        L_new = _unpack(_pack(L) + step[3:])
        if np.linalg.eigvalsh(L_new)[0] <= 0:
            break
        new_cost = float(np.mean((sw * _radial(x, o_new, L_new)) ** 2))
        if not new_cost < cost:
            break
        improvement = cost - new_cost
        o, L, cost = o_new, L_new, new_cost
        if improvement < 1e-6 * cost:
            break
    return o, L


def _check_axes(x: np.ndarray) -> None:
    names = "xyz"
    n = len(x)
    for axis in range(3):
        col = x[:, axis]
        std = float(np.std(col))
        values, counts = np.unique(col, return_counts=True)
        top = int(np.argmax(counts))
        if std < DEAD_AXIS_STD_UT or counts[top] > STUCK_FRACTION * n:
            raise MagCalibrationError(
                f"dead axis: magnetometer {names[axis]} barely changes (std {std:.3f} µT, "
                f"{100.0 * counts[top] / n:.0f} % of samples at {values[top]:.2f} µT); check the sensor")
        lo, hi = float(col.min()), float(col.max())
        tol = 1e-6 * max(1.0, abs(lo), abs(hi))
        for rail, name in ((hi, "maximum"), (lo, "minimum")):
            share = float(np.mean(np.abs(col - rail) <= tol))
            if share > RAIL_FRACTION:
                raise MagCalibrationError(
                    f"saturated axis: magnetometer {names[axis]} sits at its {name} {rail:.2f} µT in "
                    f"{100.0 * share:.0f} % of samples (limit {100.0 * RAIL_FRACTION:.0f} %); "
                    "the sensor's range is too small for this field")


def fit(mag_samples, *, node_id: str | None = None, clock_id: str | None = None,
        balance: bool = True, refine: bool = False) -> MagCalibration:
    """Hard- and soft-iron calibration from a calibration movement (module docstring).

    ``mag_samples``: ``(N,3)`` raw magnetometer samples, µT, taken while the sensor is turned
    through all directions in a constant field.  Returns a :class:`MagCalibration`; raises
    :class:`MagCalibrationError` with the reason when the samples do not allow a trustworthy fit.
    ``balance`` turns the direction-balanced weights (step 3 of the module docstring) off,
    ``refine=True`` adds the Gauss-Newton refinement (step 4).
    """
    raw = np.asarray(mag_samples, dtype=float)
    if raw.ndim != 2 or raw.shape[1] != 3:
        raise MagCalibrationError(f"magnetometer samples must be (N,3); got {raw.shape}")
    finite = np.all(np.isfinite(raw), axis=1)
    nonfinite = int(len(raw) - np.count_nonzero(finite))
    if len(raw) and nonfinite > MAX_NONFINITE_FRACTION * len(raw):
        raise MagCalibrationError(
            f"non-finite samples: {nonfinite} of {len(raw)} samples are NaN or infinite "
            f"(limit {100.0 * MAX_NONFINITE_FRACTION:.0f} %)")
    x = raw[finite]
    if len(x) < MIN_SAMPLES:
        raise MagCalibrationError(f"too few samples: {len(x)} finite samples, need at least {MIN_SAMPLES}")
    _check_axes(x)

    mean = x.mean(axis=0)
    centred = x - mean
    scale = float(np.sqrt(np.mean(np.sum(centred**2, axis=1))))
    if scale < MIN_RADIUS_UT:
        raise MagCalibrationError(
            f"too few directions: the field hardly changes (RMS {scale:.1f} µT about its mean, need "
            f"{MIN_RADIUS_UT:.0f} µT); the sensor was not turned — turn it through all directions")
    eig = np.linalg.eigvalsh(np.cov(centred.T))
    spread = float(np.sqrt(max(eig[0], 0.0) / eig[-1]))
    if spread < MIN_SPREAD:
        raise MagCalibrationError(
            f"too few directions: the samples span almost only a plane or a line (spread {spread:.2f}, "
            f"need {MIN_SPREAD}); the sensor was turned about one axis only — turn it through all directions")

    o_L = _algebraic(x, mean, scale, None)
    if o_L is not None and balance:
        # direction-balanced weights: every direction bin weighs alike, so that samples
        # clustered in few directions (the sensor held still) do not dominate the fit
        w = _balance_weights((x - o_L[0]) @ o_L[1].T)
        o_L = _algebraic(x, mean, scale, w) or o_L
    else:
        w = None
    if o_L is None:
        box = coverage(x - 0.5 * (x.min(axis=0) + x.max(axis=0)))
        raise MagCalibrationError(
            "not an ellipsoid: the samples do not fit a positive-definite ellipsoid "
            f"(direction coverage about {100.0 * box:.0f} %); turn the sensor through all directions "
            "away from moving iron")
    o, L = o_L
    if refine:
        o, L = _gauss_newton(x, o, L, GAUSS_NEWTON_ITERATIONS, w)
    det = float(np.linalg.det(L))
    if not det > 0:
        raise MagCalibrationError("not an ellipsoid: the refined correction matrix is not positive definite")
    cube = det ** (1.0 / 3.0)
    matrix = L / cube
    norm = 1.0 / cube
    lo, hi = FIELD_NORM_RANGE_UT
    if not lo <= norm <= hi:
        raise MagCalibrationError(
            f"field far from the earth's: fitted field norm {norm:.1f} µT is outside {lo:.0f}-{hi:.0f} µT "
            "(wrong units, a magnet nearby, or a badly scaled sensor)")
    corrected = (x - o) @ matrix.T
    cov = coverage(corrected)
    if cov < MIN_COVERAGE:
        raise MagCalibrationError(
            f"too few directions: the samples cover {100.0 * cov:.0f} % of the 26 direction bins, "
            f"need {100.0 * MIN_COVERAGE:.0f} %; turn the sensor through all directions")
    resid = np.linalg.norm(corrected, axis=1) - norm
    residual_ut = float(np.sqrt(np.mean(resid**2)))
    residual_rel = residual_ut / norm
    if residual_rel > MAX_RESIDUAL_REL:
        raise MagCalibrationError(
            f"residual too large: the samples deviate {residual_ut:.2f} µT RMS ({100.0 * residual_rel:.1f} %) "
            f"from the fitted ellipsoid (limit {100.0 * MAX_RESIDUAL_REL:.0f} %); the field changed during "
            "the movement (iron moving nearby?) or the sensor is faulty")
    return MagCalibration(o, matrix, norm, coverage=cov, residual_ut=residual_ut, residual_rel=residual_rel,
                          spread=spread, samples=len(x), nonfinite=nonfinite, node_id=node_id, clock_id=clock_id)


# --- online tracking of the hard-iron offset ------------------------------------------------------


class HardIronTracker:
    """Follows a slow drift of the hard-iron offset of a :class:`MagCalibration` online.

    ``update(mag) -> corrected``: corrects one raw sample ``(3,)`` (or each row of ``(N,3)``, in
    order) with the current offset, then, when the corrected norm is plausible (within
    ``norm_tol`` of the fitted norm), moves the offset by a gradient step on
    ``½(|matrix·(m − o)| − norm)²``: ``o += g·(|c| − norm)·matrixᵀ·c/|c|`` with
    ``g = 3 / (rate_hz · time_constant_s)`` — with directions spread over the sphere the offset
    error then decays with about ``time_constant_s`` — and the step bounded by
    ``max_drift_ut_s / rate_hz`` µT.  Non-finite samples give non-finite output and no update.
    The matrix and norm stay those of the calibration.  Each sample is one :func:`track_step` of
    one tracker (the rule has one implementation).
    """

    def __init__(self, calibration: MagCalibration, rate_hz: float, time_constant_s: float = TRACK_TIME_CONSTANT_S,
                 norm_tol: float = TRACK_NORM_TOL, max_drift_ut_s: float = TRACK_MAX_DRIFT_UT_S):
        if not rate_hz > 0 or not time_constant_s > 0:
            raise ValueError("rate_hz and time_constant_s must be positive")
        self.calibration = calibration
        self.rate_hz = float(rate_hz)
        self.time_constant_s = float(time_constant_s)
        self.norm_tol = float(norm_tol)
        self.max_drift_ut_s = float(max_drift_ut_s)
        self._o = np.array(calibration.offset, dtype=np.float64).reshape(1, 3)
        self._W = np.asarray(calibration.matrix, dtype=np.float64).reshape(1, 3, 3)
        self._norm = np.array([calibration.field_norm_ut], dtype=np.float64)
        self._dt = np.array([1.0 / self.rate_hz])
        self.updates = 0
        """samples that moved the offset."""

    @property
    def offset(self) -> np.ndarray:
        """The current offset estimate (µT)."""
        return self._o[0].copy()

    def current(self) -> MagCalibration:
        """The calibration with the tracked offset (quality figures those of the original fit)."""
        c = self.calibration
        return MagCalibration(self.offset, c.matrix, c.field_norm_ut, coverage=c.coverage, residual_ut=c.residual_ut,
                              residual_rel=c.residual_rel, spread=c.spread, samples=c.samples,
                              nonfinite=c.nonfinite, node_id=c.node_id, clock_id=c.clock_id)

    def _step(self, m: np.ndarray) -> np.ndarray:
        c, moved = track_step(self._o, self._W, self._norm, m.reshape(1, 3), self._dt,
                              time_constant_s=self.time_constant_s, norm_tol=self.norm_tol,
                              max_drift_ut_s=self.max_drift_ut_s)
        self.updates += int(moved[0])
        return c[0]

    def update(self, mag) -> np.ndarray:
        """Corrected sample(s), µT, same shape as ``mag`` ((3,) or (N,3))."""
        m = np.asarray(mag, dtype=np.float64)
        if m.shape == (3,):
            return self._step(m)
        if m.ndim != 2 or m.shape[1] != 3:
            raise ValueError(f"mag must be (3,) or (N,3); got {m.shape}")
        return np.array([self._step(row) for row in m]).reshape(-1, 3)


def track_step(offset: np.ndarray, matrix: np.ndarray, norm: np.ndarray, mag: np.ndarray, dt: np.ndarray, *,
               time_constant_s: float = TRACK_TIME_CONSTANT_S, norm_tol: float = TRACK_NORM_TOL,
               max_drift_ut_s: float = TRACK_MAX_DRIFT_UT_S) -> tuple[np.ndarray, np.ndarray]:
    """One :class:`HardIronTracker` step of ``K`` independent trackers, one sample each.

    ``offset`` (K,3) float64, updated in place; ``matrix`` (K,3,3), ``norm`` (K,) the calibrations'
    matrices and field norms; ``mag`` (K,3) raw samples (µT); ``dt`` (K,) each sample's interval
    (s), which sets its gain ``3·dt / time_constant_s`` and its step bound ``max_drift_ut_s·dt``
    (with ``dt = 1 / rate_hz`` exactly :class:`HardIronTracker`'s rule).  Returns the samples
    corrected with the offsets before the step (K,3) and which trackers moved (K,) bool; a
    non-finite sample, or one whose corrected norm is implausible, moves nothing.
    """
    c = np.einsum("kij,kj->ki", matrix, mag - offset)
    n = np.sqrt(np.einsum("ki,ki->k", c, c))
    e = n - norm
    with np.errstate(invalid="ignore"):
        ok = (n > 0) & (np.abs(e) <= norm_tol * norm)
    if ok.any():
        dt = np.asarray(dt, dtype=np.float64)
        k = np.where(ok, (3.0 / time_constant_s) * dt * e / np.where(ok, n, 1.0), 0.0)
        s = np.einsum("kji,kj->ki", matrix, np.where(ok[:, None], c, 0.0)) * k[:, None]
        size = np.sqrt(np.einsum("ki,ki->k", s, s))
        limit = max_drift_ut_s * dt
        s *= np.where(size > limit, limit / np.where(size > 0, size, 1.0), 1.0)[:, None]
        offset += s
    return c, ok
