"""FilterBank: many independent two-stage EKFs stepped together with numpy arrays.

One instance per body segment, all suits together.  Each call to :meth:`FilterBank.step`
advances the instances it names by one sample each, every one with its own ``dt``; the others
are untouched.  The arithmetic is the same as the scalar reference ``estimators.ekf.TwoStageEKF``
(see there for the model and the equation numbers of the seed paper) and a test holds the two
to 1e-9 on identical input.

Parameters may be scalars (one tuning for all instances) or, for tuning runs, arrays with one
value per instance.

Two backends run the same step: a compiled C99 kernel (``estimators/_kernel.c``, built at install
time, loaded with ``ctypes.CDLL`` so the GIL is released during a call; one scalar loop per
instance, in place on this bank's state arrays) and the numpy code below, which documents the
arithmetic and is the fallback when the kernel is not built or does not fit (its ABI, source or
state/parameter layout differ: :func:`kernel_status` says why).  ``backend="auto"`` (default) takes
C when it loads, else numpy with one logged warning; a test holds the two (and the scalar
reference) to 1e-9.  :meth:`FilterBank.run` steps a whole series (a recording) in one kernel call.
:meth:`FilterBank.bridge` carries instances across a gap without samples (numpy only: it runs
once per dropout, in place on the arrays the kernel shares).

What the bank shares with the scalar reference (state layout, ranges, Butterworth coefficients,
initial orientation) is in ``estimators.common``.

Long file: one job in over 600 lines — the bank's state and its two steps belong together — the
numpy step documents the arithmetic the kernel repeats, and the kernel glue hands exactly these
arrays over in place; apart, a change of the state would have to be made in two files at once.

This module never imports the server or the API.
"""

from __future__ import annotations

import ctypes
import logging
import threading
from pathlib import Path

import numpy as np

from estimators import native, quaternion as quat
from estimators.common import (
    ACC_RANGE,
    CALM_AT_START,
    FLOAT_PARAMS as _FLOAT_PARAMS,
    GYR_RANGE,
    INIT_HEADING_SIGMA_MAG,
    INIT_HEADING_SIGMA_NOMAG,
    INIT_TILT_SIGMA,
    MAX_DT,
    MIN_DT,
    NOMINAL_DT,
    STATE_FIELDS,
    butter2,
    initial_orientation,
)
from estimators.frames import GRAVITY
from estimators.params import Params

__all__ = ["FilterBank", "kernel_status"]

log = logging.getLogger(__name__)

# ---------------------------------------------------------------- compiled kernel (ctypes)
_KERNEL_ABI = 6  # must equal BODYCAP_KERNEL_ABI in _kernel.c


def layout_mismatch(state_names, param_names) -> str:
    """Why a kernel reporting these state and parameter names cannot serve this bank ("" if it can)."""
    problems = []
    for what, have, want in (("state", state_names, FilterBank._STATE), ("parameters", param_names, _FLOAT_PARAMS)):
        missing, extra = sorted(set(want) - set(have)), sorted(set(have) - set(want))
        if missing or extra:
            problems.append(f"{what}: missing {missing}, unknown {extra}")
    return "; ".join(problems)


class _Kernel:
    """The compiled kernel of ``_kernel.c`` next to this file, loaded on first use, once.

    ``lib`` is the ctypes library (None when it is unusable, ``reason`` then says why);
    ``warned`` records that the fallback to numpy has been logged.  ``dll`` is how the library is
    loaded (``ctypes.CDLL``: the GIL is released during calls; see ``estimators.native``).
    """

    def __init__(self, dll: type[ctypes.CDLL] = ctypes.CDLL) -> None:
        self.dll = dll
        self.lib = None
        self.reason = ""
        self.loaded = False
        self.warned = False

    def get(self):
        if not self.loaded:
            self.loaded = True
            self.lib, self.reason = self._load(self.dll)
        return self.lib

    @staticmethod
    def _load(dll):
        lib, reason = native.load(Path(__file__).resolve().parent, "_kernel", "bodycap_kernel", _KERNEL_ABI,
                                  "compiled kernel", dll=dll)
        if lib is None:
            return None, reason
        name = Path(lib._name).name
        try:
            lib.bodycap_kernel_layout.restype = ctypes.c_char_p
            state_names, param_names = lib.bodycap_kernel_layout().decode().split(";")
        except (AttributeError, ValueError) as exc:
            return None, f"compiled kernel {name} does not describe its layout: {exc}"
        lib.c_state = tuple(state_names.split(","))
        lib.c_params = tuple(param_names.split(","))
        mismatch = layout_mismatch(lib.c_state, lib.c_params)
        if mismatch:
            return None, f"compiled kernel {name} does not know this bank's layout ({mismatch}; update _kernel.c)"
        lib.bodycap_bank_step_args.restype = ctypes.c_int
        lib.bodycap_bank_step_args.argtypes = [ctypes.POINTER(_StepArgs)]
        lib.bodycap_bank_run.restype = ctypes.c_int
        lib.bodycap_bank_run.argtypes = [ctypes.POINTER(_StepArgs), ctypes.c_int64, ctypes.c_void_p,
                                         ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
        return lib, ""


_kernel = _Kernel()


def _load_kernel():
    """The ctypes library of the compiled kernel, or None (the reason in :func:`kernel_status`)."""
    return _kernel.get()


def kernel_status() -> tuple[bool, str]:
    """``(available, reason)`` of the compiled kernel (reason is empty when it is available)."""
    lib = _kernel.get()
    return lib is not None, "" if lib is not None else _kernel.reason


_ptr = native.address
_LAYOUT: dict[str, tuple[tuple[int, ...], np.dtype]] = {}


def _state_layout() -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """State name → (shape of one instance's row, dtype), as :meth:`FilterBank._alloc` makes them."""
    if not _LAYOUT:
        template = FilterBank.__new__(FilterBank)
        FilterBank._alloc(template, 1)
        _LAYOUT.update({name: (getattr(template, name).shape[1:], getattr(template, name).dtype)
                        for name in FilterBank._STATE})
    return _LAYOUT


class _StepArgs(ctypes.Structure):
    """Mirror of ``bodycap_step_args`` in _kernel.c (every field 8 bytes)."""

    _fields_ = [
        ("n", ctypes.c_int64), ("k", ctypes.c_int64), ("idx", ctypes.c_void_p), ("gyr", ctypes.c_void_p),
        ("acc", ctypes.c_void_p), ("mag", ctypes.c_void_p), ("dt", ctypes.c_void_p), ("dt_default", ctypes.c_double),
        ("dt_init", ctypes.c_double), ("estimate_bias", ctypes.c_int64), ("state", ctypes.c_void_p),
        ("prm", ctypes.c_void_p), ("mark", ctypes.c_void_p), ("q_out", ctypes.c_void_p),
    ]


class FilterBank:
    """N independent two-stage EKFs with per-instance masks (see the module docstring)."""

    def __init__(self, rate_hz: float, n: int = 0, params: Params | None = None, backend: str = "auto", **overrides):
        if not (rate_hz > 0 and np.isfinite(rate_hz)):
            raise ValueError(f"rate_hz must be a positive number, got {rate_hz!r}")
        if backend not in ("auto", "c", "numpy"):
            raise ValueError(f"backend must be 'auto', 'c' or 'numpy', got {backend!r}")
        lib = None if backend == "numpy" else _load_kernel()
        if backend == "c" and lib is None:
            raise RuntimeError(f"backend='c' asked for, but {_kernel.reason}")
        if backend == "auto" and lib is None and not _kernel.warned:
            _kernel.warned = True
            log.warning("FilterBank runs its numpy path (slower): %s", _kernel.reason)
        self.backend = "numpy" if lib is None else "c"
        self._lib = lib
        self._c_cache = None
        self._c_lock = threading.Lock()  # the kernel's argument buffers are shared by the calls
        base = params if params is not None else Params()
        scalar_overrides = {k: v for k, v in overrides.items() if np.ndim(v) == 0}
        self.params = base.replace(**scalar_overrides) if scalar_overrides else base
        self._array_params = {k: np.asarray(v, dtype=float) for k, v in overrides.items() if np.ndim(v) > 0}
        unknown = set(self._array_params) - set(_FLOAT_PARAMS)
        if unknown:
            raise TypeError(f"per-instance arrays are only allowed for float parameters, not {sorted(unknown)}")
        self.rate_hz = float(rate_hz)
        if n < 0:
            raise ValueError("n must be >= 0")
        self._alloc(n)
        self.n = n
        self._check_array_params()

    # ----------------------------------------------------------------- state
    def _alloc(self, n: int) -> None:
        self.q = quat.identity((n,))
        self.bias = np.zeros((n, 3))
        self.P = np.zeros((n, 6, 6))
        self.initialized = np.zeros(n, dtype=bool)
        self.gyr_lp = np.zeros((n, 3))
        self.acc_lp = np.zeros((n, 3))
        self.acc_earth_lp = np.zeros((n, 2, 3))  # Butterworth states z1, z2 (earth frame)
        self.rest_t = np.zeros(n)
        self.mag_ref = np.zeros((n, 2))  # (norm, dip)
        self.mag_ref_ok = np.zeros(n, dtype=bool)
        self.mag_cand = np.zeros((n, 2))
        self.mag_cand_t = np.zeros(n)
        self.mag_cand_ok = np.zeros(n, dtype=bool)
        self.mag_calm_t = np.zeros(n)
        self.skipped = np.zeros(n, dtype=np.int64)
        self.mag_skipped = np.zeros(n, dtype=np.int64)
        self.fused = np.zeros(n, dtype=np.int64)
        self.at_rest = np.zeros(n, dtype=bool)
        self.acc_rejected = np.zeros(n, dtype=bool)
        self.mag_disturbed = np.zeros(n, dtype=bool)
        self.heading_age = np.zeros(n)  # s since the magnetometer last corrected heading
        self.heading_seen = np.zeros(n, dtype=bool)  # heading observed at least once

    _STATE = STATE_FIELDS

    def add(self, k: int = 1) -> np.ndarray:
        """Append ``k`` fresh instances; returns their indices."""
        if k < 0:
            raise ValueError("k must be >= 0")
        old = self.n
        fresh = FilterBank.__new__(FilterBank)
        FilterBank._alloc(fresh, k)
        for name in self._STATE:
            arr = getattr(fresh, name)
            setattr(self, name, arr if old == 0 else np.concatenate([getattr(self, name), arr]))
        self.n = old + k
        self._check_array_params()
        return np.arange(old, self.n)

    def _check_array_params(self) -> None:
        for name, arr in self._array_params.items():
            if len(arr) < self.n:
                raise ValueError(f"per-instance parameter {name} has {len(arr)} values for {self.n} instances")

    def reset(self, indices) -> None:
        """Return the given instances to their initial state (counters kept)."""
        idx = np.atleast_1d(np.asarray(indices, dtype=np.intp))
        fresh = FilterBank.__new__(FilterBank)
        FilterBank._alloc(fresh, len(idx))
        for name in self._STATE:
            if name in ("skipped", "mag_skipped", "fused"):
                continue
            getattr(self, name)[idx] = getattr(fresh, name)

    def bridge(self, indices, gap_s) -> None:
        """Carry instances ``indices`` across ``gap_s`` seconds without samples (scalar or (k,)).

        Orientation, bias, magnetic reference and low-pass states are kept; the covariance takes
        the time update of a sensor that did not turn (``F`` with ``ω − δ = 0``) plus the process
        noise of the whole gap; the rest detector starts again and ``heading_age`` grows by the
        gap.  Uninitialised instances and gaps that are not positive finite numbers are left
        alone.  A gap up to ``MAX_DT`` needs no bridge: the next sample's ``dt`` covers it.  The
        same numbers as ``TwoStageEKF.bridge`` (numpy on the arrays the kernel shares in place).
        """
        idx = np.atleast_1d(np.asarray(indices, dtype=np.intp))
        gap = np.broadcast_to(np.asarray(gap_s, dtype=float), idx.shape)
        ok = self.initialized[idx] & np.isfinite(gap) & (gap > 0.0)
        if len(set(idx.tolist())) != len(idx):
            raise ValueError("bridge: an instance listed twice")
        idx, gap = idx[ok], gap[ok]
        if len(idx) == 0:
            return
        scale = gap / NOMINAL_DT
        qa = np.asarray(self._param("gyr_noise", idx)) ** 2 * scale
        qb = np.asarray(self._param("bias_walk", idx)) ** 2 * scale if self.params.estimate_bias else np.zeros(len(idx))
        G = -quat.to_matrix(self.q[idx]) * gap[:, None, None]
        self.P[idx] = self._propagate(self.P[idx], G, qa, qb)
        self.rest_t[idx] = 0.0
        self.at_rest[idx] = False
        self.heading_age[idx] += gap

    @staticmethod
    def _propagate(P, G, qa, qb):
        """``F P Fᵀ + Q`` per instance, ``F = [[I, G], [0, I]]``, ``Q = diag(qa·I, qb·I)`` (new array)."""
        A = P[:, :3, :3]
        B = P[:, :3, 3:]
        C = P[:, 3:, 3:]
        GC = G @ C
        A_new = A + G @ np.swapaxes(B, 1, 2) + B @ np.swapaxes(G, 1, 2) + GC @ np.swapaxes(G, 1, 2)
        B_new = B + GC
        eye3 = np.eye(3)
        out = np.empty(P.shape)
        out[:, :3, :3] = A_new + np.asarray(qa)[..., None, None] * eye3
        out[:, :3, 3:] = B_new
        out[:, 3:, :3] = np.swapaxes(B_new, 1, 2)
        out[:, 3:, 3:] = C + np.asarray(qb)[..., None, None] * eye3
        return out

    def _param(self, name: str, idx: np.ndarray):
        arr = self._array_params.get(name)
        return getattr(self.params, name) if arr is None else arr[idx]

    # ------------------------------------------------------------------ step
    def step(self, indices, gyr, acc, mag=None, dt=None) -> np.ndarray:
        """Advance instances ``indices`` by one sample each; returns their quaternions (k,4).

        ``gyr``/``acc``: (k,3); ``mag``: (k,3) with NaN rows where absent, or None;
        ``dt``: (k,) seconds (None: 1/rate_hz).  Invalid samples are skipped and counted.
        """
        if self._lib is not None:
            out = self._step_c(indices, gyr, acc, mag, dt)
            if out is not None:
                return out
        return self._step_numpy(indices, gyr, acc, mag, dt)

    def step_series(self, indices, gyr, acc, mag=None, dt=None) -> np.ndarray:
        """:meth:`step` of the same instances on each row of a series; returns (T,k,4).

        ``gyr``/``acc``: (T,k,3); ``mag``: (T,k,3) with NaN rows where absent, or None; ``dt``:
        (T,k) seconds, or None.  The same numbers as T calls of :meth:`step` (see :meth:`run`).
        """
        return self.run(indices, gyr, acc, mag, dt)["q"]

    def run(self, indices, gyr, acc, mag=None, dt=None, keep=()) -> dict[str, np.ndarray]:
        """A whole series through instances ``indices``: T rows of :meth:`step`, in one call.

        Inputs as :meth:`step_series`.  Returns ``{"q": (T,k,4)}`` — what each step reports —
        plus, per name in ``keep``, the instances' values after each row: ``"q_state"`` (T,k,4,
        the filter states, without the output lead), ``"P_att"`` (T,k,3,3, the attitude block
        of the covariance), ``"bias"`` (T,k,3), ``"P_full"`` (T,k,6,6, the whole covariance; the
        fixed-interval smoother's input).  With the compiled kernel the whole series is one
        call (``bodycap_bank_run``, no Python per sample, the GIL released); else the numpy step
        runs row by row.  Both give the numbers of T calls of :meth:`step`.
        """
        unknown = set(keep) - {"q_state", "P_att", "bias", "P_full"}
        if unknown:
            raise ValueError(f"keep: unknown outputs {sorted(unknown)}; choose from q_state, P_att, bias, P_full")
        idx = np.asarray(indices, dtype=np.intp).reshape(-1)
        k = len(idx)
        gyr = np.ascontiguousarray(gyr, dtype=np.float64).reshape(-1, k, 3)
        T = gyr.shape[0]
        acc = np.ascontiguousarray(acc, dtype=np.float64).reshape(T, k, 3)
        mag = None if mag is None else np.ascontiguousarray(mag, dtype=np.float64).reshape(T, k, 3)
        dt = None if dt is None else np.ascontiguousarray(np.broadcast_to(np.asarray(dt, dtype=np.float64), (T, k)))
        shapes = {"q": (4,), "q_state": (4,), "P_att": (3, 3), "bias": (3,), "P_full": (6, 6)}
        out = {name: np.empty((T, k) + shapes[name]) for name in ("q", *keep)}
        if T == 0 or k == 0:
            return out
        if self._lib is not None:
            with self._c_lock:
                done = self._run_c(idx, gyr, acc, mag, dt, out)
            if done:
                return out
        for j in range(T):
            out["q"][j] = self.step(idx, gyr[j], acc[j], None if mag is None else mag[j], None if dt is None else dt[j])
            if "q_state" in out:
                out["q_state"][j] = self.q[idx]
            if "P_att" in out:
                out["P_att"][j] = self.P[idx, :3, :3]
            if "bias" in out:
                out["bias"][j] = self.bias[idx]
            if "P_full" in out:
                out["P_full"][j] = self.P[idx]
        return out

    def _run_c(self, idx, gyr, acc, mag, dt, out) -> bool:
        """The series through ``bodycap_bank_run``; False (nothing changed) when numpy's semantics
        apply (an index out of range or listed twice, or state the kernel cannot take)."""
        T, k = gyr.shape[:2]
        prepared = self._c_prepare(k)
        if prepared is None:
            return False
        idx64 = np.ascontiguousarray(idx, dtype=np.int64)
        args = _StepArgs.from_buffer_copy(prepared[0]["args"])  # the state/parameter pointers of the cache
        args.k = k
        args.dt_default = args.dt_init = 1.0 / self.rate_hz
        args.idx, args.gyr, args.acc, args.q_out = _ptr(idx64), _ptr(gyr), _ptr(acc), _ptr(out["q"])
        args.mag = None if mag is None else _ptr(mag)
        args.dt = None if dt is None else _ptr(dt)
        extra = [_ptr(out[name]) if name in out else None for name in ("q_state", "P_att", "bias", "P_full")]
        return self._lib.bodycap_bank_run(ctypes.byref(args), T, *extra) == 0

    def __getstate__(self):
        # the kernel's pointers belong to this object's arrays: a copy builds its own
        state = dict(self.__dict__)
        for name in ("_lib", "_c_cache", "_c_lock"):
            state.pop(name, None)
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        lib = _load_kernel() if state.get("backend") == "c" else None
        object.__setattr__(self, "backend", "c" if lib is not None else "numpy")
        object.__setattr__(self, "_lib", lib)
        object.__setattr__(self, "_c_cache", None)
        object.__setattr__(self, "_c_lock", threading.Lock())

    def __setattr__(self, name, value):
        # replacing a state array, the size or the tuning invalidates the kernel's pointers
        if name in _C_INVALIDATES:
            object.__setattr__(self, "_c_cache", None)
        object.__setattr__(self, name, value)

    def _c_prepare(self, k: int):
        """The kernel's argument struct for ``k`` samples, with buffers kept between calls.

        State arrays are handed over in place (coerced to C-contiguous arrays of their dtype
        first); scalar parameters are broadcast to length n once.  Rebuilt after ``add()``, a
        replaced state array or new ``params``; None when the state cannot go to C (numpy runs).
        """
        cache = self._c_cache
        if cache is None:
            cache = self._c_build()
            if cache is None:
                return None
        if k > cache["cap"]:
            self._c_grow(cache, max(k, 2 * cache["cap"]))
        views = cache["views"].get(k)
        if views is None:
            views = tuple(buf[:k] for buf in cache["bufs"])
            cache["views"][k] = views
        return cache, views

    def _c_build(self):
        lib = self._lib
        n = self.n
        layout = _state_layout()
        arrays = []
        for name in lib.c_state:
            arr = getattr(self, name)
            row_shape, dtype = layout[name]
            if not isinstance(arr, np.ndarray) or arr.shape != (n,) + row_shape:
                return None
            if arr.dtype != dtype or not arr.flags.c_contiguous:
                arr = np.ascontiguousarray(arr, dtype=dtype)
                object.__setattr__(self, name, arr)
            if not arr.flags.writeable:
                return None
            arrays.append(arr)
        # scalar parameters broadcast into the rows of one block; per-instance arrays handed over
        # themselves (a live view when they are contiguous float64 already)
        block = np.empty((len(lib.c_params), max(n, 1)))
        block[:] = np.array([float(getattr(self.params, name)) for name in lib.c_params])[:, None]
        base, row = _ptr(block), block.strides[0]
        param_addr = [base + j * row for j in range(len(lib.c_params))]
        params = [block]
        for j, name in enumerate(lib.c_params):
            arr = self._array_params.get(name)
            if arr is None:
                continue
            if arr.ndim != 1 or len(arr) < n:
                return None
            params.append(np.ascontiguousarray(arr[:n], dtype=np.float64))
            param_addr[j] = _ptr(params[-1])
        state_ptrs = (ctypes.c_void_p * len(arrays))(*[_ptr(a) for a in arrays])
        param_ptrs = (ctypes.c_void_p * len(param_addr))(*param_addr)
        mark = np.zeros(max(n, 1), dtype=np.uint8)
        args = _StepArgs()
        args.n = n
        args.estimate_bias = int(bool(self.params.estimate_bias))
        args.state = ctypes.addressof(state_ptrs)
        args.prm = ctypes.addressof(param_ptrs)
        args.mark = _ptr(mark)
        cache = {
            "args": args, "ref": ctypes.byref(args), "keep": (arrays, params, mark, state_ptrs, param_ptrs),
            "cap": 0, "bufs": (), "views": {}, "mag": 0, "dt": 0,
        }
        self._c_grow(cache, max(n, 1))
        object.__setattr__(self, "_c_cache", cache)
        return cache

    @staticmethod
    def _c_grow(cache, cap: int) -> None:
        bufs = (np.zeros(cap, np.int64), np.zeros((cap, 3)), np.zeros((cap, 3)), np.zeros((cap, 3)), np.zeros(cap),
                np.zeros((cap, 4)))
        args = cache["args"]
        args.idx, args.gyr, args.acc, args.q_out = _ptr(bufs[0]), _ptr(bufs[1]), _ptr(bufs[2]), _ptr(bufs[5])
        cache.update(cap=cap, bufs=bufs, views={}, mag=_ptr(bufs[3]), dt=_ptr(bufs[4]))

    def _step_c(self, indices, gyr, acc, mag, dt):
        """The compiled step; None when this call must take the numpy path (its semantics then apply)."""
        with self._c_lock:
            return self._step_c_locked(indices, gyr, acc, mag, dt)

    def _step_c_locked(self, indices, gyr, acc, mag, dt):
        if type(indices) is not np.ndarray or indices.ndim != 1:
            indices = np.asarray(indices, dtype=np.intp)
            if indices.ndim > 1:
                return None
            indices = indices.reshape(-1)
        k = indices.shape[0]
        prepared = self._c_prepare(k)
        if prepared is None:
            return None
        cache, (iv, gv, av, mv, dv, ov) = prepared
        args = cache["args"]
        np.copyto(iv, indices, casting="unsafe")
        np.copyto(gv, gyr if type(gyr) is np.ndarray and gyr.shape == (k, 3) else
                  np.asarray(gyr, dtype=float).reshape(k, 3), casting="unsafe")
        np.copyto(av, acc if type(acc) is np.ndarray and acc.shape == (k, 3) else
                  np.asarray(acc, dtype=float).reshape(k, 3), casting="unsafe")
        if mag is None:
            args.mag = None
        else:
            np.copyto(mv, mag if type(mag) is np.ndarray and mag.shape == (k, 3) else
                      np.asarray(mag, dtype=float).reshape(k, 3), casting="unsafe")
            args.mag = cache["mag"]
        if dt is None:
            args.dt = None
        else:
            np.copyto(dv, dt if type(dt) is np.ndarray and dt.shape == (k,) else
                      np.broadcast_to(np.asarray(dt, dtype=float), (k,)), casting="unsafe")
            args.dt = cache["dt"]
        args.k = k
        args.dt_default = args.dt_init = 1.0 / self.rate_hz
        if self._lib.bodycap_bank_step_args(cache["ref"]) != 0:
            return None  # an index out of range or listed twice: nothing changed, numpy's semantics apply
        return ov.copy()

    def _step_numpy(self, indices, gyr, acc, mag=None, dt=None) -> np.ndarray:
        """The numpy step (documents the arithmetic; the fallback of the compiled kernel)."""
        idx = np.atleast_1d(np.asarray(indices, dtype=np.intp))
        k = len(idx)
        gyr = np.asarray(gyr, dtype=float).reshape(k, 3)
        acc = np.asarray(acc, dtype=float).reshape(k, 3)
        mag = np.full((k, 3), np.nan) if mag is None else np.asarray(mag, dtype=float).reshape(k, 3)
        dt = np.full(k, 1.0 / self.rate_hz) if dt is None else np.broadcast_to(np.asarray(dt, dtype=float), (k,))

        with np.errstate(invalid="ignore", over="ignore"):
            gn = np.linalg.norm(gyr, axis=1)
            an = np.linalg.norm(acc, axis=1)
            valid = (
                np.isfinite(gn) & np.isfinite(an) & np.isfinite(dt)
                & (gn <= GYR_RANGE) & (an <= ACC_RANGE) & (an > 1e-6)
                & (dt >= MIN_DT) & (dt <= MAX_DT)
            )
            mn = np.linalg.norm(mag, axis=1)
            mag_ok = valid & np.isfinite(mn) & (mn > 1e-6)
        self.skipped[idx[~valid]] += 1
        # a mag row that was given (not all-NaN "absent") but is unusable counts as a mag skip
        given = ~np.all(np.isnan(mag), axis=1)
        self.mag_skipped[idx[valid & given & ~mag_ok]] += 1

        init = valid & ~self.initialized[idx]
        if np.any(init):
            self._initialize(idx[init], acc[init], np.where(mag_ok[init, None], mag[init], np.nan))
        run = valid & ~init
        if np.any(run):
            sel = idx[run]
            self._update(sel, gyr[run], acc[run], an[run], mag[run], mn[run], mag_ok[run], dt[run])
            self.fused[sel] += 1
        self.fused[idx[init]] += 1
        return self._output(idx, gyr, dt, valid)

    def _output(self, idx, gyr, dt, valid) -> np.ndarray:
        """What ``step`` reports: the state carried forward by ``output_lead`` sample periods
        along the current rate (``q ⊗ exp((ω − δ)·lead·Δt)``); skipped samples report the state."""
        q = self.q[idx]
        h = np.where(valid, np.asarray(self._param("output_lead", idx), dtype=float) * dt, 0.0)
        w = np.where(valid[:, None], gyr - self.bias[idx], 0.0)
        return quat.normalize(quat.multiply(q, quat.exp_map(w * h[:, None])))

    def _initialize(self, idx, acc, mag) -> None:
        q0, has_heading = initial_orientation(acc, mag)
        self.q[idx] = q0
        self.bias[idx] = 0.0
        P = np.zeros((len(idx), 6, 6))
        P[:, 0, 0] = P[:, 1, 1] = INIT_TILT_SIGMA**2
        P[:, 2, 2] = np.where(has_heading, INIT_HEADING_SIGMA_MAG, INIT_HEADING_SIGMA_NOMAG) ** 2
        b0 = self._param("bias_sigma0", idx)
        for i in (3, 4, 5):
            P[:, i, i] = b0**2
        self.P[idx] = P
        self.initialized[idx] = True
        self.gyr_lp[idx] = 0.0
        self.acc_lp[idx] = acc
        b0, _, b2, _, a2 = butter2(self._param("acc_tau", idx), 1.0 / self.rate_hz)
        x0 = quat.rotate(q0, acc)  # start the low-pass at steady state on the first sample
        self.acc_earth_lp[idx, 0] = (1.0 - np.asarray(b0))[..., None] * x0
        self.acc_earth_lp[idx, 1] = (np.asarray(b2) - np.asarray(a2))[..., None] * x0
        self.mag_calm_t[idx] = CALM_AT_START
        self.heading_age[idx] = 0.0
        self.heading_seen[idx] = has_heading

    @staticmethod
    def _scalar_update(P, delta, i, sign, innovation, r, keep, use):
        """One scalar EKF update with h = sign·e_i, in place on ``P`` (k,6,6) and ``delta`` (k,6).

        ``keep`` (6,) zeroes gain rows (the two-stage split), ``use`` (k,) selects the instances
        that take the measurement (the others get a zero gain and stay bit-for-bit unchanged).
        Joseph form, valid for the row-masked gain: P ← (I − K hᵀ) P (I − K hᵀ)ᵀ + r K Kᵀ,
        i.e. ``P += (S·K − s·Pᵢ) Kᵀ − s·K Pᵢᵀ`` with S = Pᵢᵢ + r.
        """
        Pi = P[:, :, i].copy()  # P h / sign (a copy: P changes below)
        S = P[:, i, i] + np.where(use, r, 1.0)  # unused rows may carry NaN noise figures
        K = (sign / S)[:, None] * Pi * keep * use[:, None]
        nu = np.where(use, innovation, 0.0) - sign * delta[:, i]
        delta += K * nu[:, None]
        P += (S[:, None] * K - sign * Pi)[:, :, None] * K[:, None, :]
        P -= (sign * K)[:, :, None] * Pi[:, None, :]

    def _update(self, idx, gyr, acc, an, mag, mn, mag_ok, dt) -> None:
        p = lambda name: self._param(name, idx)  # noqa: E731
        q = self.q[idx]
        b = self.bias[idx]
        P = self.P[idx]
        k = len(idx)
        scale_proc = dt / NOMINAL_DT
        scale_meas = NOMINAL_DT / dt

        # rest detector: deviations from low-passed gyro and accelerometer
        alpha = (dt / (p("rest_lp_tau") + dt))[:, None]
        gyr_lp = self.gyr_lp[idx] + alpha * (gyr - self.gyr_lp[idx])
        acc_lp = self.acc_lp[idx] + alpha * (acc - self.acc_lp[idx])
        still = (
            (np.linalg.norm(gyr - gyr_lp, axis=1) < p("rest_gyr"))
            & (np.linalg.norm(gyr_lp, axis=1) < p("rest_gyr_max"))
            & (np.linalg.norm(acc - acc_lp, axis=1) < p("rest_acc"))
        )
        rest_t = np.where(still, self.rest_t[idx] + dt, 0.0)
        at_rest = rest_t >= p("rest_time")

        # time update, eqs. (10)-(13) in error-state form: q ← q ⊗ exp((ω − δ)Δt)
        R = quat.to_matrix(q)
        omega = gyr - b
        q = quat.multiply(q, quat.exp_map(omega * dt[:, None]))
        G = -R * dt[:, None, None]  # ∂δθ/∂δb (earth-frame attitude error)
        qa = p("gyr_noise") ** 2 * scale_proc
        qb = p("bias_walk") ** 2 * scale_proc if self.params.estimate_bias else 0.0
        P = self._propagate(P, G, qa, qb)

        bias_keep = 1.0 if self.params.estimate_bias else 0.0
        # stage 1: accelerometer, tilt only (eqs. 14, 17-20): innovation = horizontal part of
        # the low-passed up direction in the earth frame; gain rows of heading zeroed
        b0, b1, b2, a1, a2 = (np.asarray(c)[..., None] for c in butter2(p("acc_tau"), dt))
        lp = self.acc_earth_lp[idx]
        x = quat.rotate(q, acc)
        y = b0 * x + lp[:, 0]
        acc_e = np.stack([b1 * x - a1 * y + lp[:, 1], b2 * x - a2 * y], axis=1)  # new states
        up_e = y / np.linalg.norm(y, axis=1, keepdims=True)
        dev = np.abs(np.linalg.norm(y, axis=1) - GRAVITY)  # eq. (17) on the low-passed specific force
        r1 = (p("acc_noise") ** 2 + p("acc_adapt") * dev) * scale_meas
        use_acc = dev <= p("acc_reject")
        delta = np.zeros((k, 6))
        keep1 = np.array([1.0, 1.0, 0.0, bias_keep, bias_keep, bias_keep])
        self._scalar_update(P, delta, 1, -1.0, up_e[:, 0], r1, keep1, use_acc)
        self._scalar_update(P, delta, 0, 1.0, up_e[:, 1], r1, keep1, use_acc)
        rot = quat.exp_map(delta[:, :3])
        q = quat.normalize(quat.multiply(rot, q))
        acc_e = quat.rotate(rot[:, None, :], acc_e)  # the low-pass state follows the corrected frame
        b = b + delta[:, 3:]

        # stage 2: magnetometer, heading only (eq. 16): innovation = heading of the measured
        # field in the earth frame; gain rows of tilt zeroed; adaptive R2 from norm and dip
        m_e = quat.rotate(q, np.where(mag_ok[:, None], mag, 0.0))  # unusable rows: zeros, masked below
        horiz = np.hypot(m_e[:, 0], m_e[:, 1])
        mag_ok = mag_ok & (horiz > 1e-6 * np.maximum(mn, 1e-12))
        safe_mn = np.where(mag_ok, mn, 1.0)
        dip = np.arcsin(np.clip(m_e[:, 2] / safe_mn, -1.0, 1.0))
        meas = np.stack([mn, dip], axis=1)
        ref = self.mag_ref[idx]
        ref_ok = self.mag_ref_ok[idx]
        first = mag_ok & ~ref_ok
        ref = np.where(first[:, None], meas, ref)
        ref_ok = ref_ok | first
        ref_norm = np.maximum(ref[:, 0], 1e-9)
        d2 = ((mn - ref[:, 0]) / (ref_norm * p("mag_norm_tol"))) ** 2 + ((dip - ref[:, 1]) / p("mag_dip_tol")) ** 2
        calm = mag_ok & (d2 <= p("mag_reject") ** 2)
        disturbed = mag_ok & ~calm
        calm_t = np.where(calm, self.mag_calm_t[idx] + dt, np.where(disturbed, 0.0, self.mag_calm_t[idx]))
        use_mag = calm & (calm_t >= p("mag_settle_s"))
        # undisturbed: the reference follows slowly; disturbed: a stable new field is accepted
        beta = (dt / (p("mag_ref_tau") + dt))[:, None]
        ref = np.where(use_mag[:, None], ref + beta * (meas - ref), ref)
        cand = self.mag_cand[idx]
        cand_t = self.mag_cand_t[idx]
        cand_norm = np.maximum(cand[:, 0], 1e-9)
        cand_d2 = ((mn - cand[:, 0]) / (cand_norm * p("mag_norm_tol"))) ** 2 + ((dip - cand[:, 1]) / p("mag_dip_tol")) ** 2
        same = disturbed & self.mag_cand_ok[idx] & (cand_d2 <= p("mag_reject") ** 2)
        cand = np.where(same[:, None], cand + beta * (meas - cand), np.where(disturbed[:, None], meas, cand))
        turning = np.linalg.norm(gyr - b, axis=1) >= p("mag_new_min_gyr")
        cand_t = np.where(same, cand_t + np.where(turning, dt, 0.0), 0.0)
        cand_ok = disturbed
        accept = disturbed & (cand_t >= p("mag_new_field_s"))
        ref = np.where(accept[:, None], cand, ref)
        use_mag = use_mag | accept
        cand_t = np.where(accept, 0.0, cand_t)
        r2 = p("mag_noise") ** 2 * (1.0 + p("mag_adapt") * np.where(accept, 0.0, d2)) * scale_meas
        delta = np.zeros((k, 6))
        keep2 = np.array([0.0, 0.0, 1.0, bias_keep, bias_keep, bias_keep])
        psi = np.arctan2(m_e[:, 0], m_e[:, 1])
        self._scalar_update(P, delta, 2, 1.0, psi, r2, keep2, use_mag)
        rot = quat.exp_map(delta[:, :3])
        q = quat.normalize(quat.multiply(rot, q))
        acc_e = quat.rotate(rot[:, None, :], acc_e)
        b = b + delta[:, 3:]

        # at rest the gyroscope measures its bias directly: z = ω − δ, H = [0 I]
        if self.params.estimate_bias and np.any(at_rest):
            dr = np.zeros((k, 6))
            rr = p("rest_bias_noise") ** 2 * scale_meas
            innov = gyr - b
            keep_all = np.ones(6)
            for j in range(3):
                self._scalar_update(P, dr, 3 + j, 1.0, innov[:, j], rr, keep_all, at_rest)
            rot = quat.exp_map(dr[:, :3])
            q = np.where(at_rest[:, None], quat.normalize(quat.multiply(rot, q)), q)
            acc_e = np.where(at_rest[:, None, None], quat.rotate(rot[:, None, :], acc_e), acc_e)
            b = b + dr[:, 3:]

        P = 0.5 * (P + np.swapaxes(P, 1, 2))
        self.q[idx] = q
        self.bias[idx] = b
        self.P[idx] = P
        self.gyr_lp[idx] = gyr_lp
        self.acc_lp[idx] = acc_lp
        self.acc_earth_lp[idx] = acc_e
        self.rest_t[idx] = rest_t
        self.at_rest[idx] = at_rest
        self.acc_rejected[idx] = ~use_acc
        self.mag_disturbed[idx] = disturbed & ~accept
        self.mag_ref[idx] = ref
        self.mag_ref_ok[idx] = ref_ok
        self.mag_cand[idx] = cand
        self.mag_cand_t[idx] = cand_t
        self.mag_cand_ok[idx] = cand_ok & ~accept
        self.mag_calm_t[idx] = np.where(accept, p("mag_settle_s"), calm_t)
        self.heading_age[idx] = np.where(use_mag, 0.0, self.heading_age[idx] + dt)
        self.heading_seen[idx] = self.heading_seen[idx] | use_mag


# attributes whose change invalidates the pointers handed to the kernel
_C_INVALIDATES = frozenset(FilterBank._STATE) | {"n", "params", "_array_params", "_lib"}
