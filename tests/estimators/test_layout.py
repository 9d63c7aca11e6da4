"""One definition of the filter's state layout and constants, checked across its two copies.

``estimators.common`` holds the state fields, the kernel's parameter order and the constants;
``estimators.ekf.State`` holds the fields with their initial values; ``estimators/_kernel.c``
repeats them as ``#define``s, enums and the names ``bodycap_kernel_layout()`` reports.  These
tests read ``_kernel.c`` as text (they run whether or not the kernel is built) and hold all of
it to the Python side, so a change made in one place and not the other fails here.
"""

import re
import typing
from dataclasses import fields
from pathlib import Path

import numpy as np

from estimators import FilterBank, bank as bank_module, common, frames
from estimators.ekf import State
from estimators.params import Params

SOURCE = (Path(bank_module.__file__).parent / "_kernel.c").read_text()


def _enum(first: str) -> list[str]:
    """The names of the C enum whose first member is ``first``, without its ``*_COUNT``."""
    body = re.search(r"enum\s*\{\s*(" + first + r"\b[^}]*)\}", SOURCE)
    assert body, f"no enum starting with {first} in _kernel.c"
    names = [n.strip() for n in body.group(1).split(",") if n.strip()]
    assert names[-1].endswith("_COUNT")
    return names[:-1]


def _layout_string() -> str:
    """The string literal(s) ``bodycap_kernel_layout()`` returns, joined as C joins them."""
    body = re.search(r"bodycap_kernel_layout\(void\)\s*\{\s*return\s+(.*?);\s*\}", SOURCE, flags=re.S)
    assert body, "no bodycap_kernel_layout() in _kernel.c"
    return "".join(re.findall(r'"([^"]*)"', body.group(1)))


def test_the_state_fields_are_the_scalar_state_the_bank_arrays_and_the_kernel_enum():
    assert tuple(f.name for f in fields(State)) == common.STATE_FIELDS == tuple(FilterBank._STATE)
    assert _enum("S_Q") == ["S_" + f.upper() for f in common.STATE_FIELDS]


def test_the_bank_starts_from_the_scalar_state_defaults():
    bank, fresh = FilterBank(100.0, 2, backend="python"), State()
    for name in common.STATE_FIELDS:
        default = getattr(fresh, name)
        arr = getattr(bank, name)
        assert arr.shape == (2,) + np.shape(default), name
        kind = {bool: "b", int: "i", float: "f"}.get(type(default), "f")
        assert arr.dtype.kind == kind, name
        for row in arr:
            np.testing.assert_array_equal(row, default, err_msg=name)


def test_the_kernel_parameters_are_the_float_parameters_of_params_in_the_kernel_order():
    hints = typing.get_type_hints(Params)
    floats = {f.name for f in fields(Params) if hints[f.name] is float}
    assert set(common.FLOAT_PARAMS) == floats and len(common.FLOAT_PARAMS) == len(floats)
    assert _enum("P_GYR_NOISE") == ["P_" + f.upper() for f in common.FLOAT_PARAMS]
    # every other field of Params reaches the kernel another way (estimate_bias: a flag of the call)
    assert {f.name for f in fields(Params)} - floats == {"estimate_bias"}
    assert "estimate_bias" in SOURCE


def test_the_kernel_reports_the_names_of_the_python_side():
    state, params = _layout_string().split(";")
    assert tuple(state.split(",")) == common.STATE_FIELDS
    assert tuple(params.split(",")) == common.FLOAT_PARAMS
    available, _ = bank_module.kernel_status()
    if available:  # the built library says the same as its source
        lib = bank_module._load_kernel()
        assert lib.c_state == common.STATE_FIELDS and lib.c_params == common.FLOAT_PARAMS


def test_the_kernel_defines_the_constants_of_the_python_side():
    defines = dict(re.findall(r"^#define (\w+) (.+)$", SOURCE, flags=re.M))
    python = {
        "GRAVITY": frames.GRAVITY, "ACC_RANGE": common.ACC_RANGE, "GYR_RANGE": common.GYR_RANGE,
        "MAX_DT": common.MAX_DT, "MIN_DT": common.MIN_DT, "NOMINAL_DT": common.NOMINAL_DT,
        "INIT_TILT_SIGMA": common.INIT_TILT_SIGMA, "INIT_HEADING_SIGMA_MAG": common.INIT_HEADING_SIGMA_MAG,
        "INIT_HEADING_SIGMA_NOMAG": common.INIT_HEADING_SIGMA_NOMAG, "CALM_AT_START": common.CALM_AT_START,
        "PI_": np.pi, "SQRT2_": np.sqrt(2.0), "BODYCAP_KERNEL_ABI": bank_module._KERNEL_ABI,
    }
    for name, value in python.items():
        assert eval(defines[name], {"__builtins__": {}}) == value, name  # noqa: S307 (numbers only)
