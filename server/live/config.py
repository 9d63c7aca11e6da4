"""What a user tunes in the live runtime (:class:`RuntimeConfig`) and the fixed constants of it.

``bodycap serve`` options map onto :class:`RuntimeConfig` fields; the module constants are the
runtime's internal choices (nominal rate, bridged gap, filter-health limits, measuring windows,
latency histogram).
This module holds values only: it imports nothing of ``server``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

NOMINAL_RATE_HZ = 100.0
BRIDGE_FROM_S = 0.1        # a node-time gap longer than this is bridged (FilterBank.bridge) before the next sample
BRIDGE_GAP_S = 2.0         # a node-time gap up to this is bridged (filter kept); a longer one restarts it
HEADING_UNOBSERVED_S = 5.0  # heading counts as unobserved when the magnetometer last corrected it longer ago
HEALTH_EVENT_INTERVAL_S = 1.0  # a segment's filter health is checked for a recorded change at most this often
RATE_WINDOW_S = 2.0        # sample rate is measured over this window
FRAME_BACKLOG_S = 0.05     # a frame thread this far behind catches up (ticks at once); further: skips
RECORDING_MAX_DELAY_S = 2.0  # a recorded frame waits at most this long for late samples (docs/sessions.md)
LEFT_GRACE_S = 0.2         # samples arriving this long after a node's token vanished revive it
SWEEP_INTERVAL_S = 0.25    # the filter worker parks quiet suits and evicts silent segments this often
PROBATION_SAMPLES = 100    # a segment with fewer samples than this is on probation: evicted sooner
PROBATION_EVICT_S = 5.0    # silence after which a segment on probation (a stray message) is evicted
CONFLICT_HOLD_S = 2.0      # a segment shows ``conflict`` this long after the last second-source batch
REJECTED_KEYS_KEPT = 256   # rejected (suit, segment) keys counted one by one (LRU); the rest in aggregate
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
    lengths: dict[str, float] = field(default_factory=dict)  # measured lengths (m) of new suits of ``preset``
    # named suits' whole body (``--body FILE``): suit → (preset, height_m, measured lengths)
    suit_bodies: dict[str, tuple[str, float, dict[str, float]]] = field(default_factory=dict)
    auto_calibrate: str | None = None      # "n-pose" / "t-pose": calibrate each suit once, when still
    lsl_markers: bool = False              # markers also on a Lab Streaming Layer stream (server.live.lsl)
    filter_params: dict = field(default_factory=dict)
    # admission and bounds (docs/architecture.md, "Admission and eviction")
    allowed_suits: tuple[str, ...] | None = None  # suit names admitted besides matching ``suits``; None: any
    max_suits: int = 32                    # suits held at once; further new suits are dropped (suit_cap)
    max_segments_per_suit: int = 32        # segments held per suit; further ones are dropped (segment_cap)
    max_queue_bytes: int = 64 * 1024 * 1024  # memory of batches waiting for the filter worker (overload)
    evict_after_s: float | None = 60.0     # a segment silent this long is forgotten, then its suit; None: never
    cap_log_interval_s: float = 10.0       # at most one log line per reason (and key) this often
