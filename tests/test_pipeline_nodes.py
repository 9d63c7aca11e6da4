"""The IMU node processes on their own: ``bodycap node serial`` (pseudo-terminal) and
``bodycap node replay`` (a BROAD trial), received by a real zenoh session standing in for the
server's listener on a free loopback port.
"""

from __future__ import annotations

import os
import pty
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from pipeline_helpers import free_port, spawn, stop, wait_until
from server.protocol import wire
from server.protocol.zenoh_config import build_config


class Listener:
    """A listening session collecting raw batches and liveliness events of one suit."""

    def __init__(self, suit: str):
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.session = zenoh.open(build_config("server", listen=[self.endpoint]))
        self.batches: list[tuple[str, wire.Batch]] = []
        self.tokens: list[tuple[str, str]] = []
        self._lock = threading.Lock()
        self._subs = [
            self.session.declare_subscriber(f"bodycap/{suit}/imu/*", self._on_sample),
            self.session.liveliness().declare_subscriber(f"bodycap/{suit}/node/*", self._on_token, history=True),
        ]

    def _on_sample(self, sample) -> None:
        with self._lock:
            self.batches.append((str(sample.key_expr), wire.decode_batch(sample.payload.to_bytes())))

    def _on_token(self, sample) -> None:
        with self._lock:
            self.tokens.append((str(sample.key_expr), str(sample.kind)))

    def samples(self) -> int:
        with self._lock:
            return sum(len(b) for _, b in self.batches)

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self.session.close()


@pytest.fixture
def listener():
    made = []

    def make(suit):
        made.append(Listener(suit))
        return made[-1]

    yield make
    for lst in made:
        lst.close()


def test_serial_node_publishes_every_csv_line_with_a_liveliness_token(listener, tmp_path):
    lst = listener("bench")
    master, slave = pty.openpty()
    node = spawn("node", "serial", "--port", os.ttyname(slave), "--suit", "bench", "--segment", "pelvis",
                 "--zenoh-connect", lst.endpoint, log=tmp_path / "serial.log")
    try:
        assert wait_until(lambda: ("bodycap/bench/node/pelvis", "SampleKind.PUT") in lst.tokens, 15.0), \
            (tmp_path / "serial.log").read_text()
        lines = [f"{1000 + 10_000 * i},0.01,0.02,0.03,0.1,0.2,9.8,20,0,-40\n" for i in range(50)]
        lines.insert(10, "this,is,not,a,sample\n")
        os.write(master, "".join(lines).encode())
        assert wait_until(lambda: lst.samples() >= 50, 10.0), f"received {lst.samples()} of 50 samples"
        t = np.concatenate([b.t_us for _, b in lst.batches])
        assert np.array_equal(t, 1000 + 10_000 * np.arange(50))
        gyr = np.concatenate([b.gyr for _, b in lst.batches])
        assert np.allclose(gyr, [0.01, 0.02, 0.03], atol=1e-7)
        assert {k for k, _ in lst.batches} == {"bodycap/bench/imu/pelvis"}
    finally:
        stop(node)
        os.close(master)
        os.close(slave)
    assert wait_until(lambda: ("bodycap/bench/node/pelvis", "SampleKind.DELETE") in lst.tokens, 5.0)


def _broad_dir() -> Path:
    env = os.environ.get("BODYCAP_BROAD")
    return Path(env) if env else Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "broad"


def test_replay_node_publishes_a_broad_trial_in_order_as_one_segment(listener, tmp_path):
    import h5py

    trials = sorted(_broad_dir().glob("*.hdf5"))
    if not trials:
        pytest.skip(f"BROAD data not found in {_broad_dir()} (set BODYCAP_BROAD)")
    lst = listener("broad")
    node = spawn("node", "replay", str(trials[0]), "--suit", "broad", "--segment", "forearm_r", "--speed", "4",
                 "--zenoh-connect", lst.endpoint, log=tmp_path / "replay.log")
    try:
        assert wait_until(lambda: lst.samples() >= 500, 20.0), (tmp_path / "replay.log").read_text()
    finally:
        stop(node)
    with h5py.File(trials[0], "r") as f:
        rate = float(f.attrs["sampling_rate"])
        gyr = np.asarray(f["imu_gyr"][:500])
        mag = np.asarray(f["imu_mag"][:500])
    batches = [b for _, b in lst.batches]
    got_gyr = np.concatenate([b.gyr for b in batches])[:500]
    got_mag = np.concatenate([b.mag for b in batches])[:500]
    t = np.concatenate([b.t_us for b in batches])[:500]
    assert np.allclose(got_gyr, gyr, rtol=1e-6, atol=1e-6)
    assert np.allclose(got_mag, mag, rtol=1e-6, atol=1e-4)
    assert np.allclose(np.diff(t) * 1e-6, 1.0 / rate, rtol=1e-3), "node timestamps follow the trial's rate"
    seqs = [b.seq for b in batches]
    assert seqs == sorted(seqs) and seqs[0] == 0
