"""What a user tunes in the live runtime (:class:`RuntimeConfig`) and the fixed constants of it.

``bodycap serve`` options map onto :class:`RuntimeConfig` fields; the module constants are the
runtime's internal choices (nominal rate, reset gap, measuring windows, latency histogram).
This module holds values only: it imports nothing of ``server``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

NOMINAL_RATE_HZ = 100.0
RESET_GAP_S = 0.5          # a node-time gap longer than this restarts the segment's filter
RATE_WINDOW_S = 2.0        # sample rate is measured over this window
FRAME_BACKLOG_S = 0.05     # a frame thread this far behind catches up (ticks at once); further: skips
LEFT_GRACE_S = 0.2         # samples arriving this long after a node's token vanished revive it
LATENCY_BUCKETS_MS = (0.1, 0.2, 0.3, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 5.0, 7.5, 10.0, 20.0, 50.0, 100.0, 250.0, 1000.0)


@dataclass
class RuntimeConfig:
    """What a user tunes (``bodycap serve`` options map onto these)."""

    suits: str = "*"                       # zenoh chunk expression of the suits this server owns
    frame_rate_hz: float = 100.0           # skeleton frames per second per suit
    frame_delay_s: float = 0.0             # frames show the pose this long ago (0: newest data)
    orientation_rate_hz: float | None = 25.0  # orientation/<segment> messages per s; None: every frame
    stale_after_s: float = 0.5             # no sample for this long → stale
    calibration_window_s: float = 2.0      # live window used by calibrate()
    history_capacity: int = 1024           # filter outputs kept per segment
    preset: str = "full_body"              # body model of a new suit
    height_m: float = 1.75
    suit_presets: dict[str, str] = field(default_factory=dict)  # body model of named suits
    auto_calibrate: str | None = None      # "n-pose" / "t-pose": calibrate each suit once, when still
    filter_params: dict = field(default_factory=dict)
