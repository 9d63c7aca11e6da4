"""C3D export (biomechanics motion files) through ``ezc3d``: virtual markers of a body model.

Markers (``POINT``, millimetres, the frame of the given orientations — bodycap's z-up world,
x forward, y left in the body heading frame): for every segment in the given order
``<segment>_prox``, its proximal joint centre (the root's: the root position), and
``<segment>_end``, its distal end (``skeleton.distal_positions``).  A marker whose segment has no
measured orientation in a frame (status ``stale``/``missing``) is written as C3D marks an
invalid point: residual −1.  Per-frame per-segment status goes into one analog channel per
segment, ``<segment>_status``, sampled at the point rate (0 ok, 1 uncalibrated, 2 stale,
3 missing), since C3D has no text per frame.  Events (e.g. calibrations, labelled markers) go
into the ``EVENT`` group (context ``General``, label and description as given); ``metadata``
(frame of the orientations, resampling, source) into a ``BODYCAP`` parameter group.  The rate
is written as given (``POINT:RATE``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from skeleton.kinematics import distal_positions, forward_kinematics
from skeleton.model import BodyModel

STATUS_CODES = {"ok": 0, "uncalibrated": 1, "stale": 2, "missing": 3}


def marker_positions(model: BodyModel, q_segments: dict[str, np.ndarray], root_positions: np.ndarray | None = None,
                     order: list[str] | None = None) -> tuple[list[str], list[str], np.ndarray]:
    """``(labels, segment of each label, positions (n_markers, T, 3) in metres)``."""
    prox = forward_kinematics(model, q_segments, root_position=root_positions)
    dist = distal_positions(model, q_segments, prox)
    labels, owners, points = [], [], []
    for name in order or model.anatomical_order:
        labels += [f"{name}_prox", f"{name}_end"]
        owners += [name, name]
        points += [np.asarray(prox[name], dtype=float), np.asarray(dist[name], dtype=float)]
    return labels, owners, np.stack(points)


def write_c3d(path: str | Path, model: BodyModel, q_segments: dict[str, np.ndarray], rate_hz: float, *,
              status: dict[str, np.ndarray] | None = None, root_positions: np.ndarray | None = None,
              events: list[tuple[float, str, str]] | None = None, metadata: dict[str, object] | None = None) -> int:
    """Write a C3D of the virtual markers; returns the number of frames.

    ``q_segments``: segment orientations ``(T, 4)`` (a model segment left out takes its parent's);
    ``status``: segment → ``(T,)`` status names; ``events``: ``(seconds from the first frame,
    label, description)``.
    """
    try:
        import ezc3d
    except ImportError as err:  # pragma: no cover - ezc3d is a dependency
        raise ValueError("C3D export needs the ezc3d package (pip install ezc3d)") from err
    if not (np.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"rate_hz must be positive, got {rate_hz!r}")
    order = [s for s in model.anatomical_order if s in q_segments]
    if not order:
        raise ValueError("nothing to export: no segment orientations of the body model given")
    labels, owners, pts = marker_positions(model, q_segments, root_positions, order)
    frames = pts.shape[1]
    status = {s: np.asarray(v).astype(str).reshape(-1) for s, v in (status or {}).items() if s in order}
    for s, v in status.items():
        if len(v) != frames:
            raise ValueError(f"status of {s!r} has {len(v)} entries but the orientations have {frames} frames")

    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = np.array([float(rate_hz)])
    c["parameters"]["POINT"]["LABELS"]["value"] = tuple(labels)
    c["parameters"]["POINT"]["DESCRIPTIONS"]["value"] = tuple(
        f"{'proximal joint centre' if lab.endswith('_prox') else 'distal end'} of {o}" for lab, o in zip(labels, owners))
    c["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    points = np.ones((4, len(labels), frames))
    points[:3] = np.transpose(pts, (2, 0, 1)) * 1000.0
    residuals = np.zeros((1, len(labels), frames))
    for k, owner in enumerate(owners):
        if owner in status:
            residuals[0, k, np.isin(status[owner], ("stale", "missing"))] = -1.0
    c["data"]["points"] = points
    c["data"]["meta_points"] = {"residuals": residuals, "camera_masks": np.zeros((7, len(labels), frames), dtype=bool)}
    if status:
        names = list(status)
        c["parameters"]["ANALOG"]["RATE"]["value"] = np.array([float(rate_hz)])
        c["parameters"]["ANALOG"]["LABELS"]["value"] = tuple(f"{s}_status" for s in names)
        c["parameters"]["ANALOG"]["DESCRIPTIONS"]["value"] = tuple(
            "0 ok, 1 uncalibrated, 2 stale, 3 missing" for _ in names)
        c["parameters"]["ANALOG"]["UNITS"]["value"] = tuple("code" for _ in names)
        codes = np.stack([[STATUS_CODES.get(v, 3) for v in status[s]] for s in names]).astype(float)
        c["data"]["analogs"] = codes[None]
    for seconds, label, description in events or []:
        minutes = int(seconds // 60)
        c.add_event([minutes, float(seconds - 60 * minutes)], context="General", label=label, description=description)
    for key, value in (metadata or {}).items():
        c.add_parameter("BODYCAP", key.upper()[:30], [str(value)[:255]])
    path = Path(path)
    if path.suffix.lower() == ".c3d":
        c.write(str(path))
    else:  # ezc3d appends ".c3d" to any other name: write beside, then move to the name asked for
        written = path.with_name(path.name + ".c3d")
        c.write(str(written))
        written.replace(path)
    return frames
