"""``bodycap node replay FILE``: publish a BROAD HDF5 trial as one live segment.

Reads ``imu_gyr`` (rad/s), ``imu_acc`` (m/s²), ``imu_mag`` (µT) and the ``sampling_rate``
attribute, then publishes the samples in real time (times ``speed``) as one node with its own
clock, exactly like hardware.  Non-finite samples in the file are published as they are: the
server counts and drops them.

This module must never import the server runtime or ``api``.
"""

from __future__ import annotations

import random
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh

from clients.node.publisher import NodeClock, NodePublisher
from clients.node.sim import run_paced


@dataclass
class Trial:
    rate_hz: float
    gyr: np.ndarray
    acc: np.ndarray
    mag: np.ndarray | None

    def __len__(self) -> int:
        return len(self.gyr)


def load_trial(path: str | Path) -> Trial:
    """Read a BROAD trial; raises ValueError naming what is missing or malformed."""
    import h5py

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"trial file not found: {path}")
    try:
        with h5py.File(path, "r") as f:
            missing = [k for k in ("imu_gyr", "imu_acc") if k not in f]
            if missing:
                raise ValueError(f"{path}: not a BROAD trial, missing datasets {missing}")
            if "sampling_rate" not in f.attrs:
                raise ValueError(f"{path}: missing the 'sampling_rate' attribute")
            rate = float(np.asarray(f.attrs["sampling_rate"]).reshape(()))
            gyr = np.asarray(f["imu_gyr"], dtype=np.float64)
            acc = np.asarray(f["imu_acc"], dtype=np.float64)
            mag = np.asarray(f["imu_mag"], dtype=np.float64) if "imu_mag" in f else None
    except OSError as exc:
        raise ValueError(f"{path}: cannot read as HDF5: {exc}") from exc
    if not rate > 0:
        raise ValueError(f"{path}: sampling_rate must be positive, got {rate}")
    shapes = {gyr.shape, acc.shape} | ({mag.shape} if mag is not None else set())
    if len(shapes) != 1 or gyr.ndim != 2 or gyr.shape[1] != 3 or len(gyr) == 0:
        raise ValueError(f"{path}: imu_gyr/imu_acc/imu_mag must share one (N,3) shape, got {shapes}")
    return Trial(rate, gyr, acc, mag)


def run_replay(session: zenoh.Session, path: str | Path, *, suit: str, segment: str,
               stop: threading.Event, speed: float = 1.0, batch: int = 1, loop: bool = False) -> int:
    """Publish the trial in real time × ``speed``; returns the samples sent."""
    if speed <= 0:
        raise ValueError(f"speed must be positive, got {speed}")
    trial = load_trial(path)
    clock = NodeClock.random(random.Random(f"replay:{suit}:{segment}"))
    node = NodePublisher(session, suit, segment)
    n = len(trial)
    position = 0

    def publish(k: int) -> int:
        nonlocal position
        if not loop:
            k = min(k, n - position)
        idx = np.arange(position, position + k)
        rows = idx % n
        t_us = clock.to_us(idx / trial.rate_hz)
        node.send(t_us, trial.gyr[rows], trial.acc[rows], None if trial.mag is None else trial.mag[rows])
        position += k
        return k

    try:
        duration = None if loop else n / (trial.rate_hz * speed)
        return run_paced(publish, trial.rate_hz * speed, batch, stop, duration_s=duration)
    finally:
        node.close()
