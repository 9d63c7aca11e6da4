"""The fixed-width numbers of the offline writers are exact: the digits Python's correctly rounded
``%``-formatting gives, on every platform (no dependence on the width of ``long double``)."""

from __future__ import annotations

import numpy as np

from server.session import numbers


def _rows(fields: np.ndarray) -> list[str]:
    return [bytes(r).decode() for r in fields]


def _float_reference(v: float) -> str:
    """``'%.16e'`` laid out as ``float_fields`` writes it: a space for ``+``, 3 exponent digits."""
    mantissa, exponent = ("%.16e" % v).split("e")
    return ("" if mantissa.startswith("-") else " ") + mantissa + "e" + "%+04d" % int(exponent)


def _fixed_reference(v: float, decimals: int) -> str:
    return "%12.*f" % (decimals, v + 0.0)  # + 0.0: a negative zero is written without its sign


def test_float_fields_are_the_correctly_rounded_17_digits():
    rng = np.random.default_rng(21)
    bits = rng.integers(0, 2**64, 100_000, dtype=np.uint64)
    x = bits.view(np.float64)
    x = np.concatenate([
        x[np.isfinite(x)], rng.normal(0, 1, 20_000), rng.uniform(-5000, 5000, 20_000),
        # values whose 17th digit an 80-bit long double product gets wrong (it is exact here)
        [4.2531909066151439e-80, 9.4415082058773031e-08, 3.8835597095916633e-85],
        # the extremes: largest, smallest normal, subnormals, zeros, integers, halfway decimals
        [1.7976931348623157e308, -1.7976931348623157e308, 2.2250738585072014e-308, 5e-324, -5e-324,
         0.0, -0.0, 1.0, 1e16, 1e17, 9.999999999999999e16, 2.0**53 + 2, 0.5, 0.125, 1e-5, 1e100],
    ])
    got = _rows(numbers.float_fields(x))
    assert all(len(t) == numbers.FLOAT_WIDTH for t in got)
    assert got == [_float_reference(v) for v in x.tolist()]
    assert _rows(numbers.float_fields([np.nan, -np.inf])) == ["null".rjust(numbers.FLOAT_WIDTH)] * 2


def test_fixed_fields_are_the_digits_of_percent_f():
    rng = np.random.default_rng(22)
    for decimals, top in ((numbers.UNIT_DECIMALS, 10.0), (numbers.ANGLE_DECIMALS, 1000.0)):
        scale = 10.0 ** decimals
        k = rng.integers(0, int(top * scale) - 1, 50_000)
        halfway = (k + 0.5) / scale                 # near a half unit of the last digit, both sides
        x = np.concatenate([
            rng.uniform(-top, top, 50_000), halfway, -halfway, np.nextafter(halfway, 0), np.nextafter(halfway, top),
            np.arange(1, 2000) / (2 * scale),       # 5e-10, 1.5e-9, …: the float64 product is a tie
            [0.0, -0.0, np.nextafter(top, 0), -np.nextafter(top, 0), (top * scale - 0.5) / scale * (1 - 2**-52)],
        ])
        x = x[np.abs(np.round(x * scale)) < top * scale]  # what fits (the rest: next test)
        got = _rows(numbers.fixed_fields(x, decimals))
        assert got == [_fixed_reference(v, decimals) for v in x.tolist()], decimals


def test_fixed_fields_refuse_what_does_not_fit_and_compact_fields_then_write_exact_floats():
    assert numbers.fixed_fields([9.9999999996]) is None            # rounds to 10.000000000
    assert _rows(numbers.fixed_fields([9.9999999995])) == [" 9.999999999"]  # just below the half
    assert numbers.fixed_fields([999.99999996], numbers.ANGLE_DECIMALS) is None
    assert numbers.fixed_fields([1e300, 0.5]) is None
    wide = numbers.compact_fields([0.1, 12.25])
    assert _rows(wide) == [_float_reference(0.1), _float_reference(12.25)]
