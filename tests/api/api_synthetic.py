"""A small RuntimeView that makes skeleton-free synthetic frames, for API tests and benchmarks.

It implements :class:`server.interface.RuntimeView` with a thread producing frames at a fixed
rate (segments swinging on sines) so the API can be exercised in isolation from the filter
pipeline.  Its refusals are the real runtime's (unknown suit, unknown preset, a height outside
the one range, calibration refused, magnetometer calibration refused) — ``test_api_conformance.py`` holds it to
``server.live.runtime.Runtime``.  One scripted difference: a T-pose is always refused (the
subject is "moving"), so the API's 409 path has something to answer; its nodes run clock id
``SYNTHETIC_CLOCK_ID`` and send no magnetometer samples (a fit is refused: too few samples).  It must never be used by
the server itself; end-to-end tests use the real runtime.
"""

from __future__ import annotations

import math
import threading
import time

from typing import Callable, get_args

from server.interface import CalibrationRefused, FrameListener, UnknownSegment, UnknownSuit
from server.schemas import (CalibrationPose, CalibrationReport, Directory,
                            DirectoryServer, DirectorySuit, JointAngles,
                            SegmentCalibrationQuality, SegmentPose, SegmentStats, SkeletonFrame, SuitStatus)
from skeleton import PRESETS
from skeleton.model import check_height, check_lengths, load_preset

SEGMENTS = ("pelvis", "torso", "head", "upper_arm_l", "upper_arm_r", "forearm_l", "forearm_r",
            "hand_l", "hand_r", "thigh_l", "thigh_r", "shank_l", "shank_r", "foot_l", "foot_r")
POSES = get_args(CalibrationPose)
SYNTHETIC_CLOCK_ID = 1


class SyntheticView:
    def __init__(self, suits=("s1",), rate_hz: float = 100.0, segments=SEGMENTS, still: bool = False):
        self.rate_hz = rate_hz
        self.segment_names = tuple(segments)
        self.still = still
        self._lock = threading.Lock()
        self._listeners: list = []
        self._latest: dict[str, SkeletonFrame | None] = {s: None for s in suits}
        self._seq = {s: 0 for s in suits}
        self._body = {s: ("full_body", 1.75) for s in suits}
        self._lengths: dict[str, dict[str, float]] = {}  # measured segment lengths per suit
        self._calibration: dict[str, str | None] = {s: None for s in suits}
        self.calibrate_calls: list[tuple[str, str]] = []
        from server.live.sync import MAX_PER_SECOND, RateLimit

        self._marks = RateLimit(MAX_PER_SECOND)
        self._magcal: dict[tuple[str, str], dict] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.server_id = "synthetic"

    # --- frame production -----------------------------------------------------------------
    def make_frame(self, suit: str, seq: int, t: float) -> SkeletonFrame:
        segments = {}
        for i, name in enumerate(self.segment_names):
            angle = 0.0 if self.still else 0.6 * math.sin(2 * math.pi * 0.8 * t + i)
            q = [math.cos(angle / 2), math.sin(angle / 2), 0.0, 0.0]
            segments[name] = SegmentPose(orientation=q, position=[0.01 * i, 0.0, 1.0 - 0.05 * i],
                                         status="ok" if self._calibration[suit] else "uncalibrated")
        joints = {"knee_l": JointAngles(convention="ZXY intrinsic", names=["flexion", "abduction", "rotation"],
                                        degrees=[30.0 * math.sin(t), 1.0, 2.0])}
        return SkeletonFrame(suit=suit, seq=seq, time=t, segments=segments, joints=joints)

    def emit(self, suit: str) -> SkeletonFrame:
        with self._lock:
            seq = self._seq[suit]
            self._seq[suit] = seq + 1
        frame = self.make_frame(suit, seq, time.time())
        data = frame.model_dump_json().encode()
        self._latest[suit] = frame
        for listener in list(self._listeners):
            listener(frame, data)
        return frame

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        while not self._stop.is_set():
            for suit in self._latest:
                self.emit(suit)
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            else:
                next_t = time.monotonic()

    def start(self) -> "SyntheticView":
        self._thread = threading.Thread(target=self._run, daemon=True, name="synthetic-frames")
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)

    # --- RuntimeView ----------------------------------------------------------------------
    def _check(self, suit: str) -> None:
        if suit not in self._latest:
            raise UnknownSuit(suit)

    def suits(self) -> list[SuitStatus]:
        return [self.suit(s) for s in self._latest]

    def suit(self, suit: str) -> SuitStatus:
        self._check(suit)
        preset, height = self._body[suit]
        segments = [SegmentStats(name=n, status="ok" if self._calibration[suit] else "uncalibrated",
                                 sample_rate_hz=self.rate_hz, samples=self._seq[suit],
                                 drops={"seq_gap": 0}, latency_ms=1.0, calibrated=bool(self._calibration[suit]))
                    for n in self.segment_names]
        return SuitStatus(suit=suit, body_model=preset, height_m=height, frame_rate_hz=self.rate_hz,
                          frames=self._seq[suit], calibration=self._calibration[suit], segments=segments,
                          server_id=self.server_id)

    def latest_frame(self, suit: str) -> SkeletonFrame | None:
        self._check(suit)
        return self._latest[suit]

    def add_frame_listener(self, listener: FrameListener) -> Callable[[], None]:
        self._listeners.append(listener)

        def remove() -> None:
            if listener in self._listeners:
                self._listeners.remove(listener)
        return remove

    def calibrate(self, suit: str, pose: CalibrationPose) -> CalibrationReport:
        if pose not in POSES:
            raise CalibrationRefused(f"unknown calibration pose {pose!r}: use {', '.join(POSES)}")
        self._check(suit)
        self.calibrate_calls.append((suit, pose))
        if pose == "t-pose":
            raise CalibrationRefused("subject is moving: hold still in the T-pose for 2 s and retry")
        if pose == "heading-reset":
            if self._calibration[suit] is None:
                raise CalibrationRefused(f"suit {suit} is not calibrated yet: calibrate in n-pose or "
                                         f"t-pose first, then reset the heading")
        else:
            self._calibration[suit] = pose
        return CalibrationReport(suit=suit, pose=pose, time=time.time(),
                                 segments=[SegmentCalibrationQuality(segment=n, residual_tilt_deg=1.0,
                                                                     stillness_dps=0.5)
                                           for n in self.segment_names])

    def body(self, suit: str) -> tuple[str, float]:
        self._check(suit)
        return self._body[suit]

    def body_lengths(self, suit: str) -> tuple[dict[str, float], list[str]]:
        self._check(suit)
        preset, height = self._body[suit]
        model = load_preset(preset, height).with_lengths(self._lengths.get(suit, {}))
        return dict(model.lengths), list(model.measured or ())

    def set_body(self, suit: str, preset: str, height_m: float, lengths: dict[str, float] | None = None) -> None:
        height = check_height(height_m)
        self._check(suit)
        if preset not in PRESETS:
            raise ValueError(f"unknown body model preset {preset!r}; use one of {', '.join(PRESETS)}")
        if lengths is None:
            lengths = self._lengths.get(suit, {}) if preset == self._body[suit][0] else {}
        self._lengths[suit] = check_lengths(load_preset(preset), lengths)
        self._body[suit] = (preset, height)

    def mark(self, suit: str, label: str, time_s: float | None = None) -> dict:
        """The runtime's checks (``server.live.sync``); records nothing."""
        from server.live import sync

        self._check(suit)
        sync.check_label(label)
        time_s = sync.check_time(time_s, time.time())
        if self._marks.take(suit, time.monotonic()) > 0:
            raise sync.too_many(suit, self._marks.per_second)
        return {"suit": suit, "kind": "marker", "time": time_s, "data": {"label": label, "source": "api"}}

    def _check_segment(self, suit: str, segment: str) -> None:
        self._check(suit)
        if segment not in self.segment_names:
            raise UnknownSegment(f"suit {suit} has no segment {segment!r}")

    def magcal(self, suit: str, segment: str) -> dict | None:
        self._check_segment(suit, segment)
        return self._magcal.get((suit, segment))

    def set_magcal(self, suit: str, segment: str, document: dict) -> dict:
        """The runtime's document checks (``server.live.magcal``) and its clock id check."""
        from server.live.magcal import MagCalRefused, parse_document, parse_track

        self._check_segment(suit, segment)
        calibration, clock = parse_document(document)
        if clock is not None and clock != SYNTHETIC_CLOCK_ID:
            raise MagCalRefused(f"the calibration was made for clock id {clock}, the node of {suit}/{segment} "
                                f"runs clock id {SYNTHETIC_CLOCK_ID}")
        shown = {"segment": segment, "state": "applied", "clock_id": SYNTHETIC_CLOCK_ID,
                 "calibration": calibration.to_dict(), "track": parse_track(document)}
        self._magcal[(suit, segment)] = shown
        return shown

    def clear_magcal(self, suit: str, segment: str) -> bool:
        self._check_segment(suit, segment)
        return self._magcal.pop((suit, segment), None) is not None

    def fit_magcal(self, suit: str, segment: str, seconds: float) -> dict:
        import numpy as np

        from estimators import magcal
        from server.live.magcal import MagCalRefused

        self._check_segment(suit, segment)
        try:
            calibration = magcal.fit(np.zeros((0, 3)))
        except magcal.MagCalibrationError as exc:
            raise MagCalRefused(str(exc)) from None
        return self.set_magcal(suit, segment, {"clock_id": None, "calibration": calibration.to_dict()})

    def metrics(self) -> dict[str, float | dict[str, float]]:
        return {"samples_in_total": float(sum(self._seq.values()) * len(self.segment_names)),
                "drops_by_reason_total": {"bad_magic": 0, "seq_gap": 0},
                "filter_step_seconds": 2e-5, "weird": float("nan"),
                "drops_total": {"node=s1/pelvis,reason=seq_gap": 2.0},
                "fuse_latency_ms_bucket": {"le=1": 3.0, "le=10": 5.0, "le=+Inf": 6.0},
                "fuse_latency_ms_sum": 12.5, "fuse_latency_ms_count": 6.0}

    def directory(self) -> Directory:
        suits = sorted(self._latest)
        return Directory(server_id=self.server_id,
                         servers=[DirectoryServer(server_id=self.server_id, suits=suits, this=True)],
                         suits=[DirectorySuit(suit=s, state="owned", owner=self.server_id,
                                              nodes=list(self.segment_names)) for s in suits])
