"""``GET /api/v1/sessions/compare`` over a real uvicorn server, a real recorder and real child-process jobs."""

from __future__ import annotations

import pytest

from api.routers.sessions import HeavyRateLimit
from server.offline.service import JobPool
from server.schemas import COMPARE_MAX_SESSIONS

from tests.sessions.api_helpers import served
from tests.sessions.helpers import feed, simulated_session, wait_for

READ = {"Authorization": "Bearer read-secret"}


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    d = tmp_path_factory.mktemp("sessions")
    slow = simulated_session(d, suit="slow", duration_s=10.0, seed=5, speed_m_s=0.9, cadence_spm=100.0,
                             events=((4.0, "marker", {"label": "go", "source": "api"}),))
    fast = simulated_session(d, suit="fast", duration_s=10.0, seed=6, speed_m_s=1.3, cadence_spm=120.0)
    return d, slow.stem, fast.stem


def test_the_comparison_answers_and_is_cached(recorded):
    d, slow, fast = recorded
    with served(d, jobs=JobPool(max_workers=1, max_runtime_s=300), read_token="read-secret") as (_rec, service, _app, http):
        assert http.get("/sessions/compare", params={"ids": f"{slow},{fast}"}).status_code == 401
        r = http.get("/sessions/compare", params={"ids": f"{slow},{fast}", "labels": "pre,post"}, headers=READ)
        assert r.status_code == 200, r.text
        doc = r.json()
        assert [s["label"] for s in doc["sessions"]] == ["pre", "post"] and doc["reference"] == "pre"
        assert [s["session"] for s in doc["sessions"]] == [slow, fast]
        a = http.get(f"/sessions/{slow}/analysis", headers=READ).json()
        b = http.get(f"/sessions/{fast}/analysis", headers=READ).json()
        speed = next(g for g in doc["gait"] if g["item"] == "foot_l speed_m_s")
        va, vb = a["gait"]["feet"]["foot_l"]["speed_m_s"], b["gait"]["feet"]["foot_l"]["speed_m_s"]
        assert speed["values"] == pytest.approx([va, vb]) and speed["difference"][1] == pytest.approx(vb - va)
        assert speed["difference"][1] > 0.25
        assert doc["markers"]["pre"][0]["label"] == "go" and doc["markers"]["post"] == []
        assert a["markers"][0]["label"] == "go" and a["body_model"] == "full_body"
        started = service.jobs.started_total
        again = http.get("/sessions/compare", params={"ids": f"{slow},{fast}", "labels": "pre,post"}, headers=READ)
        assert again.json() == doc and service.jobs.started_total == started  # the same file versions: cached
        other = http.get("/sessions/compare", params={"ids": f"{fast},{slow}"}, headers=READ)
        assert other.status_code == 200 and other.json()["reference"] == fast
        assert service.jobs.started_total == started + 1


def test_bad_requests_are_refused(recorded):
    d, slow, fast = recorded
    with served(d, min_stream_s=0) as (rec, _service, app, http):
        feed(rec, "s1", ["pelvis"], batches=2)
        live = wait_for(lambda: [x.id for x in rec.list_sessions() if x.state == "recording"])[0]
        r = http.get("/sessions/compare", params={"ids": f"{slow},{live}"})
        assert r.status_code == 409 and "still recording" in r.json()["message"]
        r = http.get("/sessions/compare", params={"ids": f"{slow},nobody_20200101T000000Z"})
        assert r.status_code == 404 and "nobody_20200101T000000Z" in r.json()["message"]
        r = http.get("/sessions/compare", params={"ids": slow})  # the count is part of the schema
        assert r.status_code == 422 and "query.ids" in r.json()["message"]
        r = http.get("/sessions/compare", params={"ids": ",".join([slow, fast] * COMPARE_MAX_SESSIONS)[:-1]})
        assert r.status_code == 422 and "query.ids" in r.json()["message"]
        nine = ",".join(f"{slow[:-1]}{k}" for k in range(COMPARE_MAX_SESSIONS + 1))
        assert http.get("/sessions/compare", params={"ids": nine}).status_code == 422
        eight = ",".join([slow, fast] + [f"{slow[:-1]}{k}" for k in range(COMPARE_MAX_SESSIONS - 2)])
        assert http.get("/sessions/compare", params={"ids": eight}).status_code == 404  # the cap itself is allowed
        r = http.get("/sessions/compare", params={"ids": f"{slow},{slow}"})
        assert r.status_code == 422 and "named twice" in r.json()["message"]
        assert http.get("/sessions/compare", params={"ids": f"{slow},../etc"}).status_code == 422
        r = http.get("/sessions/compare", params={"ids": f"{slow},{fast}", "labels": "a,b,c"})
        assert r.status_code == 422 and "3 label(s) given for 2 sessions" in r.json()["message"]
        r = http.get("/sessions/compare")  # not taken for a session named "compare"
        assert r.status_code == 422
        app.state.heavy_rate_limit = HeavyRateLimit(requests=1, per_s=3600.0)
        assert http.get("/sessions/compare", params={"ids": slow}).status_code == 422
        r = http.get("/sessions/compare", params={"ids": slow})
        assert r.status_code == 429 and int(r.headers["Retry-After"]) >= 1
