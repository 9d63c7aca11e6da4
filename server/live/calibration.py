"""Live calibration: a suit's recent filter outputs → ``skeleton.calibrate`` → mount matrices.

:meth:`LiveCalibration.calibrate` resamples the last ``calibration_window_s`` of every live
segment's history on a common grid (the registry lock held only for the copy), calibrates
outside the lock (n-pose, t-pose, or a heading reset of the current calibration), installs the
result as a :class:`server.live.frames.MountMap` and records it.  With ``auto_calibrate`` set,
:meth:`LiveCalibration.maybe_auto_calibrate` (called after every frame tick) calibrates each
uncalibrated suit once all its live segments have streamed for the window, retrying every
second while the subject moves.  :meth:`LiveCalibration.install` installs a calibration document
made earlier (the recorded one a replay publishes) the same way.

This module must never touch zenoh, the filter bank or ``api``.
"""

from __future__ import annotations

import logging
import time
from typing import TYPE_CHECKING

import numpy as np

import skeleton
from server.interface import CalibrationRefused
from server.live.config import NOMINAL_RATE_HZ, RuntimeConfig
from server.live.frames import MountMap
from server.live.registry import Registry
from server.schemas import CalibrationPose, CalibrationReport, SegmentCalibrationQuality

if TYPE_CHECKING:
    from server.interface import RecordingSink

log = logging.getLogger(__name__)

AUTO_MARGIN_S = 0.2   # automatic calibration waits this much longer than the window
AUTO_RETRY_S = 1.0    # … and retries this often while refused


class LiveCalibration:
    def __init__(self, config: RuntimeConfig, registry: Registry, sink: RecordingSink):
        self.config = config
        self.registry = registry
        self.sink = sink

    def calibrate(self, suit: str, pose: CalibrationPose) -> CalibrationReport:
        """Calibrate ``suit`` on its live window; raises UnknownSuit or CalibrationRefused."""
        if pose not in ("n-pose", "t-pose", "heading-reset"):
            raise CalibrationRefused(f"unknown calibration pose {pose!r}: use n-pose, t-pose or heading-reset")
        window = self.config.calibration_window_s
        registry = self.registry
        now = time.monotonic()
        with registry.lock:
            s = registry.require(suit)
            live = {name: seg for name, seg in s.segments.items()
                    if registry.status_of(s, seg, now) in ("ok", "uncalibrated")}
            if not live:
                raise CalibrationRefused(f"suit {suit} has no live segment: start its nodes first")
            short = sorted(name for name, seg in live.items() if now - seg.first_recv < window)
            if short:
                raise CalibrationRefused(
                    f"segments {', '.join(short)} have streamed for less than {window:g} s: "
                    f"hold the pose and retry in a moment")
            t_end = min(seg.history.latest_time for seg in live.values())
            grid = np.linspace(t_end - window, t_end, int(round(window * NOMINAL_RATE_HZ)) + 1)
            quats, gyrs = {}, {}
            for name, seg in live.items():
                quats[name], gyrs[name] = seg.history.resample(grid)
            model, previous = s.model, s.calibration
        try:
            if pose == "heading-reset":
                if previous is None:
                    raise CalibrationRefused(f"suit {suit} is not calibrated yet: calibrate in n-pose or "
                                             f"t-pose first, then reset the heading")
                calibration = previous.heading_reset(quats)
            else:
                calibration = skeleton.calibrate(model, pose, quats, gyrs)
        except skeleton.CalibrationError as err:
            raise CalibrationRefused(str(err)) from err
        self._install(suit, calibration, pose, model)
        quality = [
            SegmentCalibrationQuality(segment=name, residual_tilt_deg=float(r), stillness_dps=float(g))
            for name, (r, g) in calibration.quality.items()
        ]
        return CalibrationReport(suit=suit, pose=pose, time=time.time(), segments=quality)

    def install(self, suit: str, document: dict, pose: str | None = None) -> None:
        """Install a calibration document made earlier (``skeleton.Calibration.to_dict``, e.g. the
        recorded one ``bodycap replay`` publishes) on ``suit``, created if new, and record it as a
        calibration event; raises CalibrationRefused if it does not fit the suit's body model."""
        try:
            calibration = skeleton.Calibration.from_dict(document)
        except skeleton.CalibrationError as err:
            raise CalibrationRefused(str(err)) from err
        with self.registry.lock:
            model = self.registry.suit_state(suit).model
        unknown = sorted(calibration.segments - {seg.name for seg in model.segments})
        if unknown:
            raise CalibrationRefused(f"the calibration has segments {', '.join(unknown)} that the body model "
                                     f"of suit {suit} does not have")
        self._install(suit, calibration, pose or calibration.pose, model)

    def _install(self, suit: str, calibration, pose: str, model) -> None:
        mounts = MountMap(calibration, [seg.name for seg in model.segments])
        with self.registry.lock:
            s = self.registry.require(suit)
            if s.model is not model:
                raise CalibrationRefused(f"the body model of suit {suit} changed during calibration: retry")
            s.calibration = calibration
            s.calibrated = frozenset(calibration.segments)
            s.calibration_pose = calibration.pose if pose != "heading-reset" else s.calibration_pose
            s.mounts = mounts
        data = calibration.to_dict()
        self.sink.event(suit, "calibration", {"pose": pose, "calibration": data})
        self.sink.set_config(suit, {"calibration": data})

    def maybe_auto_calibrate(self, now: float) -> None:
        """Calibrate, in the configured pose, every uncalibrated suit that is due (monotonic ``now``)."""
        pose = self.config.auto_calibrate
        if not pose:
            return
        registry = self.registry
        with registry.lock:
            due = []
            for suit in registry.suits.values():
                if suit.calibration is not None or now < suit.next_auto_calibration:
                    continue
                live = [s for s in suit.segments.values()
                        if registry.status_of(suit, s, now) not in ("missing", "stale")]
                if live and all(now - s.first_recv >= self.config.calibration_window_s + AUTO_MARGIN_S
                                for s in live):
                    suit.next_auto_calibration = now + AUTO_RETRY_S
                    due.append(suit)
        for suit in due:
            try:
                self.calibrate(suit.name, pose)
                log.info("suit %s calibrated automatically (%s)", suit.name, pose)
            except CalibrationRefused as err:
                if suit.auto_refusal != str(err):
                    suit.auto_refusal = str(err)
                    log.warning("automatic %s calibration of suit %s refused: %s (retrying every second)",
                                pose, suit.name, err)
