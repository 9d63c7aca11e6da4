"""Loading the project's small C99 libraries (built by setup.py, called through ctypes).

A library ``<stem><EXT_SUFFIX>`` sits next to its source ``<stem>.c`` and exports
``<prefix>_abi()`` (an int) and ``<prefix>_source_sha()`` (the sha256 of the source it was built
from, compiled in by setup.py).  :func:`load` refuses a library that is missing, does not load,
has another ABI or was built from another source, and says why — so the caller falls back to
its reference path knowingly (the filter's scalar reference, the kinematics' numpy code),
never silently computing with stale code.

Libraries are loaded with ``ctypes.CDLL``, which releases the GIL for the duration of every call:
other Python threads (the API, the recorder) run while a kernel computes.  That is only correct
because the kernels touch no Python object and never call the Python C API — a rule each C file
states in its header.  ``dll=ctypes.PyDLL`` (keeps the GIL) exists to measure the difference.

Pure standard library; imported by ``estimators.bank`` (filter kernel) and
``skeleton.kinematics`` (kinematics kernel).
"""

from __future__ import annotations

import ctypes
import hashlib
import importlib.machinery
from pathlib import Path


def load(here: Path, stem: str, prefix: str, abi: int, what: str,
         dll: type[ctypes.CDLL] = ctypes.CDLL) -> tuple[ctypes.CDLL | None, str]:
    """``(library, "")`` or ``(None, reason)``; ``what`` names the library in the reason."""
    candidates = [here / f"{stem}{suffix}" for suffix in importlib.machinery.EXTENSION_SUFFIXES]
    path = next((c for c in candidates if c.is_file()), None)
    if path is None:
        return None, f"{what} not built (no {candidates[0].name} in {here}; run pip install -e .)"
    try:
        lib = dll(str(path))
        getattr(lib, f"{prefix}_abi").restype = ctypes.c_int
        getattr(lib, f"{prefix}_source_sha").restype = ctypes.c_char_p
        built_abi = getattr(lib, f"{prefix}_abi")()
        built_sha = getattr(lib, f"{prefix}_source_sha")().decode()
    except (OSError, AttributeError, ValueError) as exc:
        return None, f"{what} {path.name} does not load: {exc}"
    if built_abi != abi:
        return None, f"{what} {path.name} has ABI {built_abi}, the Python side needs {abi} (rebuild: pip install -e .)"
    source = here / f"{stem}.c"
    if source.is_file() and built_sha != hashlib.sha256(source.read_bytes()).hexdigest():
        return None, f"{what} {path.name} was built from another {source.name} (stale; rebuild: pip install -e .)"
    return lib, ""


def address(a) -> int:
    """The data pointer of a numpy array (the caller keeps the array alive and contiguous)."""
    return a.__array_interface__["data"][0]
