"""Frames and units of the whole project, defined once (docs/design.md, "Frames and units").

- Earth frame: ENU — x east, y magnetic north, z up.  Orientations are unit quaternions
  ``[w, x, y, z]`` (Hamilton product) rotating sensor-frame vectors into the earth frame.
- Units: rad/s (gyroscope), m/s² (accelerometer, specific force), µT (magnetometer), s.

The filters, the simulators, the IMU nodes' test motions and the session analysis all take
gravity and the earth field from here.  The C kernels (``estimators/_kernel.c``) are the
compiled twins and repeat ``GRAVITY`` as a ``#define``; a test holds the two equal.

Plain constants: this module imports nothing.
"""

from __future__ import annotations

__all__ = ["GRAVITY", "EARTH_FIELD_UT"]

GRAVITY = 9.81
"""m/s²: the norm of the specific force an accelerometer at rest reads (+z of an upright sensor)."""

EARTH_FIELD_UT = (0.0, 20.0, -40.0)
"""µT, ENU: the undisturbed earth field of the simulators — 20 µT north, 40 µT down (dip ≈ 63°)."""
