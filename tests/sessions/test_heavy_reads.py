"""Analyses and exports run in child processes: bounded in number and memory, killed when the
client goes, rate-limited per token."""

from __future__ import annotations

import os
import signal
import socket
from pathlib import Path

import pytest

from api.routers.sessions import HeavyRateLimit
from server.interface import JobsBusy
from server.offline.service import JobPool, RecordedSessions
from server.session.recorder import Recorder

from tests.sessions.api_helpers import ADMIN, served
from tests.sessions.helpers import simulated_session, wait_for

CAP = 1536 * 2**20


def _alive(pid: int) -> bool:
    return Path(f"/proc/{pid}").exists()


def _running_pid(pool: JobPool) -> int:
    def pid():
        jobs = pool.running()
        return jobs[0].pid if jobs else None
    found = wait_for(pid)
    assert found, "no job process started"
    return found


def test_the_job_is_killed_when_the_client_disconnects(tmp_path):
    with served(tmp_path / "sessions", jobs=JobPool(max_workers=1)) as (rec, service, _app, http):
        sid = simulated_session(rec.sessions_dir, suit="gone", duration_s=3.0).stem
        with socket.create_connection((http.base_url.host, http.base_url.port)) as sock:
            sock.sendall(f"GET /api/v1/sessions/{sid}/analysis HTTP/1.1\r\nHost: test\r\n\r\n".encode())
            pid = _running_pid(service.jobs)
            os.kill(pid, signal.SIGSTOP)  # hold the child where it is: it cannot finish on its own
        assert wait_for(lambda: not _alive(pid)), "the job's process outlived its client"
        # the pool forgets the job just after it reaped the child
        assert wait_for(lambda: service.jobs.running() == [] and service.jobs.waiting() == 0), service.jobs.running()
        r = http.get(f"/sessions/{sid}/analysis")  # the worker is free again
        assert r.status_code == 200 and r.json()["suit"] == "gone"
        started = service.jobs.started_total
        assert http.get(f"/sessions/{sid}/analysis").json() == r.json()
        assert service.jobs.started_total == started  # cached per file version: no new process


def test_the_pool_bound_and_the_memory_cap_hold(tmp_path):
    with Recorder(tmp_path, min_stream_s=0) as rec:
        pool = JobPool(max_workers=1, max_waiting=2, memory_limit_bytes=CAP)
        service = RecordedSessions(rec, rec.sessions_dir, jobs=pool)
        sid = simulated_session(tmp_path, suit="pool", duration_s=3.0).stem
        try:
            first = service.analysis_job(sid)
            pid = wait_for(lambda: first.pid)
            os.kill(pid, signal.SIGSTOP)
            limits = Path(f"/proc/{pid}/limits").read_text().splitlines()
            (line,) = [l for l in limits if l.startswith("Max address space")]
            assert line.split()[3:5] == [str(CAP), str(CAP)], line
            second, third = service.analysis_job(sid), service.export_job(sid, "csv")
            assert second.pid is None and third.pid is None
            assert len(pool.running()) == 1 and pool.waiting() == 2
            with pytest.raises(JobsBusy):
                service.export_job(sid, "bvh")
            os.kill(pid, signal.SIGCONT)
            jobs = [first, second, third]
            while not all(job.poll() for job in jobs):
                assert len(pool.running()) <= 1
                for job in jobs:
                    job.wait(0.05)
            assert first.result()["suit"] == "pool" and second.result() == first.result()
            out = third.result()
            assert out.is_file() and out.parent.name == ".exports"
        finally:
            pool.close()


def test_a_cancelled_waiting_job_never_starts(tmp_path):
    with Recorder(tmp_path, min_stream_s=0) as rec:
        pool = JobPool(max_workers=1)
        service = RecordedSessions(rec, rec.sessions_dir, jobs=pool)
        sid = simulated_session(tmp_path, suit="wait", duration_s=3.0).stem
        try:
            first = service.analysis_job(sid)
            pid = wait_for(lambda: first.pid)
            os.kill(pid, signal.SIGSTOP)
            queued = service.export_job(sid, "csv")
            queued.cancel()
            first.cancel()
            assert wait_for(lambda: not _alive(pid))
            assert queued.poll() and queued.pid is None and pool.started_total == 1
            assert list((tmp_path / ".exports").glob("*.tmp")) == []
        finally:
            pool.close()


def test_heavy_endpoints_answer_429_with_retry_after_past_the_limit_per_token(tmp_path):
    with served(tmp_path / "sessions", read_token="reader") as (rec, _service, app, http):
        app.state.heavy_rate_limit = HeavyRateLimit(requests=3, per_s=60)
        sid = simulated_session(rec.sessions_dir, suit="lim", duration_s=1.5, calibrate_at_s=None).stem
        reader = {"Authorization": "Bearer reader"}
        for _ in range(3):
            assert http.get(f"/sessions/{sid}/file", headers=reader).status_code == 200
        r = http.get(f"/sessions/{sid}/file", headers=reader)
        assert r.status_code == 429 and r.json()["error"] == "too_many_requests"
        assert int(r.headers["retry-after"]) >= 1
        assert http.get(f"/sessions/{sid}/analysis", headers=reader).status_code == 429  # the same bucket
        assert http.get(f"/sessions/{sid}/file", headers=ADMIN).status_code == 200      # another token's
        assert http.get("/sessions", headers=reader).status_code == 200                 # listing is not heavy


def test_the_listing_has_a_bucket_of_its_own_per_token(tmp_path):
    with served(tmp_path / "sessions", read_token="reader") as (rec, _service, app, http):
        app.state.list_rate_limit = HeavyRateLimit(requests=5, per_s=3600.0)
        app.state.heavy_rate_limit = HeavyRateLimit(requests=1, per_s=3600.0)
        reader = {"Authorization": "Bearer reader"}
        for _ in range(5):
            assert http.get("/sessions", headers=reader).status_code == 200
        r = http.get("/sessions", headers=reader)
        assert r.status_code == 429 and r.json()["error"] == "too_many_requests"
        assert "session listings" in r.json()["message"] and int(r.headers["retry-after"]) >= 1
        assert http.get("/sessions", headers=ADMIN).status_code == 200   # another token's bucket
        # the heavy bucket is untouched by listings: its one request is still there
        sid = simulated_session(rec.sessions_dir, suit="lst", duration_s=1.5, calibrate_at_s=None).stem
        assert http.get(f"/sessions/{sid}/file", headers=reader).status_code == 200
