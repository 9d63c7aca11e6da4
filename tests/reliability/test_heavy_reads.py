"""Heavy reads under load: every heavy endpoint called 10× in parallel while a suit streams and records.

A real ``bodycap serve`` (HTTP API with read and admin tokens, recording) and a real ``node sim``
suit (15 segments, full body) at 100 Hz, calibrated automatically from its N-pose.  Once calibrated, ``POST
/sessions`` starts a session, which records 4 s before a second ``POST`` ends it; then, for 10 s (10 minutes under ``make
reliability``), 10 callers per endpoint loop over the session list, the first session's analysis,
its exports (bvh, csv, sto, c3d in turn) and its file download, all at once.  429 (rate limit)
and 503 (worker pool busy) answers are allowed and counted (the caller then waits as
``Retry-After`` says, at most 1 s); any other non-2xx fails.

It checks, from the frames' own sequence numbers and times: no frame of the live suit shows a
segment ``stale``, no frame seq is missing, and the frames made cover ≥ 99 % of what their time
span calls for (the fast run, part of ``make test`` on a busy 2-core machine where the worker
processes of analyses and exports take both cores: ≥ 50 %, i.e. no stall — the share it reaches
is printed; docs/reliability.md has the figures).
"""

from __future__ import annotations

import json
import threading
import time
import urllib.error
import urllib.request
from collections import Counter

import pytest

from pipeline_helpers import FrameCollector, client_session, query_status, free_port, spawn, stop, wait_until
from reliability_helpers import FULL, frame_figures, report

SUIT = "heavy"
ADMIN = "reliability-admin-token"
READ = "reliability-read-token"
LOAD_S = 600.0 if FULL else 10.0
CALLERS = 10
RATE = 100.0


def _call(url: str, method: str = "GET", body: dict | None = None, token: str = READ, timeout: float = 120.0):
    data = json.dumps(body).encode() if body is not None else None
    req = urllib.request.Request(url, data=data, method=method,
                                 headers={"Authorization": f"Bearer {token}", "Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            payload = r.read()
            return r.status, payload, r.headers
    except urllib.error.HTTPError as err:
        return err.code, err.read(), err.headers


@pytest.fixture
def served(tmp_path, monkeypatch):
    monkeypatch.setenv("BODYCAP_ADMIN_TOKEN", ADMIN)
    monkeypatch.setenv("BODYCAP_READ_TOKEN", READ)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    port = free_port()
    server = spawn("serve", "--zenoh-listen", endpoint, "--http", f"127.0.0.1:{port}", "--suits", SUIT,
                   "--auto-calibrate", "n-pose", "--sessions", str(tmp_path / "sessions"), log=tmp_path / "server.log")
    node = spawn("node", "sim", "--zenoh-connect", endpoint, "--suit", SUIT,
                 "--motion", "walk", "--seed", "5", "--n-pose-s", "6", log=tmp_path / "node.log")
    session = client_session(endpoint)
    try:
        yield f"http://127.0.0.1:{port}/api/v1", session, server, tmp_path
    finally:
        session.close()
        stop(node)
        stop(server)


def test_heavy_endpoints_in_parallel_leave_the_live_suit_whole(served):
    api, session, server, tmp = served
    log = lambda: (tmp / "server.log").read_text(errors="replace")[-3000:]  # noqa: E731

    def sessions():
        try:
            code, body, *_ = _call(api + "/sessions", timeout=10)
        except OSError:
            return None
        return json.loads(body) if code == 200 else None

    def status():
        replies = query_status(session, f"bodycap/{SUIT}/status")
        return replies[0][1] if replies and replies[0][0] != "error" else None

    assert wait_until(lambda: (status() or {}).get("calibration"), 60.0, interval=0.2), f"never calibrated:\n{log()}"
    code, body, *_ = _call(api + "/sessions", "POST", {"suit": SUIT}, token=ADMIN)  # a session calibrated throughout
    assert code == 201, body
    first = json.loads(body)
    assert wait_until(lambda: any(s["id"] == first["id"] and s["duration_s"] >= 4.0 for s in sessions() or []),
                      30.0, interval=0.2), sessions()
    code, body, *_ = _call(api + "/sessions", "POST", {"suit": SUIT}, token=ADMIN)  # ends it, records on
    assert code == 201, body
    assert wait_until(lambda: any(s["id"] == first["id"] and s["state"] == "finished" for s in sessions() or []),
                      30.0, interval=0.2), sessions()
    sid = first["id"]
    frames = FrameCollector(session, SUIT)
    try:
        assert frames.wait_for(lambda d: len(d["segments"]) == 15 and all(g["status"] != "missing" for g in d["segments"].values()), 20.0)
        base_t0 = time.time()
        base_end = frames.wait_for(lambda d: d["time"] >= base_t0 + 3.0, 10.0)
        assert base_end is not None, log()
        baseline = frame_figures([(t, d) for t, d in frames.since(0.0) if base_t0 <= d["time"] <= base_end[1]["time"]],
                                 RATE)
        answers: Counter = Counter()
        errors: list[str] = []
        lock = threading.Lock()
        t0 = time.time()
        deadline = time.monotonic() + LOAD_S
        formats = ["bvh", "csv", "sto", "c3d"]

        def caller(kind: str, k: int):
            n = 0
            while True:
                if kind == "list":
                    path = "/sessions"
                elif kind == "analysis":
                    path = f"/sessions/{sid}/analysis"
                elif kind == "export":
                    path = f"/sessions/{sid}/export?format={formats[(k + n) % 4]}"
                else:
                    path = f"/sessions/{sid}/file"
                code, body, headers = _call(api + path)
                with lock:
                    answers[(kind, code)] += 1
                    if code not in (200, 429, 503):
                        errors.append(f"{kind} {path}: {code} {body[:200]!r}")
                n += 1
                left = deadline - time.monotonic()
                if left <= 0:
                    return
                if code in (429, 503):  # a well-behaved client waits as told (at most 1 s) — pacing
                    time.sleep(min(left, 1.0, float(headers.get("Retry-After") or 1.0)))

        threads = [threading.Thread(target=caller, args=(kind, k), daemon=True)
                   for kind in ("list", "analysis", "export", "file") for k in range(CALLERS)]
        for th in threads:
            th.start()
        for th in threads:
            th.join(LOAD_S + 300)
        t1 = time.time()
        end = frames.wait_for(lambda d: d["time"] >= t1, 15.0)
        assert end is not None, "no frames after the load:\n" + log()
        window = [(t, d) for t, d in frames.since(0.0) if t0 <= d["time"] <= end[1]["time"]]
        stale = sum(1 for _, d in window if any(g["status"] == "stale" for g in d["segments"].values()))
        fig = frame_figures(window, RATE)
        base_ratio = baseline["made"] / baseline["expected"]
        # the full run holds the server to 99 %; the fast run (in `make test`, on a busy 2-core machine
        # where the analysis/export workers take the cores) only to no stall: the share is reported
        required = 0.99 if FULL else 0.5
        by_kind = {f"{kind}_{code}": n for (kind, code), n in sorted(answers.items())}
        report("heavy_reads", load_s=round(t1 - t0, 1), frames_made=fig["made"], frames_expected=fig["expected"],
               frames_missing=fig["missing"], stale_frames=stale, frames_before_pct=round(100 * base_ratio, 1),
               **by_kind)
        assert server.poll() is None, log()
        assert not errors, errors[:5]
        assert all(answers[(kind, 200)] + answers[(kind, 429)] + answers[(kind, 503)] >= CALLERS
                   for kind in ("list", "analysis", "export", "file")), answers
        assert stale == 0, f"{stale} frames with a stale segment"
        assert fig["missing"] == 0, fig
        assert fig["made"] >= required * fig["expected"], (fig, baseline)
    finally:
        frames.close()
