"""Build of the compiled kernels; all other metadata is in pyproject.toml.

- ``estimators/_kernel.c``: the filter bank's step (loaded by ``estimators.bank``);
- ``skeleton/_kinematics.c``: forward kinematics and joint angles (``skeleton.kinematics``).

Both are plain C99 without the Python C-API, loaded with ctypes through ``estimators.native``
(never imported as modules).  The builds are optional: without a C compiler the install still
succeeds and the numpy reference paths run.  The sha256 of each source is compiled in, so a
library built from an older source is noticed and not used.  This file must never do anything
but declare these extensions.
"""

import hashlib
import sys
from pathlib import Path

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext


class BuildKernel(build_ext):
    """build_ext for a ctypes library: it exports no ``PyInit_`` function (matters on Windows)."""

    def get_export_symbols(self, ext):
        return ext.export_symbols


ROOT = Path(__file__).resolve().parent


def kernel(name: str, source: str, sha_macro: str) -> Extension:
    sha = hashlib.sha256((ROOT / source).read_bytes()).hexdigest()
    return Extension(
        name,
        [source],
        # -O3 and no errno from libm are faster and change no number; no reassociation and no
        # fused multiply-add (-ffp-contract=off), so the kernels round as numpy's arithmetic does
        extra_compile_args=["-O3", "-fno-math-errno", "-ffp-contract=off", "-std=c99"],
        define_macros=[(sha_macro, f'"{sha}"')],
        libraries=[] if sys.platform == "win32" else ["m"],
        optional=True,
    )


setup(
    ext_modules=[
        kernel("estimators._kernel", "estimators/_kernel.c", "BODYCAP_KERNEL_SRC_SHA"),
        kernel("skeleton._kinematics", "skeleton/_kinematics.c", "BODYCAP_KIN_SRC_SHA"),
    ],
    cmdclass={"build_ext": BuildKernel},
)
