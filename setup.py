"""Build of the compiled filter kernel ``estimators/_kernel.c``; all other metadata is in pyproject.toml.

The kernel is plain C99 without the Python C-API: ``estimators.bank`` loads the built library with
ctypes (it is never imported as a module).  The build is optional: without a C compiler the
install still succeeds and the bank runs its numpy path (with one logged warning).  The sha256 of
the source is compiled in, so a library built from an older ``_kernel.c`` is noticed and not used.
This file must never do anything but declare that one extension.
"""

import hashlib
import sys
from pathlib import Path

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

SOURCE = "estimators/_kernel.c"


class BuildKernel(build_ext):
    """build_ext for a ctypes library: it exports no ``PyInit_`` function (matters on Windows)."""

    def get_export_symbols(self, ext):
        return ext.export_symbols


_sha = hashlib.sha256((Path(__file__).resolve().parent / SOURCE).read_bytes()).hexdigest()

setup(
    ext_modules=[
        Extension(
            "estimators._kernel",
            [SOURCE],
            extra_compile_args=["-O2", "-std=c99"],
            define_macros=[("BODYCAP_KERNEL_SRC_SHA", f'"{_sha}"')],
            libraries=[] if sys.platform == "win32" else ["m"],
            optional=True,
        )
    ],
    cmdclass={"build_ext": BuildKernel},
)
