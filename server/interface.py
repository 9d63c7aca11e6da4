"""The narrow interface through which the HTTP layer (``api/``) reads and steers the runtime.

``api`` sees the running server only through :class:`RuntimeView`; it never reaches into
filters, zenoh sessions or the recorder.  The runtime (``server.runtime``) implements it.  This
module holds only the protocol and its error types: it must never import zenoh, the filter
bank or ``api``.

Threading: every method may be called from any thread (the API's event loop calls them
directly; they must return quickly and never block on I/O).  Frame listeners are called on the
runtime's frame thread, with the frame model and its JSON encoding (encoded once, shared by
every consumer); a listener must only hand the frame on (e.g. ``loop.call_soon_threadsafe``).
"""

from __future__ import annotations

from typing import Callable, Protocol

from server.schemas import CalibrationPose, CalibrationReport, SkeletonFrame, SuitStatus

FrameListener = Callable[[SkeletonFrame, bytes], None]


class UnknownSuit(KeyError):
    """The suit is not known to this server."""


class CalibrationRefused(RuntimeError):
    """Calibration was refused (subject moving, sensor missing); ``str(err)`` says why."""


class RuntimeView(Protocol):
    def suits(self) -> list[SuitStatus]:
        """Every suit this server owns, with live segment statistics."""

    def suit(self, suit: str) -> SuitStatus:
        """One suit; raises :class:`UnknownSuit`."""

    def latest_frame(self, suit: str) -> SkeletonFrame | None:
        """The newest skeleton frame of a suit (``None`` before the first); raises UnknownSuit."""

    def add_frame_listener(self, listener: FrameListener) -> Callable[[], None]:
        """Register a listener for every frame of every suit; returns a function that removes it."""

    def calibrate(self, suit: str, pose: CalibrationPose) -> CalibrationReport:
        """Calibrate a suit on its live window; raises UnknownSuit or CalibrationRefused."""

    def body(self, suit: str) -> tuple[str, float]:
        """``(body model preset name, height_m)`` of a suit; raises UnknownSuit."""

    def set_body(self, suit: str, preset: str, height_m: float) -> None:
        """Change a suit's body model; raises UnknownSuit or ValueError (unknown preset, bad height)."""

    def metrics(self) -> dict[str, float | dict[str, float]]:
        """Counters and gauges for ``/metrics``: name → value, or name → {label: value}."""
