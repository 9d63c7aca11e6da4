"""``bodycap node serial --segments a,b,c``: one serial line (a pseudo-terminal) carrying several
segments in the multi-segment line protocol (version 2, docs/nodes.md), received by a zenoh
session listening on a free loopback port: one key and liveliness token per segment, every
sample on its segment's key, lines naming other segments skipped.
"""

from __future__ import annotations

import os
import pty
import threading

import numpy as np
import zenoh

from pipeline_helpers import free_port, spawn, stop, wait_until
from server.protocol import wire
from server.protocol.zenoh_config import build_config

SEGMENTS = ["pelvis", "thigh_l", "thigh_r"]


def test_one_serial_line_carries_several_segments(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = zenoh.open(build_config("server", listen=[endpoint]))
    lock = threading.Lock()
    batches: list[tuple[str, wire.Batch]] = []
    tokens: set[tuple[str, str]] = set()

    def on_sample(s):
        with lock:
            batches.append((str(s.key_expr).rsplit("/", 1)[1], wire.decode_batch(s.payload.to_bytes())))

    def on_token(s):
        with lock:
            tokens.add((str(s.key_expr), str(s.kind)))

    subs = [session.declare_subscriber("bodycap/lab/imu/*", on_sample),
            session.liveliness().declare_subscriber("bodycap/lab/node/*", on_token, history=True)]
    master, slave = pty.openpty()
    log = tmp_path / "serial.log"
    node = spawn("node", "serial", "--port", os.ttyname(slave), "--suit", "lab", "--segments", ",".join(SEGMENTS),
                 "--batch", "5", "--zenoh-connect", endpoint, log=log)
    try:
        want = {(f"bodycap/lab/node/{s}", "SampleKind.PUT") for s in SEGMENTS}
        assert wait_until(lambda: want <= tokens, 15.0), log.read_text()
        lines = ["#bodycap-serial 2", "segment,t_us,gx,gy,gz,ax,ay,az,mx,my,mz"]
        for i in range(20):
            for k, seg in enumerate(SEGMENTS):
                mag = "20,0,-40" if k != 2 else ",,"
                lines.append(f"{seg},{1000 + 10_000 * i},{0.01 * (k + 1)},0.02,0.03,0.1,0.2,9.8,{mag}")
        lines.insert(5, "hand_r,5000,0,0,0,0,0,9.8,,,")  # not on this line's list: skipped
        os.write(master, ("\n".join(lines) + "\n").encode())

        def count(seg):
            with lock:
                return sum(len(b) for s, b in batches if s == seg)
        assert wait_until(lambda: all(count(s) >= 20 for s in SEGMENTS), 10.0), [count(s) for s in SEGMENTS]
    finally:
        stop(node)
        os.close(master)
        os.close(slave)
    with lock:
        got = list(batches)
    for k, seg in enumerate(SEGMENTS):
        mine = [b for s, b in got if s == seg]
        t = np.concatenate([b.t_us for b in mine])
        assert np.array_equal(t, 1000 + 10_000 * np.arange(20))
        assert np.allclose(np.concatenate([b.gyr for b in mine])[:, 0], 0.01 * (k + 1), atol=1e-7)
        seqs = [b.seq for b in mine]
        assert seqs == sorted(seqs) and seqs[0] == 0
        if k == 2:
            assert all(b.mag is None or np.isnan(b.mag).all() for b in mine)
    assert not any(s == "hand_r" for s, _ in got)
    gone = {(f"bodycap/lab/node/{s}", "SampleKind.DELETE") for s in SEGMENTS}
    assert wait_until(lambda: gone <= tokens, 5.0), tokens
    for s in subs:
        s.undeclare()
    session.close()


def test_duplicate_segments_are_refused(tmp_path):
    master, slave = pty.openpty()
    try:
        node = spawn("node", "serial", "--port", os.ttyname(slave), "--segments", "pelvis,pelvis",
                     "--zenoh-connect", f"tcp/127.0.0.1:{free_port()}", log=tmp_path / "dup.log")
        assert node.wait(30) == 2
        assert "duplicate segments" in (tmp_path / "dup.log").read_text()
    finally:
        os.close(master)
        os.close(slave)
