"""Session exports: segment orientations of a session as BVH, CSV or OpenSim ``.sto``.

Uses the skeleton package's writers (BVH for animation tools, CSV with joint angles, OpenSim
``.sto`` orientations for OpenSense).  Takes the recorded skeleton frames, or reprocesses the
raw samples when the file has none (e.g. a recovered file cut before the first frame).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

FORMATS = ("bvh", "csv", "sto")


def export(path: Path, fmt: str, out: Path, preset: str | None = None) -> tuple[int, str]:
    """Write the export; returns ``(frames, source)``."""
    import skeleton
    from skeleton import export as writers

    from server.offline import reprocess
    from server.session.load import load_session

    if fmt not in FORMATS:
        raise ValueError(f"unknown format {fmt!r}: choose bvh, csv or sto")
    data = load_session(path, frames=True, orientations=False)
    t, q, model, source = reprocess.segment_series(data, preset)
    if len(t) < 2:
        raise ValueError(f"{path} has fewer than 2 frames to export")
    rate = float(1.0 / np.median(np.diff(t)))
    rel = t - t[0]
    if fmt == "bvh":
        positions = skeleton.forward_kinematics(model, q)
        writers.write_bvh(out, model, q, rate, root_positions=positions[model.root.name])
    elif fmt == "csv":
        writers.write_csv(out, rel, q, skeleton.joint_angles(model, q))
    else:
        writers.write_sto(out, rel, q, rate)
    return len(t), source
