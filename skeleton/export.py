"""Exports of segment orientations: BVH (Blender, motion-capture tools), CSV, OpenSim ``.sto``.

Inputs are time series of segment orientations ``(T, 4)`` (segment-to-world, z-up world such as
the body heading frame of a calibration) of a body model.  Formats (docs/skeleton.md):

- BVH: hierarchy from the body model (the N-pose is the rest pose), metres (``scale`` to
  change), Y up and the subject facing +Z; root channels ``Xposition Yposition Zposition
  Zrotation Xrotation Yrotation``, joints ``Zrotation Xrotation Yrotation`` (degrees, continuous).
- CSV: optional ``# key: value`` metadata lines, then a header row ``time_s``, per segment
  ``<segment>_qw, _qx, _qy, _qz`` (and ``<segment>_status`` when statuses are given; the
  quaternion cells of a ``stale``/``missing`` row are empty), ``<joint>_<angle>_deg`` per angle
  (empty where NaN).
- OpenSim ``.sto`` orientations as OpenSense reads them: optional ``key=value`` metadata lines,
  ``DataRate``, ``DataType=Quaternion``, ``version=3``, ``OpenSimVersion``, ``endheader``, then
  tab-separated ``time`` and ``<segment>_imu`` (or given) columns, each cell ``w,x,y,z``.
- Status companion (``write_status``): CSV ``time_s`` + ``<segment>_status`` per segment, for the
  formats that cannot hold text per frame (``.sto``, BVH).

Rates are written exactly: ``Frame Time`` is the shortest decimal that reads back as
``1 / rate`` and ``DataRate`` the shortest that reads back as the rate.

Writers take a path or an open text file; they never import the server or the API.
"""

from __future__ import annotations

import contextlib
import csv
import io
import math
from pathlib import Path
from typing import IO, Iterator

import numpy as np

from estimators import quaternion as quat
from skeleton.kinematics import JointAngleSeries
from skeleton.model import BodyModel
from skeleton.rotations import to_sequence, unwrap_time

# world (x forward, y left, z up) → BVH (X left, Y up, Z forward)
BVH_FROM_WORLD = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
_Q_BVH = quat.from_matrix(BVH_FROM_WORLD)


@contextlib.contextmanager
def _text_out(target: str | Path | IO[str]) -> Iterator[IO[str]]:
    if isinstance(target, (str, Path)):
        with open(target, "w", encoding="utf-8", newline="") as f:
            yield f
    else:
        yield target


def _series(q_segments: dict[str, np.ndarray]) -> tuple[dict[str, np.ndarray], int]:
    out = {}
    length = None
    for name, q in q_segments.items():
        a = np.asarray(q, dtype=float)
        if a.ndim == 1:
            a = a[None]
        if a.ndim != 2 or a.shape[1] != 4:
            raise ValueError(f"orientations of {name!r} must have shape (T, 4), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"orientations of {name!r} contain NaN or inf")
        if np.any(np.linalg.norm(a, axis=1) < 1e-9):
            raise ValueError(f"orientations of {name!r} contain a zero quaternion")
        if length is not None and len(a) != length:
            raise ValueError(f"orientation series differ in length: {name!r} has {len(a)} frames, others {length}")
        length = len(a)
        out[name] = quat.normalize(a)
    if length is None:
        raise ValueError("nothing to export: no segment orientations given")
    return out, length


def _check_time(t: np.ndarray, frames: int) -> np.ndarray:
    t = np.asarray(t, dtype=float).reshape(-1)
    if len(t) != frames:
        raise ValueError(f"time has {len(t)} entries but the orientations have {frames} frames")
    if not np.all(np.isfinite(t)):
        raise ValueError("time contains NaN or inf")
    return t


def _fmt(x: float, digits: int) -> str:
    return f"{x:.{digits}f}"


_ROWS_AT_ONCE = 4096  # rows formatted by one %-operation (bounds the temporary Python floats)


def _format_rows(table: np.ndarray, row_format: str):
    """The text of the rows of ``table`` (n, k), each ``row_format % row`` (``%.Nf`` fields give
    the digits of :func:`_fmt`), a block of rows per %-operation."""
    table = np.asarray(table, dtype=float)
    for start in range(0, len(table), _ROWS_AT_ONCE):
        block = table[start:start + _ROWS_AT_ONCE]
        yield (row_format * len(block)) % tuple(block.ravel().tolist())


def _fmt_column(col: np.ndarray, digits: int, empty: np.ndarray | None = None) -> list[str]:
    """:func:`_fmt` of each value of ``col``; ``""`` where not finite or where ``empty``."""
    col = np.asarray(col, dtype=float).reshape(-1)
    cells = "".join(_format_rows(col[:, None], f"%.{digits}f\x00")).split("\x00")[:-1]
    blank = ~np.isfinite(col) if empty is None else np.asarray(empty, dtype=bool)
    for k in np.flatnonzero(blank).tolist():
        cells[k] = ""
    return cells


def exact(x: float) -> str:
    """The shortest decimal that reads back as ``x`` (``0.01``, ``100.0``)."""
    return repr(float(x))


NO_DATA = ("stale", "missing")  # statuses whose rows hold no measured orientation


def _metadata_value(v) -> str:
    return " ".join(str(v).split())  # one line, no tabs


def write_bvh(target: str | Path | IO[str], model: BodyModel, q_segments: dict[str, np.ndarray], rate_hz: float,
              root_positions: np.ndarray | None = None, scale: float = 1.0) -> None:
    """BVH of the body: every segment of ``model`` is a joint; a segment missing from
    ``q_segments`` keeps its parent's orientation.  ``root_positions`` (T, 3) in the world frame
    (default: the root at ``(0, 0, model.root_height)``)."""
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"rate_hz must be positive, got {rate_hz!r}")
    q_in, frames = _series({k: v for k, v in q_segments.items() if k in model})
    world: dict[str, np.ndarray] = {}
    for name in model.order:
        parent = model.segment(name).parent
        world[name] = q_in.get(name, world[parent] if parent else quat.identity((frames,)))
    if root_positions is None:
        root_positions = np.broadcast_to([0.0, 0.0, model.root_height], (frames, 3))
    root_positions = np.asarray(root_positions, dtype=float)
    if root_positions.shape != (frames, 3) or not np.all(np.isfinite(root_positions)):
        raise ValueError(f"root_positions must be finite with shape ({frames}, 3), got {root_positions.shape}")

    channels: list[np.ndarray] = [(root_positions @ BVH_FROM_WORLD.T) * scale]
    lines = ["HIERARCHY"]

    def emit(name: str, depth: int) -> None:
        seg = model.segment(name)
        pad = "\t" * depth
        off = BVH_FROM_WORLD @ model.offset_of(name) * scale
        if seg.parent is None:
            lines.append(f"ROOT {name}")
            local = world[name]
        else:
            lines.append(f"{pad}JOINT {name}")
            local = quat.multiply(quat.conjugate(world[seg.parent]), world[name])
        lines.append(f"{pad}{{")
        lines.append(f"{pad}\tOFFSET {' '.join(_fmt(c, 6) for c in off)}")
        if seg.parent is None:
            lines.append(f"{pad}\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation")
        else:
            lines.append(f"{pad}\tCHANNELS 3 Zrotation Xrotation Yrotation")
        local_bvh = quat.multiply(quat.multiply(_Q_BVH, local), quat.conjugate(_Q_BVH))
        channels.append(np.degrees(unwrap_time(to_sequence("zxy", local_bvh))))
        kids = model.children(name)
        for child in kids:
            emit(child.name, depth + 1)
        if not kids:
            end = BVH_FROM_WORLD @ (seg.length * np.asarray(seg.axis)) * scale
            lines.append(f"{pad}\tEnd Site")
            lines.append(f"{pad}\t{{")
            lines.append(f"{pad}\t\tOFFSET {' '.join(_fmt(c, 6) for c in end)}")
            lines.append(f"{pad}\t}}")
        lines.append(f"{pad}}}")

    emit(model.root.name, 0)
    lines += ["MOTION", f"Frames: {frames}", f"Frame Time: {exact(1.0 / rate_hz)}"]
    table = np.concatenate(channels, axis=1)
    with _text_out(target) as f:
        f.write("\n".join(lines) + "\n")
        for text in _format_rows(table, " ".join(["%.4f"] * table.shape[1]) + "\n"):
            f.write(text)


def write_csv(target: str | Path | IO[str], t: np.ndarray, q_segments: dict[str, np.ndarray],
              angles: dict[str, JointAngleSeries] | None = None, *,
              status: dict[str, np.ndarray] | None = None, metadata: dict[str, object] | None = None,
              markers: list[str] | None = None) -> None:
    """CSV: ``# key: value`` metadata lines (if any), a header row, then one row per frame: time,
    per-segment quaternion (+ status), per-joint angles (degrees).  With ``status``, a segment's
    quaternion cells are empty in its ``stale``/``missing`` rows; NaN angles are empty cells.
    With ``markers`` (one text per frame, empty for none), a last ``marker`` column."""
    q_in, frames = _series(q_segments)
    t = _check_time(t, frames)
    status = _check_status(status, q_in, frames)
    header = ["time_s"]
    blocks: list[tuple[str, object]] = [("num", t[:, None])]
    for name, q in q_in.items():
        header += [f"{name}_q{c}" for c in "wxyz"]
        if name in status:
            header.append(f"{name}_status")
            blocks.append(("quat+status", (q, status[name])))
        else:
            blocks.append(("num", q))
    for joint, series in (angles or {}).items():
        deg = np.asarray(series.degrees, dtype=float).reshape(frames, -1)
        header += [f"{joint}_{n}_deg" for n in series.names]
        blocks.append(("num", deg))
    columns: list[list[str]] = []
    for kind, block in blocks:
        if kind == "num":
            arr = np.asarray(block)
            for k in range(arr.shape[1]):
                col = arr[:, k]
                columns.append(_fmt_column(col, 6))
        else:
            q, st = block
            empty = np.isin(st, NO_DATA)
            for k in range(4):
                columns.append(_fmt_column(q[:, k], 6, empty))
            columns.append([str(v) for v in st])
    if markers is not None:
        if len(markers) != frames:
            raise ValueError(f"markers have {len(markers)} entries but the orientations have {frames} frames")
        header.append("marker")
        columns.append([str(m) for m in markers])
    with _text_out(target) as f:
        for key, value in (metadata or {}).items():
            f.write(f"# {key}: {_metadata_value(value)}\n")
        w = csv.writer(f, lineterminator="\n")
        w.writerow(header)
        w.writerows(zip(*columns))


def _check_status(status, q_in, frames) -> dict[str, np.ndarray]:
    out = {}
    for name, st in (status or {}).items():
        if name not in q_in:
            continue
        a = np.asarray(st).astype(str).reshape(-1)
        if len(a) != frames:
            raise ValueError(f"status of {name!r} has {len(a)} entries but the orientations have {frames} frames")
        out[name] = a
    return out


def write_status(target: str | Path | IO[str], t: np.ndarray, status: dict[str, np.ndarray],
                 metadata: dict[str, object] | None = None) -> None:
    """Per-frame per-segment status beside a file that cannot hold it: ``# key: value``
    metadata lines, then ``time_s`` and ``<segment>_status`` columns."""
    t = np.asarray(t, dtype=float).reshape(-1)
    cols = {name: np.asarray(st).astype(str).reshape(-1) for name, st in status.items()}
    for name, a in cols.items():
        if len(a) != len(t):
            raise ValueError(f"status of {name!r} has {len(a)} entries but time has {len(t)}")
    with _text_out(target) as f:
        for key, value in (metadata or {}).items():
            f.write(f"# {key}: {_metadata_value(value)}\n")
        w = csv.writer(f, lineterminator="\n")
        w.writerow(["time_s"] + [f"{name}_status" for name in cols])
        w.writerows(zip(_fmt_column(t, 6, np.zeros(len(t), dtype=bool)), *cols.values()))


def write_sto(target: str | Path | IO[str], t: np.ndarray, quats: dict[str, np.ndarray], rate_hz: float,
              opensim_version: str = "4.5", *, columns: dict[str, str] | None = None,
              metadata: dict[str, object] | None = None) -> None:
    """OpenSim/OpenSense orientation file; columns ``<segment>_imu`` (or ``columns[segment]``)
    of ``w,x,y,z``; ``metadata`` as extra ``key=value`` header lines (OpenSim keeps them as table
    metadata).

    The orientations are written as given (this project's z-up world); in OpenSense set
    ``sensor_to_opensim_rotations`` to (−π/2, 0, 0) to turn them into OpenSim's y-up ground.
    """
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"rate_hz must be positive, got {rate_hz!r}")
    q_in, frames = _series(quats)
    t = _check_time(t, frames)
    names = [(columns or {}).get(name, f"{name}_imu") for name in q_in]
    if len(set(names)) != len(names):
        raise ValueError(f"two segments share one .sto column: {names}")
    buf = io.StringIO()
    for key, value in (metadata or {}).items():
        if "=" in str(key) or not str(key).strip():
            raise ValueError(f"metadata key {key!r} must be non-empty and contain no '='")
        buf.write(f"{key}={_metadata_value(value)}\n")
    buf.write(f"DataRate={exact(rate_hz)}\nDataType=Quaternion\nversion=3\nOpenSimVersion={opensim_version}\nendheader\n")
    buf.write("\t".join(["time"] + names) + "\n")
    table = np.concatenate([t[:, None]] + [np.asarray(q, dtype=float).reshape(frames, 4) for q in q_in.values()], axis=1)
    for text in _format_rows(table, "\t".join(["%.6f"] + [",".join(["%.8f"] * 4)] * len(q_in)) + "\n"):
        buf.write(text)
    with _text_out(target) as f:
        f.write(buf.getvalue())
