"""Live root translation through real processes: ``bodycap serve`` (auto-calibrating in the
N-pose, recording) and two ``bodycap node sim`` suits on loopback zenoh — a full body walking
and an upper body (no feet).  The walker's pose frames carry a pelvis that travels metres once
calibrated, with the frame's ``translation`` saying so, and so do its recorded frames; the upper
body's pelvis stays at the fixed root and its frames say why.  The web viewer (headless
Chromium, ``clients/web/tests/translation_check.mjs``) draws the walker moving across the
ground, or over the origin with "keep centred".
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import httpx
import numpy as np
import pytest

import skeleton
from pipeline_helpers import REPO, FrameCollector, client_session, free_port, spawn, stop, wait_until
from server.schemas import SkeletonFrame
from server.session.load import load_frame_series

WALKER, UPPER = "lt-walk", "lt-upper"
CHROMIUM = os.environ.get("BODYCAP_CHROMIUM", "/usr/bin/chromium")
TRAVEL_M = 3.0  # the simulated walk goes at 0.87 m/s (1.75 m subject): ≈ 3.5 s of walking


def _pelvis(doc) -> np.ndarray:
    return np.array(doc["segments"]["pelvis"]["position"], dtype=float)


class Live:
    def __init__(self, tmp):
        self.tmp = tmp
        self.sessions = tmp / "sessions"
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.server = spawn("serve", "--zenoh-listen", self.endpoint, "--http", "off", "--sessions", str(self.sessions),
                            "--suit-preset", f"{UPPER}=upper_body", "--auto-calibrate", "n-pose",
                            log=tmp / "server.log")
        self.session = client_session(self.endpoint)
        self.walk = FrameCollector(self.session, WALKER)
        self.upper = FrameCollector(self.session, UPPER)
        self.nodes = [
            spawn("node", "sim", "--suit", WALKER, "--n-pose-s", "6", "--zenoh-connect", self.endpoint,
                  log=tmp / "node-walk.log"),
            spawn("node", "sim", "--suit", UPPER, "--preset", "upper_body", "--n-pose-s", "6",
                  "--zenoh-connect", self.endpoint, log=tmp / "node-upper.log"),
        ]

    def log(self) -> str:
        return "\n".join(p.name + ":\n" + p.read_text(errors="replace")[-3000:] for p in sorted(self.tmp.glob("*.log")))

    def close(self) -> None:
        for proc in self.nodes:
            stop(proc)
        self.walk.close()
        self.upper.close()
        self.session.close()
        stop(self.server)


@pytest.fixture(scope="module")
def walked(tmp_path_factory):
    """The server and nodes after the walker's pelvis travelled TRAVEL_M in its live frames (then
    the processes are stopped, so the recording is complete)."""
    env = Live(tmp_path_factory.mktemp("live-translation"))
    try:
        first = env.walk.wait_for(lambda d: d.get("translation", "").startswith("from foot contacts"), 60.0)
        assert first is not None, "the walker's frames never got a translated root:\n" + env.log()
        start = _pelvis(first[1])
        far = env.walk.wait_for(lambda d: np.linalg.norm(_pelvis(d)[:2] - start[:2]) >= TRAVEL_M, 40.0)
        assert far is not None, "the walker's pelvis did not travel in the live frames:\n" + env.log()
        env.first_translated = first
    finally:
        env.close()
    return env


def test_live_frames_of_a_walk_carry_the_root_from_foot_contacts(walked):
    frames = [d for _, d in walked.walk.since(0.0)]
    for doc in frames[:: max(1, len(frames) // 50)]:
        SkeletonFrame.model_validate(doc)  # the schema holds
    translated = [d for d in frames if d["translation"].startswith("from foot contacts")]
    before = [d for d in frames if d["seq"] < walked.first_translated[1]["seq"]]
    assert before and {d["translation"] for d in before} == {"fixed until the legs are calibrated (foot contacts "
                                                             "need calibrated leg orientations)"}
    model = skeleton.load_preset("full_body", 1.75)
    assert all(np.allclose(_pelvis(d), [0.0, 0.0, model.root_height]) for d in before)
    path = np.array([_pelvis(d) for d in translated])
    travel = np.linalg.norm(path[-1, :2] - path[0, :2])
    steps = np.linalg.norm(np.diff(path[:, :2], axis=0), axis=1)
    gaps = np.diff([d["time"] for d in translated])
    k = int(np.argmax(steps))
    print(f"\nlive walk: {len(translated)} translated frames, travel {travel:.2f} m, pelvis height "
          f"{path[:, 2].min():.3f}–{path[:, 2].max():.3f} m, largest step between frames {steps[k] * 100:.1f} cm "
          f"(frame {k} of the walk, {gaps[k] * 1000:.0f} ms after the one before; median step "
          f"{np.median(steps) * 100:.2f} cm)")
    assert travel >= TRAVEL_M
    assert np.ptp(path[:, 2]) < 0.15  # walking height, no vertical drift
    # every segment moves with the root: the feet stay below the pelvis, a leg's length away
    last = translated[-1]
    for foot in ("foot_l", "foot_r"):
        gap = _pelvis(last) - np.array(last["segments"][foot]["position"])
        assert 0.5 < gap[2] < 1.0 and np.linalg.norm(gap[:2]) < 0.6, (foot, gap)


def test_a_body_without_feet_keeps_the_fixed_root_and_says_why(walked):
    frames = [d for _, d in walked.upper.since(0.0)]
    assert len(frames) > 100, walked.log()
    model = skeleton.load_preset("upper_body", 1.75)
    assert {d["translation"] for d in frames} == {"fixed: the body model has no foot_l or foot_r"}
    assert all(np.allclose(_pelvis(d), [0.0, 0.0, model.root_height]) for d in frames)
    assert any(set(s["status"] for s in d["segments"].values()) == {"ok"} for d in frames)  # calibrated too


def test_the_recorded_frames_carry_the_same_root_translation(walked):
    files = sorted(walked.sessions.glob(f"{WALKER}_*.mcap"))
    assert files, walked.log()
    series = load_frame_series(files[0])
    i = series.names.index("pelvis")
    p = series.p[:, i]
    ok = np.isfinite(p).all(axis=1)
    travel = np.linalg.norm(p[ok][-1, :2] - p[ok][0, :2])
    print(f"\nrecorded walk: {len(series)} frames, pelvis travel {travel:.2f} m")
    assert travel >= TRAVEL_M - 0.5  # the recording ends when the node stops, a little before the live frames
    assert np.ptp(p[ok][:, 2]) < 0.15
    upper = sorted(walked.sessions.glob(f"{UPPER}_*.mcap"))
    assert upper
    s2 = load_frame_series(upper[0])
    q = s2.p[:, s2.names.index("pelvis")]
    assert np.allclose(q[np.isfinite(q).all(axis=1)], q[0])


def _viewer_problem() -> str | None:
    """Build clients/web/dist when node, its npm packages and Chromium are there; why not otherwise."""
    web = REPO / "clients" / "web"
    if shutil.which("node") is None:
        return "node is not installed (apt-get install nodejs npm)"
    for package in ("three", "playwright-core"):
        if not (web / "node_modules" / package).is_dir():
            return f"clients/web/node_modules/{package} is missing (npm install in clients/web)"
    if not Path(CHROMIUM).exists():
        return f"no Chromium at {CHROMIUM} (apt-get install -y chromium)"
    done = subprocess.run(["node", "build.mjs"], cwd=web, capture_output=True, text=True, timeout=60)
    return f"viewer build failed: {done.stderr[-500:]}" if done.returncode else None


def test_the_web_viewer_walks_the_body_across_the_grid_and_keeps_it_centred_on_request(tmp_path):
    problem = _viewer_problem()
    if problem:
        pytest.skip(f"web viewer check skipped: {problem}")
    endpoint, port = f"tcp/127.0.0.1:{free_port()}", free_port()
    server = spawn("serve", "--zenoh-listen", endpoint, "--http", f"127.0.0.1:{port}", "--no-record",
                   "--auto-calibrate", "n-pose", log=tmp_path / "server.log")
    node = spawn("node", "sim", "--suit", WALKER, "--n-pose-s", "6", "--zenoh-connect", endpoint,
                 log=tmp_path / "node.log")
    try:
        def streaming():
            try:
                return any(s["suit"] == WALKER for s in httpx.get(f"http://127.0.0.1:{port}/api/v1/suits", timeout=2).json())
            except (httpx.HTTPError, ValueError):
                return False

        assert wait_until(streaming, 60.0, 0.2), (tmp_path / "server.log").read_text()
        shot = tmp_path / "translation.png"
        done = subprocess.run(["node", "tests/translation_check.mjs", f"http://127.0.0.1:{port}/", WALKER, str(shot)],
                              cwd=REPO / "clients" / "web", capture_output=True, text=True, timeout=150)
        assert done.stdout.strip(), done.stderr[-2000:]
        result = json.loads(done.stdout.strip().splitlines()[-1])
        print(f"\nviewer: {result}")
        assert result["followTravelM"] >= 1.0 and result["followDrawnOffsetM"] < 1e-6, result
        assert result["centredTravelM"] >= 0.5 and result["centredDrawnFromOriginM"] < 1e-6, result
        assert not result["errors"] and result["ok"], result
    finally:
        stop(node)
        stop(server)
