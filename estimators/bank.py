"""FilterBank: many independent two-stage EKFs stepped together, on the compiled kernel.

One instance per body segment, all suits together.  Each call to :meth:`FilterBank.step`
advances the instances it names by one sample each, every one with its own ``dt``; the others
are untouched.  The state of every instance lives in this bank's numpy arrays (one row per
instance, the fields of ``estimators.ekf.State``), which callers read directly (health, the
smoother) and which the compiled C99 kernel (``estimators/_kernel.c``, built at install time,
loaded with ``ctypes.CDLL`` so the GIL is released during a call) steps in place.
:meth:`FilterBank.run` steps a whole series (a recording) in one kernel call.

The filter exists twice: the kernel and the readable scalar reference
``estimators.ekf.TwoStageEKF`` (see there for the model and the equation numbers of the seed
paper); tests hold the two to 1e-9 on identical input.  Where the kernel cannot serve (not
built, built from another source, another ABI or state/parameter layout: :func:`kernel_status`
says why), the bank runs one scalar reference per instance on the same arrays — the same
numbers, 30–500 times slower (N = 1 to 1024) — with one logged warning; ``backend="python"``
asks for that path, ``backend="c"`` refuses to run without the kernel, ``backend="auto"``
(default) takes the kernel when it loads.  :meth:`FilterBank.bridge` (once per link dropout)
always runs the scalar reference's bridge on the instances' rows.  Index lists are checked the
same way on both paths: negative indices count from the end, one out of range or listed twice
is refused before anything changes.  On import the bank hands itself to ``estimators.ekf``
(``use_compiled_bank``), so that ``TwoStageEKF`` runs as one bank instance on the kernel while
``ekf`` itself never imports the bank.

Parameters may be scalars (one tuning for all instances) or, for tuning runs, arrays with one
value per instance.  The state layout and the kernel's parameter order are in
``estimators.common`` (``STATE_FIELDS``, ``FLOAT_PARAMS``); a test parses ``_kernel.c`` and
holds its tables and constants to them, and the bank compares the names the kernel reports
when it loads it.

This module never imports the server or the API.
"""

from __future__ import annotations

import ctypes
import logging
import math
import threading
from pathlib import Path

import numpy as np

from estimators import native
from estimators.common import FLOAT_PARAMS as _FLOAT_PARAMS, STATE_FIELDS
from estimators import ekf
from estimators.ekf import State, TwoStageEKF, _plain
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
    ``warned`` records that the fallback to the scalar reference has been logged.  ``dll`` is how the library is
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


FALLBACK = ("FilterBank runs one scalar reference (estimators.ekf.TwoStageEKF) per instance instead: "
            "the same numbers, 30-500 times slower")


def kernel_status() -> tuple[bool, str]:
    """``(available, reason)`` of the compiled kernel.

    The reason is empty when the kernel is available; else it says why not and that
    ``FilterBank`` falls back to one scalar reference per instance (:data:`FALLBACK`).
    """
    lib = _kernel.get()
    return lib is not None, "" if lib is not None else f"{_kernel.reason}; {FALLBACK}"


_ptr = native.address


class _StepArgs(ctypes.Structure):
    """Mirror of ``bodycap_step_args`` in _kernel.c (every field 8 bytes)."""

    _fields_ = [
        ("n", ctypes.c_int64), ("k", ctypes.c_int64), ("idx", ctypes.c_void_p), ("gyr", ctypes.c_void_p),
        ("acc", ctypes.c_void_p), ("mag", ctypes.c_void_p), ("dt", ctypes.c_void_p), ("dt_default", ctypes.c_double),
        ("dt_init", ctypes.c_double), ("estimate_bias", ctypes.c_int64), ("state", ctypes.c_void_p),
        ("prm", ctypes.c_void_p), ("mark", ctypes.c_void_p), ("q_out", ctypes.c_void_p),
    ]


_INITIAL: dict[str, np.ndarray] = {}


def _initial_rows() -> dict[str, np.ndarray]:
    """State name → one instance's row at the start: ``State()``'s defaults as arrays
    (float64, bool, and int64 for the counters), the single definition of the initial state."""
    if not _INITIAL:
        fresh = State()
        for name in STATE_FIELDS:
            value = getattr(fresh, name)
            dtype = np.int64 if type(value) is int else (bool if type(value) is bool else np.float64)
            _INITIAL[name] = np.asarray(value, dtype=dtype)
    return _INITIAL


class FilterBank:
    """N independent two-stage EKFs with per-instance masks (see the module docstring)."""

    def __init__(self, rate_hz: float, n: int = 0, params: Params | None = None, backend: str = "auto", **overrides):
        if not (rate_hz > 0 and np.isfinite(rate_hz)):
            raise ValueError(f"rate_hz must be a positive number, got {rate_hz!r}")
        if backend not in ("auto", "c", "python"):
            raise ValueError(f"backend must be 'auto', 'c' or 'python', got {backend!r}")
        lib = None if backend == "python" else _load_kernel()
        if backend == "c" and lib is None:
            raise RuntimeError(f"backend='c' asked for, but {_kernel.reason}")
        if backend == "auto" and lib is None and not _kernel.warned:
            _kernel.warned = True
            log.warning("%s; %s", _kernel.reason, FALLBACK)
        self.backend = "python" if lib is None else "c"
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
        """One row per instance of every ``State`` field, holding the field's initial value."""
        for name, value in _initial_rows().items():
            setattr(self, name, np.repeat(value[None], n, axis=0))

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

        ``TwoStageEKF.bridge`` on each instance's row: orientation, bias, magnetic reference and
        low-pass states are kept; the covariance takes the time update of a sensor that did not
        turn plus the process noise of the whole gap; the rest detector starts again and
        ``heading_age`` grows by the gap.  Uninitialised instances and gaps that are not
        positive finite numbers are left alone.  A gap up to ``MAX_DT`` needs no bridge: the
        next sample's ``dt`` covers it.  Runs once per dropout, in place on the rows the kernel
        shares.
        """
        idx = self._indices(indices)
        gap = np.broadcast_to(np.asarray(gap_s, dtype=float), idx.shape)
        for i, g in zip(idx.tolist(), gap.tolist()):
            if self.initialized[i] and math.isfinite(g) and g > 0.0:
                f = self._reference(i)
                self._load_row(f, i)
                f.bridge(g)
                self._store_row(f, i)

    def _param(self, name: str, idx: np.ndarray):
        arr = self._array_params.get(name)
        return getattr(self.params, name) if arr is None else arr[idx]

    # ------------------------------------------------------ scalar reference per instance
    def _indices(self, indices) -> np.ndarray:
        """``indices`` as a checked 1-D array of instance numbers (negative ones count from the end).

        An index out of range raises ``IndexError``, one listed twice ``ValueError``: before
        anything changed.
        """
        idx = np.asarray(indices)
        if idx.ndim > 1:
            raise ValueError(f"indices must be one-dimensional, got shape {idx.shape}")
        idx = np.atleast_1d(idx).astype(np.intp)
        if np.any((idx < -self.n) | (idx >= self.n)):
            raise IndexError(f"instance index out of range for a bank of {self.n}: {idx.tolist()}")
        idx = np.where(idx < 0, idx + self.n, idx)
        if len(np.unique(idx)) != len(idx):
            raise ValueError(f"an instance listed twice: {idx.tolist()}")
        return idx

    def _reference(self, i: int) -> TwoStageEKF:
        """The scalar reference that steps instance ``i`` (its own parameters; state loaded per call)."""
        f = self._refs.get(i)
        if f is None:
            own = {name: float(arr[i]) for name, arr in self._array_params.items()}
            f = TwoStageEKF(self.rate_hz, params=self.params.replace(**own) if own else self.params, backend="python")
            self._refs[i] = f
        return f

    def _load_row(self, f: TwoStageEKF, i: int) -> None:
        f.state = State(**{name: _plain(getattr(self, name)[i]) for name in self._STATE})

    def _store_row(self, f: TwoStageEKF, i: int) -> None:
        s = f.state
        for name in self._STATE:
            getattr(self, name)[i] = getattr(s, name)

    def _step_reference(self, idx: np.ndarray, gyr, acc, mag, dt) -> np.ndarray:
        """One ``TwoStageEKF.update`` per listed instance, on its row of the bank's arrays."""
        k = len(idx)
        gyr = np.asarray(gyr, dtype=float).reshape(k, 3)
        acc = np.asarray(acc, dtype=float).reshape(k, 3)
        mag = None if mag is None else np.asarray(mag, dtype=float).reshape(k, 3)
        dt = None if dt is None else np.broadcast_to(np.asarray(dt, dtype=float), (k,))
        out = np.empty((k, 4))
        for r, i in enumerate(idx.tolist()):
            f = self._reference(i)
            self._load_row(f, i)
            out[r] = f.update(gyr[r], acc[r], None if mag is None else mag[r], None if dt is None else float(dt[r]))
            self._store_row(f, i)
        return out

    # ------------------------------------------------------------------ step
    def step(self, indices, gyr, acc, mag=None, dt=None) -> np.ndarray:
        """Advance instances ``indices`` by one sample each; returns their quaternions (k,4).

        ``gyr``/``acc``: (k,3); ``mag``: (k,3) with NaN rows where absent, or None;
        ``dt``: (k,) seconds (None: 1/rate_hz).  Invalid samples are skipped and counted.
        Negative indices count from the end; an index out of range (``IndexError``) or listed
        twice (``ValueError``) is refused before anything changes.
        """
        if self._lib is not None:
            out = self._step_c(indices, gyr, acc, mag, dt)  # checks the indices itself
            if out is not None:
                return out
        idx = self._indices(indices)  # refuses bad lists; negative indices made positive
        if self._lib is not None:
            out = self._step_c(idx, gyr, acc, mag, dt)
            if out is not None:
                return out
        return self._step_reference(idx, gyr, acc, mag, dt)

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
        call (``bodycap_bank_run``, no Python per sample, the GIL released); else the scalar
        reference steps row by row and the values are read from the rows it writes.  Both give
        the numbers of T calls of :meth:`step`.
        """
        unknown = set(keep) - {"q_state", "P_att", "bias", "P_full"}
        if unknown:
            raise ValueError(f"keep: unknown outputs {sorted(unknown)}; choose from q_state, P_att, bias, P_full")
        idx = self._indices(np.asarray(indices).reshape(-1))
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
        """The series through ``bodycap_bank_run`` (indices checked already); False (nothing
        changed) when the state cannot go to the kernel: the scalar reference then steps."""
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
        for name in ("_lib", "_c_cache", "_c_lock", "_refs"):
            state.pop(name, None)
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        lib = _load_kernel() if state.get("backend") == "c" else None
        object.__setattr__(self, "backend", "c" if lib is not None else "python")
        object.__setattr__(self, "_lib", lib)
        object.__setattr__(self, "_c_cache", None)
        object.__setattr__(self, "_c_lock", threading.Lock())
        object.__setattr__(self, "_refs", {})

    def __setattr__(self, name, value):
        # replacing a state array, the size or the tuning invalidates the kernel's pointers;
        # new tuning or rate, the scalar references built for the instances
        if name in _C_INVALIDATES:
            object.__setattr__(self, "_c_cache", None)
        if name in _REFS_INVALIDATES or "_refs" not in self.__dict__:
            object.__setattr__(self, "_refs", {})
        object.__setattr__(self, name, value)

    def _c_prepare(self, k: int):
        """The kernel's argument struct for ``k`` samples, with buffers kept between calls.

        State arrays are handed over in place (coerced to C-contiguous arrays of their dtype
        first); scalar parameters are broadcast to length n once.  Rebuilt after ``add()``, a
        replaced state array or new ``params``; None when the state cannot go to C (the scalar
        reference steps).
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
        layout = {name: (row.shape, row.dtype) for name, row in _initial_rows().items()}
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
        """The compiled step; None (nothing changed) when the kernel refused the call (an index
        out of range, negative or listed twice) or the state cannot go to it."""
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
            return None  # an index out of range, negative or listed twice: nothing changed
        return ov.copy()

# attributes whose change invalidates the pointers handed to the kernel
_C_INVALIDATES = frozenset(FilterBank._STATE) | {"n", "params", "_array_params", "_lib"}
# attributes whose change invalidates the scalar references of the instances (their tuning)
_REFS_INVALIDATES = frozenset({"params", "_array_params", "rate_hz"})

# TwoStageEKF's compiled backend is one instance of this bank (ekf does not import the bank)
ekf.use_compiled_bank(FilterBank, kernel_status)
