"""Fixed-width JSON numbers: the text of many messages at once (numpy, no Python object per value).

The block writers (``server.session.writer.SessionWriter``: reprocess, the live recording's frames) encode
thousands of messages of one channel in one go: every row has the same width, so a block of rows
is one ``(n, width)`` uint8 array filled column by column from a :class:`RowTemplate`.  Numbers
have fixed widths and their digits are exact (the same as Python's correctly rounded
``%``-formatting of the float64, whatever the platform's ``long double``):

- :func:`fixed_fields`: fixed-point text of ``FIXED_WIDTH`` (12) bytes, a sign (space or ``-``) in
  front, the frame values of files written offline (docs/sessions.md, "File layout"):
  ``UNIT_DECIMALS`` (9) decimals, ``±d.ddddddddd``, for |x| < 10 (quaternion components,
  positions and translations in metres, error ≤ 5e-10), or ``ANGLE_DECIMALS`` (7) decimals,
  ``±ddd.ddddddd`` (integer part right-aligned, padded with spaces), for |x| < 1000 (joint angles
  in degrees, error ≤ 5e-8°).  The digits are those of ``'%12.*f' % (decimals, x)``, except that
  a negative zero is written without its sign.
- :func:`float_fields`: 24 bytes, ``±d.dddddddddddddddde±ddd``, the digits of ``'%.16e' % x``
  (17 significant digits, correctly rounded, so parsing gives back the very same float64, like
  ``repr``), a space for ``+``, a three-digit exponent; for other values and for a block of
  frame values with one out of the fixed-point range (:func:`compact_fields`).
- :func:`short_fields`: narrower fixed-point text of any number of decimals (the live
  recording's frames: 6 decimals for unit values, 3 for degrees), the digits of ``'%*.*f'``.
- ``null`` (space-padded) when not finite; an integer is right-aligned, padded with spaces
  (:func:`int_fields`); a string is a JSON string padded with spaces (:func:`string_fields`).

JSON allows that whitespace.  This module must never touch zenoh, the API or the filters.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np


def _u32_table(strings) -> np.ndarray:
    return np.frombuffer(b"".join(strings), dtype="<u4").copy()


_DIG4 = _u32_table(b"%04d" % i for i in range(10000))
_HEAD = _u32_table(b"%s%d.%d" % (s, i // 10, i % 10) for s in (b" ", b"-") for i in range(100))

FLOAT_WIDTH = 24
_NULL = np.frombuffer(b"null".rjust(FLOAT_WIDTH), np.uint8)
_E_TEXT = 23  # len('%.16e' % a) for a >= 0 with a three-digit exponent (22 with two)


def float_fields(x: Any) -> np.ndarray:
    """``(n, 24)`` uint8: each value of ``x`` (flattened) as JSON text that parses back exactly.

    The digits are Python's ``'%.16e'`` (correctly rounded from the exact binary value); only
    the layout (sign, three-digit exponent) is arranged with numpy.  It is the fallback of the
    offline writers (values out of the fixed-point range), so one Python formatting per value is
    its cost.
    """
    x = np.asarray(x, dtype=np.float64).ravel()
    out = np.empty((len(x), FLOAT_WIDTH), np.uint8)
    finite = np.isfinite(x)
    a = np.abs(x[finite])
    n = len(a)
    # right-aligned in 23 characters: a two-digit exponent leaves a space in front
    text = np.frombuffer((("%23.16e" * n) % tuple(a.tolist())).encode(), np.uint8).reshape(n, _E_TEXT)
    two = text[:, 0] == ord(" ")
    rows = np.empty((n, FLOAT_WIDTH), np.uint8)
    rows[:, 0] = np.where(np.signbit(x[finite]), ord("-"), ord(" "))
    rows[:, 1:21] = np.where(two[:, None], text[:, 1:21], text[:, 0:20])  # d.dddddddddddddddde±
    rows[:, 21] = np.where(two, ord("0"), text[:, 20])
    rows[:, 22:24] = text[:, 21:23]
    out[finite] = rows
    if not finite.all():
        out[~finite] = _NULL
    return out


FIXED_WIDTH = 12
UNIT_DECIMALS = 9
ANGLE_DECIMALS = 7
_SINT = _u32_table((b"-%d" % i if neg else b"%d" % i).rjust(4) for neg in (0, 1) for i in range(1000))
_DOT3 = _u32_table(b".%03d" % i for i in range(1000))
_NULL_FIXED = np.frombuffer(b"null".rjust(FIXED_WIDTH), "<u4")


def scaled_integers(a: np.ndarray, decimals: int) -> np.ndarray:
    """``round(a * 10**decimals)`` as int64 for finite ``a >= 0`` below 2**52 / 10**decimals,
    rounded from the exact value of ``a`` (half to even), as ``'%.*f'`` rounds.

    The float64 product ``p`` is the float nearest the exact product, so no half-integer lies
    between them: ``rint(p)`` is the exact rounding unless ``p`` is itself a half-integer; those
    (rare) values are rounded by Python's exact formatting.
    """
    p = a * 10.0 ** decimals
    m = np.rint(p)
    tie = np.abs(p - m) == 0.5          # p - m is exact (Sterbenz)
    out = m.astype(np.int64)
    if tie.any():
        out[tie] = [int(("%.*f" % (decimals, v)).replace(".", "")) for v in a[tie].tolist()]
    return out


def fixed_fields(x: Any, decimals: int = UNIT_DECIMALS) -> np.ndarray | None:
    """``(n, 12)`` uint8: each value of ``x`` (flattened) as fixed-point JSON text with ``decimals``
    (``UNIT_DECIMALS``: |x| < 10, ``ANGLE_DECIMALS``: |x| < 1000), ``null`` when not finite; None
    when a finite value does not fit (then write :func:`float_fields`)."""
    if decimals not in (UNIT_DECIMALS, ANGLE_DECIMALS):
        raise ValueError(f"fixed_fields writes {UNIT_DECIMALS} or {ANGLE_DECIMALS} decimals, not {decimals}")
    x = np.asarray(x, dtype=np.float64).ravel()
    n = len(x)
    finite = np.isfinite(x)
    all_finite = bool(finite.all())
    a = np.abs(x)
    if not all_finite:
        a[~finite] = 0.0
    if n and a.max() >= 2e10 / 10.0 ** decimals:   # far out of range (keeps the scaled values < 2**52)
        return None
    m = scaled_integers(a, decimals)
    if n and m.max() >= 10 ** 10:   # 10 digits in all: 1 + 9 or 3 + 7
        return None
    # [sign, units, '.', first decimal] [4 decimals] [4 decimals], or
    # [sign and up to 3 digits] ['.', 3 decimals] [4 decimals]: three 4-byte words from tables
    unit = decimals == UNIT_DECIMALS
    split = 10 ** (decimals - 1) if unit else 10 ** decimals
    head = m // split
    rest = (m - head * split).astype(np.uint32)   # < 10**8: 32-bit divisions are the fast ones
    hi = rest // 10000
    rest -= hi * 10000
    head += (x < 0) * (100 if unit else 1000)
    out = np.empty((n, 3), "<u4")
    np.take(_HEAD if unit else _SINT, head, out=out[:, 0], mode="clip")
    np.take(_DIG4 if unit else _DOT3, hi, out=out[:, 1], mode="clip")
    np.take(_DIG4, rest, out=out[:, 2], mode="clip")
    if not all_finite:
        out[~finite] = _NULL_FIXED
    return out.view(np.uint8)


def compact_fields(x: Any, decimals: int = UNIT_DECIMALS, int_digits: int | None = None) -> np.ndarray:
    """:func:`fixed_fields` when every value fits, else :func:`float_fields` (exact, 24 bytes).

    With ``int_digits`` (or ``decimals`` other than 9 and 7): :func:`short_fields` of that many
    integer digits (default 1, or 3 with 7 decimals), else :func:`float_fields`.
    """
    if int_digits is None and decimals in (UNIT_DECIMALS, ANGLE_DECIMALS):
        out = fixed_fields(x, decimals)
    elif (decimals, int_digits) in ((UNIT_DECIMALS, 1), (ANGLE_DECIMALS, 3)):
        out = fixed_fields(x, decimals)
    else:
        out = short_fields(x, decimals, 1 if int_digits is None else int_digits)
    return float_fields(x) if out is None else out


def short_fields(x: Any, decimals: int, int_digits: int = 1) -> np.ndarray | None:
    """``(n, 2 + int_digits + decimals)`` uint8: each value of ``x`` (flattened) as the digits of
    ``'%*.*f' % (width, decimals, x)`` (sign next to the first digit, integer part right-aligned,
    padded with spaces; a negative zero without its sign), for |x| < 10**int_digits;
    ``null`` when not finite; None when a finite value does not fit.  The narrower fields of the live recording's frames (docs/sessions.md,
    "File layout"); :func:`fixed_fields` is the 12-byte case, faster."""
    if not (0 <= decimals and 1 <= int_digits and decimals + int_digits <= 15):
        raise ValueError(f"short_fields writes up to 15 digits, not {int_digits} + {decimals}")
    x = np.asarray(x, dtype=np.float64).ravel()
    n = len(x)
    width = 2 + int_digits + decimals
    finite = np.isfinite(x)
    a = np.where(finite, np.abs(x), 0.0)
    limit = 10 ** (int_digits + decimals)
    if n and a.max() >= 2.0 * 10.0 ** int_digits:   # far out of range (keeps the scaled values < 2**52)
        return None
    m = scaled_integers(a, decimals)
    if n and m.max() >= limit:
        return None
    out = np.full((n, width), ord(" "), np.uint8)
    r = m
    for j in range(decimals):
        r, d = np.divmod(r, 10)
        out[:, width - 1 - j] = d + 48
    if decimals:
        out[:, width - 1 - decimals] = ord(".")
    col = width - (2 + decimals if decimals else 1)   # the units digit
    neg = x < 0
    out[:, col] = r % 10 + 48
    sign_at = np.full(n, col - 1)
    for j in range(1, int_digits):
        r = r // 10
        more = r > 0
        out[more, col - j] = (r[more] % 10) + 48
        sign_at[more] = col - j - 1
    out[np.flatnonzero(neg), sign_at[neg]] = ord("-")
    if not finite.all():
        out[~finite] = np.frombuffer(b"null".rjust(width), np.uint8)
    return out


def compact_short_fields(x: Any, decimals: int, int_digits: int = 1) -> np.ndarray:
    """:func:`short_fields` when every value fits, else :func:`float_fields` (exact, 24 bytes)."""
    out = short_fields(x, decimals, int_digits)
    return float_fields(x) if out is None else out


def int_fields(v: Any, width: int | None = None) -> np.ndarray:
    """``(n, width)`` uint8: non-negative integers right-aligned, space-padded (width: the widest)."""
    v = np.asarray(v, dtype=np.int64).ravel()
    if len(v) and int(v.min()) < 0:
        raise ValueError("int_fields encodes non-negative integers only")
    top = int(v.max()) if len(v) else 0
    need = len(str(top))
    width = need if width is None else width
    if need > width:
        raise ValueError(f"{top} does not fit in {width} digits")
    out = np.empty((len(v), width), np.uint8)
    r = v.copy()
    for j in range(width - 1, -1, -1):
        r, d = np.divmod(r, 10)
        out[:, j] = d
        out[:, j] += 48
    for j in range(width - 1):  # leading zeros → spaces
        lead = v < 10 ** (width - 1 - j)
        if not lead.any():
            break
        out[lead, j] = 32
    return out


def string_fields(values: Any) -> np.ndarray:
    """``(n, width)`` uint8: each string as a JSON string, space-padded to the longest."""
    arr = np.asarray(values)
    if arr.dtype.kind == "U" and arr.size and (arr == arr.flat[0]).all():  # one string (the usual status)
        distinct, index = [arr.flat[0]], np.zeros(arr.size, dtype=np.intp)
    elif arr.dtype.kind == "U":  # numpy strings: the distinct ones by np.unique, no Python per value
        distinct, index = np.unique(arr.ravel(), return_inverse=True)
        distinct = distinct.tolist()
    else:
        flat = np.asarray(values, dtype=object).ravel().tolist()
        lut = {v: k for k, v in enumerate(dict.fromkeys(flat))}
        distinct = list(lut)
        index = np.fromiter(map(lut.__getitem__, flat), dtype=np.intp, count=len(flat))
    texts = [json.dumps(str(v)).encode() for v in distinct]
    width = max((len(t) for t in texts), default=2)
    table = np.frombuffer(b"".join(t.ljust(width) for t in texts), np.uint8).reshape(len(texts), width)
    return table[index]


class RowTemplate:
    """Fixed-width rows from literal text and placeholders: ``parts`` are bytes or widths (int)."""

    def __init__(self, parts: list[bytes | int]):
        row = bytearray()
        self.slots: list[tuple[int, int]] = []
        for p in parts:
            if isinstance(p, int):
                self.slots.append((len(row), p))
                row += b" " * p
            else:
                row += p
        self.row = np.frombuffer(bytes(row), np.uint8)
        self.width = len(row)

    def fill(self, out: np.ndarray, values: list[np.ndarray]) -> np.ndarray:
        """Write the rows into ``out`` (``(n, width)`` uint8, e.g. a message block's data view)."""
        if len(values) != len(self.slots):
            raise ValueError(f"{len(values)} values for {len(self.slots)} placeholders")
        out[:] = self.row
        for (off, w), v in zip(self.slots, values):
            if v.strides[-1] == 1 and out.strides[-1] == 1:  # one w-byte item per row: faster than w bytes
                out[:, off:off + w].view(f"V{w}")[:, 0] = v.view(f"V{w}")[:, 0]
            else:
                out[:, off:off + w] = v
        return out


def stamp_fields(t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    t = np.maximum(np.asarray(t_ns, dtype=np.int64), 0)
    sec, nsec = np.divmod(t, 1_000_000_000)
    return int_fields(sec), int_fields(nsec, 9)
