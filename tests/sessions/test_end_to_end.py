"""End to end through real processes: ``bodycap serve`` records what ``bodycap node sim`` publishes;
``bodycap replay`` of that file through a fresh server yields the same fused orientations."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader

from server.protocol import keys
from server.session import layout, load
from server.session import reader as session_reader
from server.session import store as sessions
from server.protocol import zenoh_config

from tests.pipeline_helpers import query_status
from tests.sessions.helpers import wait_for
from tests.sessions.test_replay import free_port

REPO = Path(__file__).resolve().parents[2]
# the real CLI; while some other command module of server/cli.py is not there yet, the same
# command modules are registered by hand so these tests do not depend on unrelated commands
CLI = """
import argparse, importlib, sys
from server import cli
try:
    parser = cli.build_parser()
except ModuleNotFoundError:
    parser = argparse.ArgumentParser(prog="bodycap")
    sub = parser.add_subparsers()
    for name in ("serve", "node", "replay"):
        importlib.import_module("server.commands." + name).register(sub)
args = parser.parse_args()
sys.exit(int(args.func(args) or 0))
"""
SUIT = "e2e"


def bodycap(*args: str, **kw) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.Popen([sys.executable, "-c", CLI, *args], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def serve(port: int, sessions_dir: Path) -> subprocess.Popen:
    return bodycap("serve", "--zenoh-listen", f"tcp/127.0.0.1:{port}", "--http", "off",
                   "--sessions", str(sessions_dir), "--auto-calibrate", "n-pose")


def stop(proc: subprocess.Popen, timeout: float = 30.0) -> str:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        _, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
        pytest.fail(f"process did not stop on SIGINT: {err[-2000:]}")
    return err


def probe(port: int) -> zenoh.Session:
    """A client session of the test connected to the server on ``port``."""
    return zenoh.open(zenoh_config.build_config("client", connect=[f"tcp/127.0.0.1:{port}"]))


def wait_listening(port: int, proc: subprocess.Popen, suit: str = SUIT, timeout: float = 30.0) -> None:
    """Until the server on ``port`` listens and subscribes to ``suit``'s raw samples."""
    import socket

    def listening():
        if proc.poll() is not None:
            pytest.fail(f"server exited: {proc.stderr.read()[-2000:]}")
        with socket.socket() as s:
            return s.connect_ex(("127.0.0.1", port)) == 0

    assert wait_for(listening, timeout), "server did not listen in time"
    with probe(port) as z:
        pub = z.declare_publisher(keys.imu(suit, "pelvis"))
        assert wait_for(lambda: pub.matching_status.matching, timeout), "the server never subscribed"
        pub.undeclare()


def wait_fused(port: int, suit: str, samples: dict[str, int], timeout: float = 30.0) -> None:
    """Until the server on ``port`` reports ``samples[segment]`` samples of every segment."""
    with probe(port) as z:
        def counts():
            replies = query_status(z, f"bodycap/{suit}/status")
            got = {g["name"]: g["samples"] for _, doc in replies if isinstance(doc, dict) for g in doc["segments"]}
            return got if all(got.get(seg, 0) >= n for seg, n in samples.items()) else None

        assert wait_for(counts, timeout, 0.2), f"the server has not fused everything: {samples}"


def orientations(path: Path) -> dict[str, np.ndarray]:
    out: dict[str, list] = {}
    with open(path, "rb") as f:
        for _, ch, m in make_reader(f).iter_messages(log_time_order=False):
            if ch.topic.startswith("/orientation/"):
                o = json.loads(m.data)["pose"]["orientation"]
                out.setdefault(ch.topic[13:], []).append([o["w"], o["x"], o["y"], o["z"]])
    return {k: np.array(v) for k, v in out.items()}


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A 6 s simulated 15-segment suit recorded by a real server; (file, payloads seen by a subscriber)."""
    tmp = tmp_path_factory.mktemp("e2e")
    port = free_port()
    server = serve(port, tmp / "a")
    try:
        wait_listening(port, server)
        seen: dict[str, list[bytes]] = {}
        lock = threading.Lock()

        def on_sample(sample):
            seg = keys.parse(str(sample.key_expr))[2]
            with lock:
                seen.setdefault(seg, []).append(bytes(sample.payload.to_bytes()))

        # the test listens on its own port and the node connects to both (peers publish directly)
        own = free_port()
        conf = zenoh_config.build_config("server", listen=[f"tcp/127.0.0.1:{own}"])
        with zenoh.open(conf) as z:
            sub = z.declare_subscriber(keys.imu_pattern(SUIT), on_sample)
            node = bodycap("node", "sim", "--suit", SUIT, "--duration", "6", "--batch", "5",
                           "--zenoh-connect", f"tcp/127.0.0.1:{port}", "--zenoh-connect", f"tcp/127.0.0.1:{own}")
            _, node_err = node.communicate(timeout=60)
            assert node.returncode == 0, node_err
            per_segment = int(node_err.split(":")[1].split()[0])  # "bodycap node sim: N samples per segment published"
            assert wait_for(lambda: len(seen) == 15 and all(len(v) * 5 >= per_segment for v in seen.values())), \
                {k: len(v) for k, v in seen.items()}
            sub.undeclare()
        wait_fused(port, SUIT, {seg: per_segment for seg in seen})
    finally:
        server_err = stop(server)
    assert server.returncode == 0, server_err[-3000:]
    files = list((tmp / "a").glob(f"{SUIT}_*.mcap"))
    assert len(files) == 1, (files, server_err[-2000:])
    return files[0], seen, node_err, tmp


def test_every_published_raw_sample_is_in_the_session_file(recorded):
    path, seen, node_err, _ = recorded
    assert session_reader.is_complete(path), "the server closes its sessions on exit"
    per_segment = int(node_err.split(":")[1].split()[0])  # "bodycap node sim: N samples per segment published"
    assert per_segment >= 500
    got: dict[str, list[bytes]] = {}
    for topic, msg in session_reader.iter_messages(path, prefixes=("/raw/",)):
        got.setdefault(topic[5:], []).append(msg.data)
    assert len(got) == 15 and set(got) == set(seen)
    for seg in got:
        assert got[seg] == seen[seg], f"{seg}: recorded payloads differ from the published ones"
    data = load.load_session(path, frames=False, orientations=False)
    for seg, s in data.segments.items():
        assert list(s.seq) == list(range(per_segment)), f"{seg}: sequence numbers"


def test_the_real_runtime_writes_foxglove_channels_and_events(recorded):
    path, *_ = recorded
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        schema_of = {ch.topic: summary.schemas[ch.schema_id].name for ch in summary.channels.values() if ch.schema_id}
        events = [json.loads(m.data)["kind"] for _, _, m in reader.iter_messages(topics=["/events"])]
        tf = next(json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/skeleton"]))
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert schema_of["/skeleton"] == "foxglove.FrameTransforms"
    assert schema_of["/orientation/pelvis"] == "foxglove.PoseInFrame"
    assert "/imu/pelvis" not in schema_of  # the samples are in /raw only (docs/sessions.md)
    assert {"node_join", "calibration"} <= set(events)
    by_child = {t["child_frame_id"]: t for t in tf["transforms"]}
    assert by_child["pelvis"]["parent_frame_id"] == "world"
    assert by_child["shank_l"]["parent_frame_id"] == "thigh_l"
    assert tf["transforms"][0]["timestamp"]["sec"] > 0
    assert meta["bodycap.config"]["body_model"] == "full_body"
    assert "calibration" in meta["bodycap.config"]


def test_replay_through_a_fresh_server_yields_the_same_fused_orientations(recorded):
    path, seen, node_err, tmp = recorded
    per_segment = int(node_err.split(":")[1].split()[0])  # "bodycap node sim: N samples per segment published"
    port = free_port()
    server = serve(port, tmp / "b")
    try:
        wait_listening(port, server)
        player = bodycap("replay", str(path), "--speed", "2", "--zenoh-connect", f"tcp/127.0.0.1:{port}")
        _, err = player.communicate(timeout=60)
        assert player.returncode == 0, err
        wait_fused(port, SUIT, {seg: per_segment for seg in seen})
    finally:
        server_err = stop(server)
    files = list((tmp / "b").glob(f"{SUIT}_*.mcap"))
    assert len(files) == 1, server_err[-2000:]
    live, again = orientations(path), orientations(files[0])
    assert set(live) == set(again) and len(live) == 15
    for seg in live:
        assert live[seg].shape == again[seg].shape, seg
        assert np.max(np.abs(live[seg] - again[seg])) <= 1e-6, seg


def test_reprocessing_with_the_live_settings_gives_the_live_orientations(recorded):
    from server.offline import reprocess

    path, *_ = recorded
    live = orientations(path)
    est = reprocess.estimate(load.load_session(path, frames=False, orientations=False))
    for seg, q_live in live.items():
        # the live server records the last sample of a 5-sample batch once ORIENTATION_EVERY_SAMPLES came
        step = -(-layout.ORIENTATION_EVERY_SAMPLES // 5) * 5
        q = est.q[seg][4::step][: len(q_live)]
        assert q.shape == q_live.shape
        assert np.max(np.abs(q - q_live)) < 1e-6, seg


def test_sigkilled_server_loses_at_most_about_the_flush_interval_and_the_file_recovers(tmp_path):
    port, own = free_port(), free_port()
    server = serve(port, tmp_path / "k")
    seen: dict[str, list[tuple[float, bytes]]] = {}
    lock = threading.Lock()

    def on_sample(sample):
        with lock:
            seen.setdefault(keys.parse(str(sample.key_expr))[2], []).append(
                (time.monotonic(), bytes(sample.payload.to_bytes())))

    try:
        wait_listening(port, server, "kill")
        conf = zenoh_config.build_config("server", listen=[f"tcp/127.0.0.1:{own}"])
        with zenoh.open(conf) as z:
            z.declare_subscriber(keys.imu_pattern("kill"), on_sample)
            node = bodycap("node", "sim", "--suit", "kill", "--segments", "pelvis,thigh_l,shank_l",
                           "--duration", "30", "--batch", "5", "--zenoh-connect", f"tcp/127.0.0.1:{port}",
                           "--zenoh-connect", f"tcp/127.0.0.1:{own}")

            def streamed(seconds):  # batches of 5 samples at 100 Hz: 20 per second
                with lock:
                    return len(seen) == 3 and all(len(v) >= 20 * seconds for v in seen.values())

            assert wait_for(lambda: streamed(4.5), 60.0), "the node did not stream 4.5 s of data"
            server.send_signal(signal.SIGKILL)
            killed_at = time.monotonic()
            server.wait(10)
            node.kill()
            node.wait(10)
    finally:
        if server.poll() is None:
            server.kill()
        server.communicate()
    (path,) = list((tmp_path / "k").glob("kill_*.mcap"))
    assert not session_reader.is_complete(path)
    got: dict[str, list[bytes]] = {}
    for topic, msg in session_reader.iter_messages(path, prefixes=("/raw/",)):
        got.setdefault(topic[5:], []).append(msg.data)
    assert set(got) == {"pelvis", "thigh_l", "shank_l"}
    for seg, recorded in got.items():
        before_kill = [p for t, p in seen[seg] if t < killed_at]
        assert recorded == before_kill[: len(recorded)], f"{seg}: the file is not a prefix of what was sent"
        lost_s = (len(before_kill) - len(recorded)) * 5 / 100.0
        assert lost_s <= 0.8, f"{seg}: {lost_s:.2f} s lost"  # flush every 0.2 s + latency, on a busy machine
    report = sessions.recover(path)
    assert report.messages > 0 and sessions.read_session_info(Path(report.output)).state == "finished"


def test_analysis_of_a_live_recording_uses_its_frames(recorded):
    from server.offline import analyze

    path, *_ = recorded
    result = analyze.summary(path)
    frames = result["frames"]
    assert frames["recorded_frames"] > 0
    # frames on the grid are used as recorded; irregular ones are rebuilt from the raw samples
    assert result["source"] == ("reprocessed" if frames["resampled"] else "recorded frames")
    assert frames["grid_frames"] > 0.9 * frames["recorded_frames"]
    assert len(result["segments"]) == 15 and all(s["dropped"] == 0 for s in result["segments"])
    assert all(s["frames_ok_pct"] > 10 for s in result["segments"])  # auto-calibrated during the N-pose
    knee = next(j for j in result["joints"] if j["joint"] == "knee_l" and j["angle"] == "flexion")
    assert knee["range_of_motion_deg"] > 10
