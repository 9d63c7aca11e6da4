"""The sessions API over a real uvicorn server and a real recorder writing real MCAP files."""

from __future__ import annotations

import io
import time

import httpx
import pytest
from mcap.reader import make_reader

from api import HttpServer, create_app
from server.offline.service import RecordedSessions
from server.session.recorder import Recorder

from tests.sessions.api_helpers import ADMIN, IdleRuntime
from tests.sessions.helpers import feed, wait_for


@pytest.fixture
def served(tmp_path):
    rec = Recorder(tmp_path / "sessions", idle_timeout_s=60, flush_interval_s=0.1, min_stream_s=0)
    app = create_app(IdleRuntime(), sessions=RecordedSessions(rec, rec.sessions_dir), admin_token="admin-secret")
    server = HttpServer(app, "127.0.0.1", 0).start()
    try:
        with httpx.Client(base_url=f"{server.url}/api/v1", timeout=10) as client:
            yield rec, client
    finally:
        server.stop()
        rec.close()


def test_list_label_stop_download_delete_a_session(served):
    rec, http = served
    feed(rec, "s1", ["pelvis", "thigh_l"], batches=4)
    sid = wait_for(lambda: rec.list_sessions())[0].id

    listed = http.get("/sessions").json()
    assert [s["id"] for s in listed] == [sid] and listed[0]["state"] == "recording"
    assert http.get(f"/sessions/{sid}").json()["suit"] == "s1"

    assert http.patch(f"/sessions/{sid}", json={"subject": "alice"}).status_code == 401
    assert http.patch(f"/sessions/{sid}", json={"subject": "alice"},
                      headers={"Authorization": "Bearer wrong"}).status_code == 403
    r = http.patch(f"/sessions/{sid}", json={"subject": "alice", "trial": "sprint"}, headers=ADMIN)
    assert r.status_code == 200 and r.json()["labels"]["subject"] == "alice"
    assert http.patch(f"/sessions/{sid}", json={"subject": 5 * "x" * 100}, headers=ADMIN).status_code == 422

    r = http.get(f"/sessions/{sid}/file")
    assert r.status_code == 409 and "stop it first" in r.json()["message"]
    assert http.delete(f"/sessions/{sid}", headers=ADMIN).status_code == 409

    assert http.post(f"/sessions/{sid}/stop").status_code == 401
    assert http.post(f"/sessions/{sid}/stop", headers=ADMIN).status_code == 200
    assert wait_for(lambda: http.get(f"/sessions/{sid}").json()["state"] == "finished")
    info = http.get(f"/sessions/{sid}").json()
    assert info["labels"] == {"subject": "alice", "trial": "sprint", "notes": None}
    assert info["raw_samples"] == 2 * 4 * 5

    r = http.get(f"/sessions/{sid}/file")
    assert r.status_code == 200
    assert r.content == rec.session_path(sid).read_bytes()
    reader = make_reader(io.BytesIO(r.content))
    assert reader.get_summary().statistics.message_count == info["messages"]

    assert http.delete(f"/sessions/{sid}").status_code == 401
    assert http.delete(f"/sessions/{sid}", headers=ADMIN).status_code == 204
    r = http.get(f"/sessions/{sid}")
    assert r.status_code == 404 and r.json()["error"] == "unknown_session"


def test_start_a_session_by_api(served):
    rec, http = served
    r = http.post("/sessions", json={"suit": "s2", "labels": {"subject": "bob"}}, headers=ADMIN)
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    assert sid.startswith("s2_") and r.json()["state"] == "recording"
    feed(rec, "s2", ["pelvis"], batches=2)
    assert wait_for(lambda: http.get(f"/sessions/{sid}").json()["raw_samples"] == 10)
    assert http.post("/sessions", json={"suit": "Bad Suit"}, headers=ADMIN).status_code == 422


@pytest.mark.parametrize("path", ["/sessions/..%2F..%2Fetc%2Fpasswd", "/sessions/..", "/sessions/.hidden",
                                  "/sessions/%2Fetc%2Fpasswd/file", "/sessions/a%00b/file",
                                  "/sessions/nope_20200101T000000Z/file", "/sessions/" + "a" * 400])
def test_bad_or_traversing_session_ids_never_reach_a_file(served, path):
    _, http = served
    r = http.get(path)
    assert r.status_code in (404, 422), (path, r.status_code, r.text)
    assert r.headers["content-type"].startswith("application/json")


def test_analysis_endpoint_summarises_a_finished_session(served, tmp_path):
    from tests.sessions.helpers import simulated_session

    rec, http = served
    path = simulated_session(rec.sessions_dir, suit="ana", duration_s=6.0, calibrate_at_s=2.5)
    r = http.get(f"/sessions/{path.stem}/analysis", timeout=60)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["suit"] == "ana" and len(body["segments"]) == 15
    knee = next(j for j in body["joints"] if j["joint"] == "knee_l" and j["angle"] == "flexion")
    assert knee["range_of_motion_deg"] > 20
    assert all(s["dropped"] == 0 for s in body["segments"])
    assert http.get("/sessions/nope_20200101T000000Z/analysis").status_code == 404


def test_exports_are_downloadable_in_each_format(served):
    from tests.sessions.helpers import simulated_session

    rec, http = served
    path = simulated_session(rec.sessions_dir, suit="exp", duration_s=4.0, calibrate_at_s=2.5)
    for fmt, first in (("bvh", "HIERARCHY"), ("csv", "time_s"), ("sto", None)):
        r = http.get(f"/sessions/{path.stem}/export", params={"format": fmt}, timeout=60)
        assert r.status_code == 200, r.text
        body = "".join(line for line in r.text.splitlines(keepends=True) if not line.startswith("#"))
        assert first is None or body.startswith(first)
        assert f'filename="{path.stem}.{fmt}"' in r.headers["content-disposition"]
    r = http.get(f"/sessions/{path.stem}/export", params={"format": "c3d"}, timeout=60)
    assert r.status_code == 200, r.text
    assert r.content[1:2] == b"\x50"  # a C3D file: byte 2 of its header is 0x50
    assert http.get(f"/sessions/{path.stem}/export", params={"format": "fbx"}).status_code == 422
    assert [i.id for i in rec.list_sessions()] == [path.stem]  # the export cache is not a session
