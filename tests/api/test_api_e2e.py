"""End to end against the real runtime: ``bodycap serve`` (admin token set, not demo) and a
``bodycap node sim`` process on loopback zenoh; the REST API, the WebSocket stream, the Python
client (HTTP and zenoh) and the web viewer in headless Chromium.

The reading tests share one server; calibration, which needs the simulated subject standing in
its N-pose, has a server and node of its own, so the tests hold in any order.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tests"))
sys.path.insert(0, str(REPO / "clients" / "python"))

from bodycap_client import Client, zenoh_frames  # noqa: E402
from pipeline_helpers import free_port, spawn, stop, wait_until  # noqa: E402

from server.schemas import SkeletonFrame  # noqa: E402

SUIT = "e2e"
ADMIN = "e2e-admin-token-0123"
WEB = REPO / "clients" / "web"
CHROMIUM = os.environ.get("BODYCAP_CHROMIUM", "/usr/bin/chromium")


def build_viewer() -> str | None:
    """Build clients/web/dist when node and its npm packages are there; the reason when not."""
    node = shutil.which("node")
    if node is None:
        return "node is not installed (apt-get install nodejs npm)"
    if not (WEB / "node_modules" / "three").is_dir():
        return "clients/web/node_modules is missing (run `make web` or `npm install` in clients/web)"
    done = subprocess.run([node, "build.mjs"], cwd=WEB, capture_output=True, text=True, timeout=60)
    if done.returncode != 0:
        return f"viewer build failed: {done.stderr[-500:]}"
    return None


class LiveServer:
    def __init__(self, tmp: Path):
        self.tmp = tmp
        self.viewer_problem = build_viewer()
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.http_port = free_port()
        self.url = f"http://127.0.0.1:{self.http_port}"
        old = os.environ.get("BODYCAP_ADMIN_TOKEN")
        os.environ["BODYCAP_ADMIN_TOKEN"] = ADMIN
        try:
            self.server = spawn("serve", "--zenoh-listen", self.endpoint, "--http", f"127.0.0.1:{self.http_port}",
                                "--no-record", "--suits", SUIT, log=tmp / "server.log")
        finally:
            if old is None:
                os.environ.pop("BODYCAP_ADMIN_TOKEN", None)
            else:
                os.environ["BODYCAP_ADMIN_TOKEN"] = old
        self.node = spawn("node", "sim", "--suit", SUIT, "--n-pose-s", "8", "--zenoh-connect", self.endpoint,
                          log=tmp / "node.log")

    def suit_streaming(self):
        try:
            suits = httpx.get(self.url + "/api/v1/suits", timeout=2).json()
        except (httpx.HTTPError, ValueError):
            return False
        return any(s["suit"] == SUIT and sum(g["status"] != "missing" for g in s["segments"]) == 15
                   and s["frames"] > 10 for s in suits)

    def log(self) -> str:
        return "\n".join(p.name + ":\n" + p.read_text(errors="replace")[-3000:] for p in sorted(self.tmp.glob("*.log")))

    def close(self):
        stop(self.node)
        stop(self.server)


def started(env: LiveServer) -> LiveServer:
    if not wait_until(env.suit_streaming, 60.0, 0.2):
        env.close()
        pytest.fail("the real server never streamed all 15 segments:\n" + env.log())
    return env


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    env = started(LiveServer(tmp_path_factory.mktemp("api-e2e")))
    try:
        yield env
    finally:
        env.close()


@pytest.fixture
def fresh(tmp_path):
    """A server and node of this test's own, the node's subject still in its 8 s N-pose."""
    env = started(LiveServer(tmp_path))
    try:
        yield env
    finally:
        env.close()


def test_calibration_needs_the_admin_token_and_succeeds_in_the_n_pose(fresh):
    live = fresh
    r = httpx.post(live.url + f"/api/v1/suits/{SUIT}/calibrate", json={"pose": "n-pose"}, timeout=10)
    assert r.status_code == 401
    r = httpx.post(live.url + f"/api/v1/suits/{SUIT}/calibrate", json={"pose": "n-pose"},
                   headers={"Authorization": "Bearer wrong"}, timeout=10)
    assert r.status_code == 403
    deadline = time.monotonic() + 30.0
    while True:  # the runtime wants 2 s of data per segment; the subject stands still for 8 s of its data
        r = httpx.post(live.url + f"/api/v1/suits/{SUIT}/calibrate", json={"pose": "n-pose"},
                       headers={"Authorization": f"Bearer {ADMIN}"}, timeout=30)
        if r.status_code != 409 or "less than" not in r.text or time.monotonic() > deadline:
            break
        time.sleep(0.2)  # polling interval of the retry
    assert r.status_code == 200, r.text
    assert len(r.json()["segments"]) == 15
    status = httpx.get(live.url + f"/api/v1/suits/{SUIT}").json()
    assert status["calibration"] == "n-pose"


def test_rest_reads_answer_the_frame_and_status_models(live):
    frame = httpx.get(live.url + f"/api/v1/suits/{SUIT}/pose").json()
    SkeletonFrame.model_validate(frame)
    assert len(frame["segments"]) == 15
    detail = httpx.get(live.url + f"/api/v1/suits/{SUIT}/segments/thigh_l").json()
    # the measured arrival rate of a streaming segment (its value is the node's pacing, checked
    # in tests/test_pipeline_live.py; a node just started on a loaded machine may lag)
    assert detail["name"] == "thigh_l" and detail["stats"]["sample_rate_hz"] > 0 and detail["stats"]["samples"] > 0
    assert httpx.get(live.url + "/api/v1/suits/nosuch").status_code == 404
    metrics = httpx.get(live.url + "/metrics").text
    samples = [line for line in metrics.splitlines() if line.startswith("bodycap_samples_in_total ")]
    assert samples and float(samples[0].split()[1]) > 0


def _stream_drops(url: str) -> int:
    """Frames the server's stream hub skipped for slow clients, all reasons (``/metrics``)."""
    text = httpx.get(url + "/metrics", headers={"Authorization": f"Bearer {ADMIN}"}, timeout=10).text
    return int(sum(float(line.rsplit(" ", 1)[1]) for line in text.splitlines()
                   if line.startswith("bodycap_stream_frames_dropped_total{")))


def test_websocket_stream_delivers_every_frame_of_the_real_runtime(live):
    """Every frame of the runtime reaches the client in order, or — when this loaded machine
    stalls the client past its credit window (64 frames, 640 ms) — is counted by the server as
    skipped for a slow client: nothing is lost silently."""
    before = _stream_drops(live.url)
    with Client(live.url) as client:
        frames = list(client.frames(SUIT, limit=150, window=64))
    seqs = [f.seq for f in frames]
    assert len(frames) == 150 and seqs == sorted(set(seqs)), "in order, none twice"
    skipped = seqs[-1] - seqs[0] + 1 - len(seqs)
    counted = _stream_drops(live.url) - before
    assert skipped <= counted, f"{skipped} frames missing but only {counted} counted as skipped"
    times = [f.time for f in frames]
    assert times == sorted(times)


def test_python_client_zenoh_option_receives_the_same_frames(live):
    frames = list(zenoh_frames(SUIT, connect=live.endpoint, limit=20, timeout_s=10))
    assert len(frames) == 20 and frames[0].orientations.shape == (15, 4)
    assert frames[-1].seq > frames[0].seq


def test_web_viewer_draws_the_moving_skeleton_and_calibrates(live, tmp_path):
    if live.viewer_problem:
        pytest.skip(f"web viewer test skipped: {live.viewer_problem}")
    if not Path(CHROMIUM).exists():
        pytest.skip(f"web viewer test skipped: no Chromium at {CHROMIUM} (apt-get install -y chromium)")
    if not (WEB / "node_modules" / "playwright-core").is_dir():
        pytest.skip("web viewer test skipped: playwright-core missing (npm install in clients/web)")
    shot = tmp_path / "viewer.png"
    url = f"{live.url}/?token={ADMIN}"
    done = subprocess.run(["node", "tests/viewer_check.mjs", url, SUIT, str(shot)], cwd=WEB,
                          capture_output=True, text=True, timeout=120)
    assert done.stdout.strip(), done.stderr[-2000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    keep = os.environ.get("BODYCAP_KEEP_SCREENSHOT")
    if keep and shot.exists():
        shutil.copy(shot, keep)
    assert result["pageStatus"] == 200, result
    assert result["canvas"]["nonBlankFirst"] > 1000, result
    assert result["canvas"]["changedSamples"] > 0, "the skeleton did not move on the canvas: " + str(result)
    assert result["calibrationStatus"] in (200, 409), result
    assert not result["errors"], result
    assert result["ok"], result


def test_bodycap_serve_without_tokens_reads_but_refuses_changes(tmp_path):
    saved = {k: os.environ.pop(k) for k in ("BODYCAP_ADMIN_TOKEN", "BODYCAP_READ_TOKEN") if k in os.environ}
    try:
        port = free_port()
        server = spawn("serve", "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}", "--http", f"127.0.0.1:{port}",
                       "--no-record", log=tmp_path / "serve.log")
    finally:
        os.environ.update(saved)
    url = f"http://127.0.0.1:{port}"
    try:
        def up():
            try:
                return httpx.get(url + "/api/v1/health", timeout=1).status_code == 200
            except httpx.HTTPError:
                return False

        assert wait_until(up, 30.0, 0.2), (tmp_path / "serve.log").read_text(errors="replace")
        assert httpx.get(url + "/api/v1/suits").status_code == 200
        r = httpx.post(url + "/api/v1/suits/any/calibrate", json={"pose": "n-pose"})
        assert r.status_code == 401 and "no admin token is configured" in r.json()["message"]
        r = httpx.put(url + "/api/v1/suits/any/body", json={"preset": "arm", "height_m": 1.7},
                      headers={"Authorization": "Bearer guess"})
        assert r.status_code == 401
    finally:
        stop(server)
