"""BROAD dataset loader and the dataset's official error metric.

BROAD (Laidig, Caruso, Cereatti, Seel, Data 6(7):72, 2021; CC-BY-4.0) holds IMU trials with an
optical reference.  Each HDF5 file has ``imu_gyr`` [rad/s], ``imu_acc`` [m/s²], ``imu_mag`` [µT],
``opt_quat`` ([w,x,y,z] sensor-to-ENU, NaN where markers were lost), ``movement`` (bool) and the
attribute ``sampling_rate``.  The metric (dataset README): error quaternion
``e = q_est ⊗ q_ref⁻¹`` (earth frame); total ``2·acos|e_w|``, heading ``2·atan(|e_z|/|e_w|)``,
inclination ``2·acos(sqrt(e_w² + e_z²))``; RMSE in degrees over ``movement`` samples with a
finite reference; a group's figure is the mean of its trials' RMSEs.

This module only reads files and computes errors; it never imports the server or the API.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from estimators import quaternion as quat

__all__ = ["Trial", "load_trial", "list_trials", "trial_groups", "errors", "rmse", "default_broad_dir"]


@dataclass(frozen=True)
class Trial:
    name: str
    rate_hz: float
    gyr: np.ndarray
    acc: np.ndarray
    mag: np.ndarray
    quat_ref: np.ndarray
    movement: np.ndarray
    groups: tuple[str, ...] = field(default=())

    @property
    def n(self) -> int:
        return len(self.gyr)


def default_broad_dir() -> Path | None:
    """``$BODYCAP_BROAD`` if set, else ``../shared/data/broad`` next to the repository, if present."""
    env = os.environ.get("BODYCAP_BROAD")
    if env:
        return Path(env)
    here = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "broad"
    return here.resolve() if here.is_dir() else None


def trial_groups(directory: Path | str) -> dict[str, tuple[str, ...]]:
    """Trial name → group names, from ``trials.json`` (empty when the file is absent)."""
    path = Path(directory) / "trials.json"
    if not path.is_file():
        return {}
    data = json.loads(path.read_text())
    return {name: tuple(info.get("groups", ())) for name, info in data.get("trials", {}).items()}


def list_trials(directory: Path | str) -> list[Path]:
    """The trial files (``*.hdf5``) in a BROAD folder, sorted; raises if the folder has none."""
    directory = Path(directory)
    if not directory.is_dir():
        raise FileNotFoundError(f"BROAD folder not found: {directory}")
    files = sorted(directory.glob("*.hdf5"))
    if not files:
        raise FileNotFoundError(f"no BROAD trials (*.hdf5) in {directory}")
    return files


def load_trial(path: Path | str) -> Trial:
    """Read one BROAD trial file."""
    import h5py  # imported here: only the benchmark needs it

    path = Path(path)
    with h5py.File(path, "r") as f:
        missing = [k for k in ("imu_gyr", "imu_acc", "imu_mag", "opt_quat", "movement") if k not in f]
        if missing:
            raise ValueError(f"{path.name}: not a BROAD trial, missing datasets {missing}")
        rate = float(f.attrs.get("sampling_rate", 0.0))
        if not rate > 0:
            raise ValueError(f"{path.name}: attribute sampling_rate missing or not positive")
        trial = Trial(
            name=path.stem,
            rate_hz=rate,
            gyr=np.asarray(f["imu_gyr"], dtype=float),
            acc=np.asarray(f["imu_acc"], dtype=float),
            mag=np.asarray(f["imu_mag"], dtype=float),
            quat_ref=np.asarray(f["opt_quat"], dtype=float),
            movement=np.asarray(f["movement"], dtype=bool),
            groups=trial_groups(path.parent).get(path.stem, ()),
        )
    return trial


def errors(q_est: np.ndarray, q_ref: np.ndarray) -> dict[str, np.ndarray]:
    """Per-sample total, heading and inclination errors (degrees) per the BROAD definition."""
    e = quat.multiply(q_est, quat.conjugate(q_ref))
    ew = np.abs(e[..., 0])
    ez = np.abs(e[..., 3])
    total = 2.0 * np.arccos(np.clip(ew, 0.0, 1.0))
    heading = 2.0 * np.arctan2(ez, ew)
    incl = 2.0 * np.arccos(np.clip(np.sqrt(ew * ew + ez * ez), 0.0, 1.0))
    return {"total": np.degrees(total), "heading": np.degrees(heading), "inclination": np.degrees(incl)}


def rmse(q_est: np.ndarray, trial: Trial) -> dict[str, float]:
    """RMSE (degrees) of total, heading and inclination error over the trial's movement samples."""
    valid = trial.movement & np.all(np.isfinite(trial.quat_ref), axis=1)
    if not np.any(valid):
        raise ValueError(f"{trial.name}: no movement samples with a finite reference")
    err = errors(q_est[valid], trial.quat_ref[valid])
    return {k: float(np.sqrt(np.mean(v * v))) for k, v in err.items()}
