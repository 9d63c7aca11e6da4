"""bodycap skeleton: body models, sensor-to-segment calibration, kinematics, joint angles, exports,
root translation, gait and jump analysis.

Turns per-sensor orientations into a body.  Conventions and decisions: docs/skeleton.md.
This package imports ``estimators`` (quaternion maths) only: it must never import ``server`` or
``api``.  The simulator lives in :mod:`skeleton.simulate` (imported on demand).
"""

from skeleton.calibration import Calibration, CalibrationError, calibrate, pose_orientation
from skeleton.export import write_bvh, write_csv, write_sto
from skeleton.gait import GaitResult, detect_events, gait_parameters, normalised_cycles, stance_mask
from skeleton.jumps import Jump, JumpResult, detect_jumps
from skeleton.kinematics import (JOINTS, Joint, JointAngleSeries, distal_positions, forward_kinematics, joint_angles,
                                 positions_and_angles)
from skeleton.model import PRESETS, BodyModel, BodyModelError, Segment, load_model, load_preset, model_from_dict
from skeleton.translation import Translation, root_from_orientations, root_translation

__all__ = [
    "BodyModel", "BodyModelError", "Segment", "PRESETS", "load_model", "load_preset", "model_from_dict",
    "Calibration", "CalibrationError", "calibrate", "pose_orientation",
    "JOINTS", "Joint", "JointAngleSeries", "forward_kinematics", "distal_positions", "joint_angles", "positions_and_angles",
    "write_bvh", "write_csv", "write_sto",
    "GaitResult", "detect_events", "gait_parameters", "normalised_cycles", "stance_mask",
    "Translation", "root_translation", "root_from_orientations", "Jump", "JumpResult", "detect_jumps",
]
