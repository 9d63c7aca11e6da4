"""Messages the server shows to the outside world, as pydantic models.

These models are the single source of the schema of everything the server publishes: the
skeleton frame (zenoh ``bodycap/<suit>/pose``, WebSocket, SSE, REST), the per-segment
orientation message, the suit status (zenoh ``bodycap/<suit>/status`` queryable and
``GET /api/v1/suits``), the calibration report and a session's analysis
(``GET /api/v1/sessions/{id}/analysis``).  The HTTP layer (``api/``) imports them
from here; this module must never import ``api``, zenoh or any filter code.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, Field

from server.protocol.keys import NAME_MAX_LEN, NAME_PATTERN  # noqa: F401  (the one name rule)
from skeleton.model import MAX_HEIGHT_M, MIN_HEIGHT_M  # noqa: F401  (the one subject-height range)
from skeleton.model import MAX_LENGTH_M, MAX_LENGTHS, MIN_LENGTH_M  # noqa: F401  (measured segment lengths)

SegmentStatusName = Literal["ok", "stale", "uncalibrated", "missing"]
CalibrationPose = Literal["n-pose", "t-pose", "heading-reset"]


class SegmentPose(BaseModel):
    """One segment in a skeleton frame."""

    orientation: list[float] = Field(
        min_length=4, max_length=4,
        description="segment-to-earth unit quaternion [w, x, y, z] (ENU), after calibration",
    )
    position: list[float] = Field(
        min_length=3, max_length=3,
        description="position of the segment's proximal joint, metres, earth frame; the root's (pelvis) is "
                    "the body's place (see SkeletonFrame.translation)",
    )
    status: SegmentStatusName = Field(description="ok | stale | uncalibrated | missing")


class JointAngles(BaseModel):
    """Angles of one joint, in degrees, in a named decomposition."""

    convention: str = Field(description="the decomposition, e.g. 'ZXY intrinsic (ISB knee)'")
    names: list[str] = Field(description="the name of each angle, in order")
    degrees: list[float] = Field(description="angle values, degrees, same order as names")


class SkeletonFrame(BaseModel):
    """One skeleton frame of one suit."""

    suit: str = Field(pattern=NAME_PATTERN)
    seq: int = Field(ge=0, description="frame sequence number, per suit, starting at 0")
    time: float = Field(description="server time of the frame, seconds since the Unix epoch")
    segments: dict[str, SegmentPose]
    joints: dict[str, JointAngles] = Field(default_factory=dict)
    translation: str | None = Field(
        default=None,
        description="how the root (the pelvis's position) is placed: from foot contacts (the stance foot "
                    "pinned), or why it is kept fixed at (0, 0, root height); null where not stated",
    )


class SegmentOrientation(BaseModel):
    """Latest orientation of one segment (zenoh ``bodycap/<suit>/orientation/<segment>``)."""

    suit: str
    segment: str
    time: float = Field(description="server time of the estimate, s since the Unix epoch")
    orientation: list[float] = Field(min_length=4, max_length=4, description="[w, x, y, z]")
    status: SegmentStatusName


class FilterHealth(BaseModel):
    """What the segment's orientation filter currently trusts (its last fused sample)."""

    at_rest: bool = Field(description="the rest detector holds: the gyroscope measures its bias")
    acc_rejected: bool = Field(description="the accelerometer was rejected (strong acceleration): tilt coasts")
    mag_disturbed: bool = Field(description="the magnetic field deviates from the learned reference: "
                                            "the magnetometer is not used, heading coasts")
    mag_skipped: int = Field(description="magnetometer samples that were unusable (NaN, zero, absurd) "
                                         "since the segment appeared")
    heading_observed: bool = Field(description="the magnetometer has set or corrected heading at least once")
    heading_age_s: float | None = Field(default=None, description="filter time since the magnetometer last "
                                                                  "corrected heading (null: never)")
    heading_unobserved: bool = Field(description="heading has not been corrected for longer than the "
                                                 "runtime's limit (5 s), or never: it drifts with the gyroscope")
    gyro_bias: list[float] = Field(min_length=3, max_length=3, description="gyroscope bias estimate, rad/s "
                                                                           "(sensor frame)")
    cov_trace: float = Field(description="trace of the 6x6 error covariance (rad² and (rad/s)²)")


class SegmentStats(BaseModel):
    """Live statistics of one segment."""

    name: str
    status: SegmentStatusName
    sample_rate_hz: float = Field(description="measured rate of valid samples over the last seconds")
    samples: int = Field(description="valid samples fused since the segment appeared")
    drops: dict[str, int] = Field(default_factory=dict, description="dropped payloads/samples by reason")
    latency_ms: float | None = Field(default=None, description="median receive-to-fused latency")
    clock_offset_s: float | None = Field(default=None, description="node clock to server clock offset")
    clock_drift_ppm: float | None = Field(default=None)
    calibrated: bool = False
    conflict: bool = Field(default=False, description="a second source (another clock id) published on this "
                                                      "segment in the last seconds; its samples were dropped "
                                                      "(drops['duplicate_source'])")
    health: FilterHealth | None = Field(default=None, description="the orientation filter's health; null "
                                                                  "until the filter has fused a sample")
    magcal: Literal["applied", "stale"] | None = Field(
        default=None, description="magnetometer calibration: applied to the samples, stale (made for another "
                                  "clock id than the node's latest samples: not applied), or null (none)")
    magcal_moved_ut: float | None = Field(
        default=None, description="how far (µT) the magnetometer calibration's tracked hard-iron offset has moved "
                                  "from the fitted one; null without a calibration or when it does not track")


class SuitStatus(BaseModel):
    """A suit with its segments and calibration state."""

    suit: str
    body_model: str
    height_m: float
    frame_rate_hz: float
    frames: int
    calibration: str | None = Field(default=None, description="pose of the last calibration, if any")
    segments: list[SegmentStats]
    rejected: dict[str, int] = Field(default_factory=dict,
                                     description="payloads on keys of this suit that were not admitted, by reason "
                                                 "(unknown_segment, segment_cap, bad_key; recent keys only)")
    server_id: str | None = Field(default=None, description="id of the server owning the suit (the one answering)")


class DirectoryServer(BaseModel):
    """One bodycap server seen on the zenoh network (its ``bodycap/@servers/<id>`` token and info)."""

    server_id: str
    api_url: str | None = Field(default=None, description="where its HTTP API (and viewer) answers; null: "
                                                          "no API, or its info was not read yet")
    suits: list[str] = Field(default_factory=list, description="suits it owns")
    standby: list[str] = Field(default_factory=list, description="suits it would fuse but another server owns")
    this: bool = Field(default=False, description="the server answering")


class DirectorySuit(BaseModel):
    """One suit seen on the zenoh network: an owner token, a node token or a suit of this server."""

    suit: str
    state: Literal["owned", "unowned"] = Field(description="owned: a server fuses it; unowned: nodes publish, "
                                                           "no server owns it")
    owner: str | None = Field(default=None, description="server id of the owner")
    owner_url: str | None = Field(default=None, description="the owner's API URL (open the suit there)")
    nodes: list[str] = Field(default_factory=list, description="segments with a node liveliness token")
    standby: list[str] = Field(default_factory=list, description="servers waiting to take the suit over")


class Directory(BaseModel):
    """Every server and suit on the zenoh network, as this server sees it (``GET /api/v1/directory``)."""

    server_id: str
    servers: list[DirectoryServer] = Field(default_factory=list)
    suits: list[DirectorySuit] = Field(default_factory=list)


class SegmentCalibrationQuality(BaseModel):
    segment: str
    residual_tilt_deg: float
    stillness_dps: float = Field(description="mean gyroscope norm over the window, degrees/s")


class CalibrationReport(BaseModel):
    suit: str
    pose: CalibrationPose
    time: float
    segments: list[SegmentCalibrationQuality]


# --- Session analysis (``GET /api/v1/sessions/{id}/analysis``, ``server.offline.analyze.summary``) --


class JointAngleRange(BaseModel):
    """Range of motion of one named angle of one joint over a session (calibrated frames only)."""

    joint: str
    angle: str = Field(description="the angle's name in its decomposition, e.g. flexion")
    convention: str = Field(description="the decomposition, e.g. 'ZXY intrinsic (ISB knee)'")
    min_deg: float
    max_deg: float
    range_of_motion_deg: float = Field(description="max_deg − min_deg")
    mean_deg: float
    peak_abs_deg: float
    mean_abs_velocity_dps: float = Field(description="mean |angular velocity|, degrees/s")
    peak_abs_velocity_dps: float


class SegmentDataQuality(BaseModel):
    """Data quality of one segment's raw samples over a session."""

    segment: str
    samples: int = Field(description="samples received")
    expected: int = Field(description="samples expected from the sequence numbers")
    dropped: int
    dropped_pct: float
    gaps: int = Field(description="intervals longer than 3 nominal sample periods")
    longest_gap_s: float
    rate_hz: float = Field(description="measured sample rate")
    bad_batches: int = Field(description="recorded payloads that could not be decoded")
    mag_present: bool = Field(description="the node sent magnetometer readings")
    mag_disturbed_pct: float = Field(description="share of samples flagged magnetically disturbed")
    mag_episodes: int = Field(description="runs of consecutive disturbed samples")
    frames_ok_pct: float | None = Field(default=None,
                                        description="share of frames showing the segment ok (none without frames)")
    frame_gaps: int | None = Field(default=None, description="runs of frames of the uniform series without data "
                                                             "from the segment, after its first data")
    longest_frame_gap_s: float | None = None


class FrameSeriesInfo(BaseModel):
    """The uniform frame series the joint statistics were computed on, and what it was made from."""

    recorded_frames: int
    grid_frames: int = Field(description="frames of the uniform series t_k = t_0 + k / rate")
    rate_hz: float
    resampled: bool = Field(description="the recorded frames were not on the grid and were resampled onto it")
    interval_p50_ms: float | None = Field(default=None, description="median interval between recorded frames")
    interval_p99_ms: float | None = None
    interval_max_ms: float | None = None
    repeated_rows: int = Field(default=0, description="recorded frames repeating the previous one while a "
                                                      "segment claimed data")
    frame_gaps: int = Field(default=0, description="recorded frame intervals over 3 frame periods")
    longest_frame_gap_s: float = 0.0
    first_calibrated_s: float | None = Field(default=None, description="first calibrated frame, s after the first frame")
    from_raw: bool = Field(default=False, description="irregular frames: the series was rebuilt from the raw "
                                                     "samples (the live filter re-run on their node-clock times)")


class SessionAnalysis(BaseModel):
    """Analytics of one session: per joint range of motion, per segment data quality."""

    session: str = Field(description="session id")
    suit: str
    duration_s: float
    complete_file: bool = Field(description="false for a file without summary (interrupted recording)")
    source: Literal["recorded frames", "reprocessed"] = Field(
        description="where the joint angles come from: the recorded frames, or raw samples reprocessed")
    joints: list[JointAngleRange]
    segments: list[SegmentDataQuality]
    labels: dict[str, str] = Field(default_factory=dict, description="the session's labels that are set")
    notes: list[str] = Field(default_factory=list, description="caveats of this analysis, in words")
    frames: FrameSeriesInfo | None = None
    conventions: dict[str, str] = Field(default_factory=dict, description="joint → the convention of its angles")
    gait: dict[str, Any] | None = Field(default=None, description=(
        "gait analysis: per foot strides, stride time, stance/swing %, stride length, speed; cadence, symmetry "
        "indices, contact events (s from the first frame), gait-cycle-normalised curves (101 points, mean and SD), "
        "root translation status, jumps (take-off, landing, flight time, height), notes on what could not be computed"))
    body_model: str | None = Field(default=None, description="the recorded body model preset")
    markers: list[dict[str, Any]] = Field(default_factory=list, description=(
        "recorded markers in time order: time_s (s from the first frame), label, source (api | sync)"))


COMPARE_MAX_SESSIONS = 8  # sessions one comparison takes at most
COMPARE_LABEL_MAX = 60    # characters of a session's label in a comparison


class SessionComparison(BaseModel):
    """Sessions side by side (``GET /api/v1/sessions/compare``); differences are to the first session."""

    reference: str = Field(description="label of the first session, the one the differences are to")
    sessions: list[dict[str, Any]] = Field(description=(
        "per session, in the order asked: label, session id, suit, body_model, duration_s, complete_file, labels"))
    notes: list[str] = Field(default_factory=list, description="caveats of the comparison, in words")
    curves: dict[str, dict[str, Any]] = Field(description=(
        "per <joint>_<side> (hip, knee, ankle; l, r): angle, curves (per session the normalised curve — strides, "
        "mean_deg, sd_deg, 101 points — or null), difference_rms_deg and difference_mean_deg (per session, to the "
        "first; null for the first or where not comparable), reasons (per session: why there is no value, or null)"))
    rom: list[dict[str, Any]] = Field(description=(
        "range of motion per joint angle: joint, angle, unit, values, difference, difference_pct, reasons (lists in "
        "session order; null where not computed, the reason saying why)"))
    gait: list[dict[str, Any]] = Field(description=(
        "per foot strides, stride_time_s, stance_pct, swing_pct, stride_length_m, speed_m_s, then cadence_spm and "
        "symmetry indices: item, foot, parameter, unit, values, difference, difference_pct, reasons"))
    markers: dict[str, list[dict[str, Any]]] = Field(default_factory=dict, description="label → that session's markers")
