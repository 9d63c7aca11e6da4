"""Markers: ``POST /api/v1/suits/{suit}/events`` and the zenoh sync input, into a real recording.

A real ``Runtime`` on a loopback zenoh session records into a real ``Recorder``; the API is the
real app behind uvicorn; a second zenoh session plays the trigger device.  The suit streams
samples whose node clock is a known offset from the server clock (arrival times given to the
ingest), so a sync message stamped on that clock must land at a known server time.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
import zenoh

from api import HttpServer, create_app
from server.live.config import RuntimeConfig
from server.live.runtime import Runtime
from server.protocol import keys, wire, zenoh_config
from server.session import reader
from server.session.recorder import Recorder
from tests.pipeline_helpers import free_port, wait_until

SUIT = "ev1"
SEGMENT = "upper_arm_r"
CLOCK_ID = 7
ADMIN = {"Authorization": "Bearer events-admin-token"}
NODE0_US = 5_000_000  # node clock at the first sample


class Setup:
    """Runtime + recorder + API + a trigger session; the suit streams 3 s of samples."""

    def __init__(self, directory: Path):
        port = free_port()
        self.directory = directory
        self.zenoh = zenoh.open(zenoh_config.build_config("server", listen=[f"tcp/127.0.0.1:{port}"]))
        self.recorder = Recorder(directory, idle_timeout_s=600, min_stream_s=0, flush_interval_s=0.1)
        self.runtime = Runtime(self.zenoh, RuntimeConfig(preset="arm"), recorder=self.recorder).start()
        self.http = HttpServer(create_app(self.runtime, admin_token=ADMIN["Authorization"].split()[1]),
                               "127.0.0.1", 0).start()
        self.client = httpx.Client(base_url=f"{self.http.url}/api/v1", timeout=30)
        self.trigger = zenoh.open(zenoh_config.build_config("node", connect=[f"tcp/127.0.0.1:{port}"]))
        # node clock = server clock - offset, arrivals without delay: the aligner's mapping is exact
        self.t0 = time.time() - 3.0
        n = 300
        self.t_us = NODE0_US + np.arange(n, dtype=np.int64) * 10_000
        for k in range(n):
            payload = wire.encode_batch(CLOCK_ID, k, self.t_us[k:k + 1], np.zeros((1, 3)),
                                        np.array([[0.0, 0.0, 9.81]]), None)
            assert self.runtime.ingest.handle_payload(keys.imu(SUIT, SEGMENT), payload, self.server_time(self.t_us[k]))
        assert wait_until(lambda: self._fused() >= n, 20.0), "the runtime did not fuse the samples"
        self.session = self.recorder.start_session(SUIT).id  # a new file: what follows goes there

    def server_time(self, t_us) -> float:
        return self.t0 + (int(t_us) - NODE0_US) * 1e-6

    def _fused(self) -> int:
        try:
            return sum(s.samples for s in self.runtime.suit(SUIT).segments if s.name == SEGMENT)
        except KeyError:
            return 0

    def publish_sync(self, payload: bytes, suit: str = SUIT) -> None:
        """Publish on the suit's sync key once the runtime's subscriber is routed to it."""
        pub = self.trigger.declare_publisher(keys.sync(suit))
        try:
            assert wait_until(lambda: pub.matching_status.matching, 20.0), "the sync subscriber is not routed"
            pub.put(payload)
        finally:
            pub.undeclare()

    def markers(self) -> list[dict]:
        """Close everything and return the recorded marker events (with their log time, s)."""
        path = self.recorder.session_path(self.session)
        self.close()
        out = []
        for _, message in reader.iter_messages(path, {"/events"}):
            event = json.loads(message.data)
            if event["kind"] == "marker":
                out.append({**event["data"], "log_time": message.log_time / 1e9})
        return out

    def close(self) -> None:
        if self.client is None:
            return
        self.client.close()
        self.client = None
        self.http.stop()
        self.runtime.close()
        self.recorder.close()
        self.trigger.close()
        self.zenoh.close()


@pytest.fixture
def setup(tmp_path):
    s = Setup(tmp_path)
    yield s
    s.close()


def test_posted_markers_are_recorded_in_the_session_at_their_time(setup):
    given = time.time() - 1.25
    answer = setup.client.post(f"/suits/{SUIT}/events", json={"label": "jump 1", "time": given}, headers=ADMIN)
    assert answer.status_code == 201, answer.text
    assert answer.json() == {"suit": SUIT, "kind": "marker", "time": given,
                             "data": {"label": "jump 1", "source": "api"}}
    before = time.time()
    now = setup.client.post(f"/suits/{SUIT}/events", json={"label": "clap ✋"}, headers=ADMIN)
    after = time.time()
    assert now.status_code == 201 and before <= now.json()["time"] <= after
    markers = setup.markers()
    assert [(m["label"], m["source"]) for m in markers] == [("jump 1", "api"), ("clap ✋", "api")]
    assert markers[0]["log_time"] == pytest.approx(given, abs=1e-6)
    assert markers[1]["log_time"] == pytest.approx(now.json()["time"], abs=1e-6)


@pytest.mark.parametrize("body, headers, status, error", [
    ({"label": "x"}, {}, 401, "unauthorized"),
    ({"label": "x"}, {"Authorization": "Bearer wrong"}, 403, "forbidden"),
    ({"label": "x" * 65}, ADMIN, 422, "invalid_request"),
    ({"label": ""}, ADMIN, 422, "invalid_request"),
    ({}, ADMIN, 422, "invalid_request"),
    ({"label": "a\u0007b"}, ADMIN, 422, "invalid_request"),
    ({"label": "old", "time": 1.0}, ADMIN, 422, "invalid_event"),
    ({"label": "future", "time": "later"}, ADMIN, 422, "invalid_request"),
], ids=["no-token", "wrong-token", "long-label", "empty-label", "no-label", "control-char", "far-time", "bad-time"])
def test_bad_marker_requests_are_refused_and_nothing_is_recorded(setup, body, headers, status, error):
    answer = setup.client.post(f"/suits/{SUIT}/events", json=body, headers=headers)
    assert (answer.status_code, answer.json()["error"]) == (status, error), answer.text
    assert setup.markers() == []


def test_an_unknown_suit_is_404_and_a_bad_suit_name_422(setup):
    assert setup.client.post("/suits/nosuch/events", json={"label": "x"}, headers=ADMIN).status_code == 404
    assert setup.client.post("/suits/No_Such/events", json={"label": "x"}, headers=ADMIN).status_code == 422


def test_a_flood_of_markers_is_refused_with_429_and_only_the_accepted_are_recorded(setup):
    accepted, refused = 0, None
    for _ in range(2000):  # far more than a second's allowance, however slow the machine
        answer = setup.client.post(f"/suits/{SUIT}/events", json={"label": "flood"}, headers=ADMIN)
        if answer.status_code == 429:
            refused = answer
            break
        assert answer.status_code == 201, answer.text
        accepted += 1
    assert refused is not None, "no 429 after 2000 markers"
    assert refused.json()["error"] == "too_many_markers" and int(refused.headers["Retry-After"]) >= 1
    assert setup.runtime.metrics()["markers_refused_total"] >= 1
    assert len(setup.markers()) == accepted


def test_sync_messages_are_recorded_on_the_samples_clock_or_at_their_receive_time(setup):
    metrics = setup.runtime.sync.metrics
    t_node = int(setup.t_us[150]) + 3_456  # a trigger between two samples of the node
    setup.publish_sync(json.dumps({"label": "force plate on", "segment": SEGMENT, "t_us": t_node,
                                   "clock_id": CLOCK_ID}).encode())
    assert wait_until(lambda: metrics()["markers_total"] == 1, 20.0)
    before = time.time()
    setup.publish_sync(b'{"label": "button"}')
    assert wait_until(lambda: metrics()["markers_total"] == 2, 20.0)
    after = time.time()
    setup.publish_sync(json.dumps({"label": "old clock", "segment": SEGMENT, "t_us": t_node,
                                   "clock_id": CLOCK_ID + 1}).encode())
    setup.publish_sync(b"")  # an empty message: a marker labelled "sync" at its receive time
    assert wait_until(lambda: metrics()["markers_total"] == 4, 20.0)
    markers = setup.markers()
    by_label = {m["label"]: m for m in markers}
    assert [m["label"] for m in markers] == ["force plate on", "button", "old clock", "sync"]
    plate = by_label["force plate on"]
    assert (plate["source"], plate["clock"], plate["segment"], plate["t_us"]) == ("sync", "node", SEGMENT, t_node)
    assert plate["log_time"] == pytest.approx(setup.server_time(t_node), abs=1e-3)
    button = by_label["button"]
    assert (button["clock"], button["source"]) == ("receive", "sync")
    assert before <= button["log_time"] <= after
    assert by_label["old clock"]["clock"] == "receive" and "clock id" in by_label["old clock"]["note"]


@pytest.mark.parametrize("payload, suit, reason", [
    (b"{" + b" " * 2000 + b"}", SUIT, "too_large"),
    (b"\xff\xfe", SUIT, "bad_message"),
    (b"[1, 2]", SUIT, "bad_message"),
    (b'{"t_us": 5}', SUIT, "bad_message"),
    (b'{"t_us": -1, "segment": "upper_arm_r"}', SUIT, "bad_message"),
    (b'{"label": "' + b"y" * 65 + b'"}', SUIT, "bad_label"),
    (b'{"label": 3}', SUIT, "bad_label"),
    (b'{"label": "x"}', "other", "unknown_suit"),
], ids=["too-large", "not-utf8", "not-an-object", "t_us-without-segment", "negative-t_us", "long-label",
        "label-not-a-string", "unknown-suit"])
def test_bad_sync_messages_are_counted_and_dropped(setup, payload, suit, reason):
    metrics = setup.runtime.sync.metrics
    setup.publish_sync(payload, suit)
    assert wait_until(lambda: metrics()["sync_dropped_total"][f"reason={reason}"] == 1, 20.0), metrics()
    assert metrics()["markers_total"] == 0
    assert setup.markers() == []


WEB = Path(__file__).resolve().parents[2] / "clients" / "web"


def _viewer_problem() -> str | None:
    """Build clients/web/dist when node, its npm packages and Chromium are there; the reason when not."""
    import os
    import shutil
    import subprocess

    if shutil.which("node") is None:
        return "node is not installed (apt-get install nodejs npm)"
    if not (WEB / "node_modules" / "playwright-core").is_dir() or not (WEB / "node_modules" / "three").is_dir():
        return "clients/web/node_modules is incomplete (run `make web` or `npm install` in clients/web)"
    if not Path(os.environ.get("BODYCAP_CHROMIUM", "/usr/bin/chromium")).exists():
        return "no Chromium (apt-get install -y chromium, or set BODYCAP_CHROMIUM)"
    done = subprocess.run(["node", "build.mjs"], cwd=WEB, capture_output=True, text=True, timeout=60)
    return None if done.returncode == 0 else f"viewer build failed: {done.stderr[-500:]}"


def test_the_viewer_mark_button_records_a_marker(setup):
    import subprocess

    problem = _viewer_problem()
    if problem:
        pytest.skip(f"viewer test skipped: {problem}")
    token = ADMIN["Authorization"].split()[1]
    viewer = HttpServer(create_app(setup.runtime, admin_token=token), "127.0.0.1", 0).start()
    try:
        done = subprocess.run(["node", "tests/mark_check.mjs", f"{viewer.url}/?token={token}", SUIT, "trial 3 start"],
                              cwd=WEB, capture_output=True, text=True, timeout=120)
    finally:
        viewer.stop()
    assert done.stdout.strip(), done.stderr[-2000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result["ok"] and result["markStatus"] == 201 and result["fieldAfter"] == "", result
    assert [(m["label"], m["source"]) for m in setup.markers()] == [("trial 3 start", "api")]


def _arm_runtime(**config) -> Runtime:
    """A runtime (no zenoh) holding suit ``SUIT``: one sample handed to its ingest, fused."""
    rt = Runtime(None, RuntimeConfig(preset="arm", **config))
    payload = wire.encode_batch(CLOCK_ID, 0, np.array([NODE0_US], dtype=np.int64), np.zeros((1, 3)),
                                np.array([[0.0, 0.0, 9.81]]), None)
    assert rt.ingest.handle_payload(keys.imu(SUIT, SEGMENT), payload, time.time())
    rt.process(rt.queue.drain(0.0))
    return rt


def test_markers_go_out_on_a_lab_streaming_layer_stream(tmp_path, monkeypatch):
    # LSL discovery kept on this machine (loopback), in a session of its own
    cfg = tmp_path / "lsl_api.cfg"
    cfg.write_text("[ports]\nIPv6 = disable\n[multicast]\nResolveScope = machine\n"
                   f"[lab]\nSessionID = bodycap-test-{tmp_path.name}\nKnownPeers = {{127.0.0.1}}\n")
    monkeypatch.setenv("LSLAPICFG", str(cfg))
    pylsl = pytest.importorskip("pylsl", reason="pylsl (extra 'lsl') is not installed")
    rt = _arm_runtime(lsl_markers=True)
    try:
        rt.mark(SUIT, "outlet opens")  # the suit's stream appears with its first marker
        source = f"bodycap/{rt.server_id}/{SUIT}"
        found = pylsl.resolve_byprop("source_id", source, timeout=20)
        assert len(found) == 1 and found[0].type() == "Markers" and found[0].name() == f"bodycap {SUIT} markers"
        inlet = pylsl.StreamInlet(found[0])
        inlet.open_stream(timeout=20)
        got = []
        deadline = time.monotonic() + 30
        while not got and time.monotonic() < deadline:  # until the inlet is connected and a marker arrives
            t = time.time() - 60.0
            rt.mark(SUIT, "jump", t)
            expected = pylsl.local_clock() - (time.time() - t)
            sample, stamp = inlet.pull_sample(timeout=0.5)
            if sample:
                got = [(sample, stamp, expected)]
        assert got, "no marker on the LSL stream"
        sample, stamp, expected = got[0]
        assert sample == ["jump"]
        assert abs(stamp - expected) < 1.0  # placed 60 s back in LSL's clock, not at the push
        inlet.close_stream()
    finally:
        rt.close()


def test_lsl_without_pylsl_is_refused_with_how_to_install():
    import argparse

    from server.commands.serve_options import add_tuning_arguments, tuning_config
    from server.live.lsl import available

    if available() is None:
        pytest.skip("pylsl is installed here: the refusal cannot happen")
    parser = argparse.ArgumentParser()
    add_tuning_arguments(parser)
    with pytest.raises(ValueError, match=r"bodycap\[lsl\]"):
        tuning_config(parser.parse_args(["--lsl"]))
    assert tuning_config(parser.parse_args([]))["lsl_markers"] is False
    with pytest.raises(RuntimeError, match="pylsl"):
        _arm_runtime(lsl_markers=True)
