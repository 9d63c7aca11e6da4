"""OpenSim/OpenSense: bodycap segments → model bodies, and the IMU placer / IMU IK setup files.

OpenSense reads an orientation ``.sto`` (``skeleton.export.write_sto``) whose columns are
``<body>_imu``: the IMU placer attaches each column to the model body of that name (a column
naming no body is ignored), taking the file's first row as the calibration pose (the model's
default pose); the IMU inverse-kinematics tool then tracks the orientations.  This module maps
bodycap's segment names to the bodies of a model (``RAJAGOPAL2015``: the OpenSense model
``Rajagopal2015_opensense.osim``; docs/skeleton.md has the table and the choices) and writes the
two setup XML files.  It never imports ``opensim``: the files are plain XML that OpenSim 4.x
loads (``tests/offline`` runs them through the real package where it is installed).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Iterable
from xml.sax.saxutils import escape

# bodycap segment → body of the Rajagopal 2015 OpenSense model.  The model has no head body (the
# head is part of ``torso``), so ``head`` is not mapped: two sensors on one body would need one
# column name twice.  ``--map head=<body>`` maps it where a model has such a body.
RAJAGOPAL2015: dict[str, str] = {
    "pelvis": "pelvis", "torso": "torso",
    "thigh_r": "femur_r", "thigh_l": "femur_l", "shank_r": "tibia_r", "shank_l": "tibia_l",
    "foot_r": "calcn_r", "foot_l": "calcn_l",
    "upper_arm_r": "humerus_r", "upper_arm_l": "humerus_l", "forearm_r": "radius_r", "forearm_l": "radius_l",
    "hand_r": "hand_r", "hand_l": "hand_l",
}
MODELS: dict[str, dict[str, str]] = {"rajagopal2015": RAJAGOPAL2015}
MODEL_FILES = {"rajagopal2015": "Rajagopal2015_opensense.osim"}

# bodycap's world is z up (x forward, y left in the body heading frame); OpenSim's ground is y up
# (x forward, z right): a rotation of −90° about x turns one into the other.
SENSOR_TO_OPENSIM = (-math.pi / 2, 0.0, 0.0)


def parse_map(items: Iterable[str] | None) -> dict[str, str]:
    """``["seg=body", ...]`` → ``{seg: body}``; ``seg=`` (empty body) leaves the segment out."""
    out: dict[str, str] = {}
    for item in items or []:
        seg, sep, body = item.partition("=")
        seg, body = seg.strip(), body.strip()
        if not sep or not seg:
            raise ValueError(f"--map {item!r}: expected SEGMENT=BODY, e.g. --map head=torso")
        out[seg] = body
    return out


def body_mapping(model: str | None, segments: Iterable[str], overrides: dict[str, str] | None = None
                 ) -> tuple[dict[str, str], list[str]]:
    """``({segment: body}, unmapped segments)`` for the segments given, in their order.

    ``model``: a name of :data:`MODELS` or ``None`` (no renaming: every segment maps to
    itself); ``overrides`` take precedence (an empty body leaves the segment out).  Two segments
    on one body, or an override of a segment not given, raise ``ValueError``.
    """
    segments = list(segments)
    if model is not None and model not in MODELS:
        raise ValueError(f"unknown OpenSim model {model!r}: choose {', '.join(MODELS)}")
    table = dict(MODELS[model]) if model else {s: s for s in segments}
    for seg, body in (overrides or {}).items():
        if seg not in segments:
            raise ValueError(f"--map {seg}={body}: the session has no segment {seg!r} (segments: {', '.join(segments)})")
        table[seg] = body
    mapping = {s: table[s] for s in segments if table.get(s)}
    unmapped = [s for s in segments if not table.get(s)]
    seen: dict[str, str] = {}
    for seg, body in mapping.items():
        if body in seen:
            raise ValueError(f"segments {seen[body]!r} and {seg!r} both map to body {body!r}: "
                             f"OpenSense takes one sensor per body (--map {seg}= leaves one out)")
        seen[body] = seg
    return mapping, unmapped


def _vec(v: Iterable[float]) -> str:
    return " ".join(repr(float(c)) for c in v)


def _document(tag: str, props: list[tuple[str, str]]) -> str:
    lines = ['<?xml version="1.0" encoding="UTF-8" ?>', '<OpenSimDocument Version="40000">', f"\t<{tag}>"]
    lines += [f"\t\t<{k}>{escape(v)}</{k}>" for k, v in props]
    lines += [f"\t</{tag}>", "</OpenSimDocument>", ""]
    return "\n".join(lines)


def write_placer_setup(path: str | Path, *, model_file: str, orientations_file: str, output_model_file: str,
                       base_imu_label: str = "pelvis_imu", base_heading_axis: str = "x",
                       sensor_to_opensim=SENSOR_TO_OPENSIM) -> None:
    """IMU placer setup: the model, the orientation file (its first row is the calibration
    pose), the rotation into OpenSim's ground, the base IMU and its forward axis."""
    Path(path).write_text(_document("IMUPlacer", [
        ("model_file", model_file),
        ("base_imu_label", base_imu_label),
        ("base_heading_axis", base_heading_axis),
        ("sensor_to_opensim_rotations", _vec(sensor_to_opensim)),
        ("orientation_file_for_calibration", orientations_file),
        ("output_model_file", output_model_file),
    ]), encoding="utf-8")


def write_ik_setup(path: str | Path, *, model_file: str, orientations_file: str, time_range: tuple[float, float],
                   output_motion_file: str, results_directory: str = ".",
                   sensor_to_opensim=SENSOR_TO_OPENSIM) -> None:
    """IMU inverse-kinematics setup: the placed model, the orientations, the time range."""
    Path(path).write_text(_document("IMUInverseKinematicsTool", [
        ("results_directory", results_directory),
        ("model_file", model_file),
        ("time_range", _vec(time_range)),
        ("output_motion_file", output_motion_file),
        ("report_errors", "false"),
        ("sensor_to_opensim_rotations", _vec(sensor_to_opensim)),
        ("orientations_file", orientations_file),
    ]), encoding="utf-8")
