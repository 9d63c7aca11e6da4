"""Auth and exposure: admin/read tokens, 401 vs 403, demo mode, CORS — over real HTTP/WebSocket."""

from __future__ import annotations

import asyncio

import httpx
import pytest
import websockets

from api import HttpServer, create_app

ADMIN = "admin-token-0123456789"
READ = "read-token-9876543210"
CALIBRATE = "/api/v1/suits/s1/calibrate"


def post_calibrate(server, headers=None):
    return httpx.post(server.url + CALIBRATE, json={"pose": "n-pose"}, headers=headers or {}, timeout=5)


def bearer(token):
    return {"Authorization": f"Bearer {token}"}


def test_serve_without_tokens_reads_but_refuses_changes_with_401(view, serve):
    server = serve(view)
    assert httpx.get(server.url + "/api/v1/suits").status_code == 200
    r = post_calibrate(server)
    assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
    assert "no admin token is configured" in r.json()["message"]
    assert post_calibrate(server, bearer("guess")).status_code == 401
    assert view.calibrate_calls == []


def test_admin_token_401_without_credentials_403_with_wrong_ones(view, serve):
    server = serve(view, admin_token=ADMIN)
    r = post_calibrate(server)
    assert r.status_code == 401 and r.json()["error"] == "unauthorized"
    assert post_calibrate(server, bearer("wrong")).status_code == 403
    assert post_calibrate(server, {"Authorization": "Basic Zm9vOmJhcg=="}).status_code == 403
    assert post_calibrate(server, bearer(READ)).status_code == 403
    assert post_calibrate(server, bearer(ADMIN)).status_code == 200
    r = httpx.put(server.url + "/api/v1/suits/s1/body", json={"preset": "arm", "height_m": 1.7})
    assert r.status_code == 401
    # the admin token is never accepted from the query string (it would end up in logs)
    assert httpx.post(server.url + CALIBRATE + f"?token={ADMIN}", json={"pose": "n-pose"}).status_code == 401


def test_read_token_guards_reads_metrics_and_streams(view, serve):
    server = serve(view, admin_token=ADMIN, read_token=READ)
    assert httpx.get(server.url + "/api/v1/suits").status_code == 401
    assert httpx.get(server.url + "/api/v1/suits", headers=bearer("nope")).status_code == 403
    assert httpx.get(server.url + "/api/v1/suits", headers=bearer(READ)).status_code == 200
    assert httpx.get(server.url + "/api/v1/suits", headers=bearer(ADMIN)).status_code == 200
    assert httpx.get(server.url + "/metrics").status_code == 401
    assert httpx.get(server.url + f"/metrics?token={READ}").status_code == 200
    assert httpx.get(server.url + "/api/v1/health").status_code == 200  # probes stay open
    # a read token does not allow changes
    assert post_calibrate(server, bearer(READ)).status_code == 403

    ws_url = server.url.replace("http", "ws") + "/api/v1/suits/s1/stream"

    async def try_ws(url, headers=None):
        try:
            async with websockets.connect(url, additional_headers=headers, open_timeout=5) as ws:
                await asyncio.wait_for(ws.recv(), 5)
                return 101
        except websockets.InvalidStatus as exc:
            return exc.response.status_code

    assert asyncio.run(try_ws(ws_url)) == 401
    assert asyncio.run(try_ws(ws_url + "?token=wrong")) == 403
    assert asyncio.run(try_ws(ws_url + f"?token={READ}")) == 101
    assert asyncio.run(try_ws(ws_url, bearer(READ))) == 101

    with httpx.stream("GET", server.url + "/api/v1/suits/s1/events?limit=1") as r:
        assert r.status_code == 401
    with httpx.stream("GET", server.url + f"/api/v1/suits/s1/events?limit=1&token={READ}") as r:
        assert r.status_code == 200


def test_demo_mode_opens_everything(view, serve):
    server = serve(view, demo=True, admin_token=ADMIN, read_token=READ)
    assert httpx.get(server.url + "/api/v1/suits").status_code == 200
    assert post_calibrate(server).status_code == 200


def test_demo_mode_refuses_a_non_loopback_host(view):
    with pytest.raises(ValueError, match="loopback"):
        HttpServer(create_app(view, demo=True), "0.0.0.0", 0)


def test_cors_is_closed_by_default_and_opens_for_configured_origins(view, serve):
    origin = "http://lab-screen.example"
    preflight = {"Origin": origin, "Access-Control-Request-Method": "POST",
                 "Access-Control-Request-Headers": "authorization,content-type"}
    closed = serve(view, demo=True)
    r = httpx.get(closed.url + "/api/v1/suits", headers={"Origin": origin})
    assert "access-control-allow-origin" not in r.headers
    r = httpx.options(closed.url + CALIBRATE, headers=preflight)
    assert "access-control-allow-origin" not in r.headers
    opened = serve(view, demo=True, cors_origins=[origin])
    r = httpx.get(opened.url + "/api/v1/suits", headers={"Origin": origin})
    assert r.headers["access-control-allow-origin"] == origin
    r = httpx.options(opened.url + CALIBRATE, headers=preflight)
    assert r.status_code == 200 and r.headers["access-control-allow-origin"] == origin
    r = httpx.get(opened.url + "/api/v1/suits", headers={"Origin": "http://elsewhere.example"})
    assert "access-control-allow-origin" not in r.headers


def test_an_unparsable_body_is_refused_before_auth_and_never_reaches_the_runtime(view, serve):
    # FastAPI reads and decodes a JSON body before it runs the route's dependencies (auth among
    # them): bytes that are not UTF-8 are a 400, text that is not JSON a 422, with or without
    # credentials; a body that parses gets the auth answer first (docs/api.md, "Auth")
    server = serve(view, admin_token=ADMIN)
    url = server.url + CALIBRATE
    json_type = {"content-type": "application/json"}
    r = httpx.post(url, content=b"\xff\xfe{", headers=json_type)
    assert r.status_code == 400 and r.json()["error"] == "bad_request"
    assert httpx.post(url, content=b"\xff\xfe{", headers={**json_type, **bearer("wrong")}).status_code == 400
    r = httpx.post(url, content=b'{"pose": ', headers=json_type)
    assert r.status_code == 422 and r.json()["error"] == "invalid_request"
    assert httpx.post(url, json={"pose": "lotus"}).status_code == 401  # parsed: auth comes first
    assert httpx.post(url, json={"pose": "n-pose"}, headers=bearer("wrong")).status_code == 403
    assert view.calibrate_calls == []
