"""REST endpoints against a real uvicorn server: answers, JSON errors, metrics text."""

from __future__ import annotations

import re

import httpx


def get(server, path, **kw):
    return httpx.get(server.url + path, timeout=5, **kw)


def test_health_reports_version_suits_and_auth_state(view, serve):
    server = serve(view, admin_token="a" * 20)
    body = get(server, "/api/v1/health").json()
    assert body["status"] == "ok" and body["suits"] == 1
    assert body["auth"] == {"admin": True, "read": False} and body["demo"] is False
    assert "a" * 20 not in str(body)


def test_suits_list_segments_with_live_statistics(view, serve):
    server = serve(view, demo=True)
    suits = get(server, "/api/v1/suits").json()
    assert [s["suit"] for s in suits] == ["s1"]
    seg = suits[0]["segments"][0]
    assert {"name", "status", "sample_rate_hz", "drops", "latency_ms"} <= set(seg)


def test_pose_is_the_latest_frame_in_the_published_schema(view, serve):
    server = serve(view, demo=True)
    frame = get(server, "/api/v1/suits/s1/pose").json()
    assert frame["suit"] == "s1" and len(frame["segments"]) == 15
    assert len(frame["segments"]["pelvis"]["orientation"]) == 4
    later = get(server, "/api/v1/suits/s1/pose").json()
    assert later["seq"] >= frame["seq"]


def test_segment_detail_combines_stats_and_pose(view, serve):
    server = serve(view, demo=True)
    detail = get(server, "/api/v1/suits/s1/segments/head").json()
    assert detail["name"] == "head" and detail["stats"]["name"] == "head"
    assert len(detail["pose"]["position"]) == 3


def test_unknown_suit_and_segment_are_404_with_actionable_messages(view, serve):
    server = serve(view, demo=True)
    r = get(server, "/api/v1/suits/nosuch/pose")
    assert r.status_code == 404 and r.json()["error"] == "unknown_suit"
    assert "/api/v1/suits" in r.json()["message"]
    r = get(server, "/api/v1/suits/s1/segments/tail")
    assert r.status_code == 404 and r.json()["error"] == "unknown_segment"
    assert "pelvis" in r.json()["message"]


def test_invalid_names_and_bodies_are_422_json(view, serve):
    server = serve(view, demo=True)
    r = get(server, "/api/v1/suits/BAD NAME")
    assert r.status_code == 422 and r.json()["error"] == "invalid_request"
    r = httpx.post(server.url + "/api/v1/suits/s1/calibrate", json={"pose": "lotus"})
    assert r.status_code == 422 and "pose" in r.json()["message"]
    r = httpx.post(server.url + "/api/v1/suits/s1/calibrate", content=b"{not json",
                   headers={"content-type": "application/json"})
    assert r.status_code == 422
    r = httpx.put(server.url + "/api/v1/suits/s1/body", json={"preset": "full_body", "height_m": 9})
    assert r.status_code == 422


def test_calibration_answers_quality_or_409_with_the_reason(view, serve):
    server = serve(view, demo=True)
    r = httpx.post(server.url + "/api/v1/suits/s1/calibrate", json={"pose": "n-pose"})
    assert r.status_code == 200 and len(r.json()["segments"]) == 15
    r = httpx.post(server.url + "/api/v1/suits/s1/calibrate", json={"pose": "t-pose"})
    assert r.status_code == 409 and r.json()["error"] == "calibration_refused"
    assert "moving" in r.json()["message"]
    assert view.calibrate_calls == [("s1", "n-pose"), ("s1", "t-pose")]


def test_body_model_put_then_get_and_runtime_refusal_is_422(view, serve):
    server = serve(view, demo=True)
    r = httpx.put(server.url + "/api/v1/suits/s1/body", json={"preset": "lower_body", "height_m": 1.62})
    assert r.status_code == 200
    body = get(server, "/api/v1/suits/s1/body").json()
    assert (body["preset"], body["height_m"], body["measured"]) == ("lower_body", 1.62, [])
    r = httpx.put(server.url + "/api/v1/suits/s1/body", json={"preset": "octopus", "height_m": 1.6})
    assert r.status_code == 422 and "octopus" in r.json()["message"]


def test_unknown_route_and_method_answer_json(view, serve):
    server = serve(view, demo=True)
    r = get(server, "/api/v1/nothing-here")
    assert r.status_code == 404 and r.json()["error"] == "not_found"
    r = httpx.delete(server.url + "/api/v1/suits")
    assert r.status_code == 405 and r.json()["error"] == "method_not_allowed"


PROM_LINE = re.compile(r'^[a-zA-Z_:][a-zA-Z0-9_:]*(\{([a-zA-Z_][a-zA-Z0-9_]*="[^"]*",?)*\})? -?[0-9.e+-]+$')


def test_metrics_are_valid_prometheus_text(view, serve):
    server = serve(view, demo=True)
    get(server, "/api/v1/suits")
    r = get(server, "/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    lines = [line for line in r.text.splitlines() if line and not line.startswith("#")]
    bad = [line for line in lines if not PROM_LINE.match(line)]
    assert not bad, bad
    text = r.text
    assert "# TYPE bodycap_samples_in_total counter" in text
    assert 'bodycap_drops_by_reason_total{reason="bad_magic"} 0' in text
    assert 'bodycap_stream_clients{transport="ws"} 0' in text
    assert "# TYPE bodycap_stream_frame_age_seconds histogram" in text
    assert re.search(r'bodycap_http_requests_total\{method="GET",route="/api/v1/suits",status="200"\} 1', text)
    assert 'bodycap_drops_total{node="s1/pelvis",reason="seq_gap"} 2.0' in text
    assert "# TYPE bodycap_fuse_latency_ms histogram" in text
    assert 'bodycap_fuse_latency_ms_bucket{le="+Inf"} 6.0' in text and "bodycap_fuse_latency_ms_count 6.0" in text
    assert "bodycap_weird" not in text and "bodycap_metrics_skipped 1" in text


def test_viewer_or_build_hint_is_served_at_root(view, serve):
    server = serve(view, demo=True)
    r = get(server, "/")
    assert r.status_code == 200 and "bodycap" in r.text
