"""``bodycap demo`` as a user runs it: server + API + recorder + a simulated suit in a child
process, calibrated during its N-pose, printing a live status, and gone cleanly on Ctrl-C."""

from __future__ import annotations

import json
import signal
import urllib.request

from pipeline_helpers import free_port, spawn, stop, wait_until


def _get(url: str):
    try:
        with urllib.request.urlopen(url, timeout=2) as r:
            return json.loads(r.read())
    except OSError:
        return None


def test_demo_streams_a_calibrated_suit_records_it_and_exits_cleanly_on_ctrl_c(tmp_path):
    http = free_port()
    demo = spawn("demo", "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}", "--http", f"127.0.0.1:{http}",
                 "--n-pose-s", "6", "--broad", str(tmp_path / "no-such-dir"), log=tmp_path / "demo.log", cwd=tmp_path)
    try:
        def calibrated():
            suits = _get(f"http://127.0.0.1:{http}/api/v1/suits") or []
            demo_suit = next((s for s in suits if s["suit"] == "demo"), None)
            if demo_suit and all(seg["status"] == "ok" for seg in demo_suit["segments"]):
                return demo_suit
            return None

        suit = wait_until(calibrated, 90.0, interval=0.25)
        assert suit is not None, (tmp_path / "demo.log").read_text()
        assert suit["calibration"] == "n-pose" and len(suit["segments"]) == 15
        pose = _get(f"http://127.0.0.1:{http}/api/v1/suits/demo/pose")
        assert pose and pose["suit"] == "demo"
        assert wait_until(lambda: "demo: 15/15 ok" in (tmp_path / "demo.log").read_text(errors="replace"), 30.0), \
            "no live status line with the calibrated suit"
    finally:
        rc = stop(demo, signal.SIGINT, 20.0)  # a clean exit on Ctrl-C within this bound
    output = (tmp_path / "demo.log").read_text()
    assert rc == 0, output
    assert "demo: 15/15 ok" in output, "a one-line live status is printed"
    assert "drops" in output and "latency" in output
    assert list((tmp_path / "sessions").glob("demo_*.mcap")), "the session was recorded to ./sessions"
