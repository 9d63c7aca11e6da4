"""Disk failures under a live, recording server: full disk, read-only folder, folder removed.

A real ``bodycap serve`` (HTTP API with an admin token, recording) and a real ``node sim`` suit
of 7 segments at 100 Hz.  The sessions folder is a small tmpfs (mounted by the test: needs root
and mount rights, else the test is skipped with the reason) or, for the removed folder, a plain
temporary folder.

It checks: the failure shows as a clear error in ``GET /api/v1/sessions`` (a ``failed`` session
with the OS reason) and ``POST /api/v1/sessions`` answers 507/503 with it while it lasts; the
live path is unaffected (frames keep coming, none missing); and — what the recorder does — no
new session starts by itself after a failure: recording resumes on an explicit ``POST
/sessions`` once space (or the folder) is back.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import urllib.error
import urllib.request
from pathlib import Path

import pytest

from pipeline_helpers import FrameCollector, client_session, free_port, spawn, stop, wait_until
from reliability_helpers import frame_figures, report

from tests.sessions.api_helpers import tmpfs as mounted_tmpfs

SUIT = "disk"
SEGMENTS = "pelvis,torso,head,thigh_l,shank_l,thigh_r,shank_r"
ADMIN = "reliability-admin-token"


def _call(url: str, method: str = "GET", body: dict | None = None):
    data = json.dumps(body).encode() if body is not None else None
    req = urllib.request.Request(url, data=data, method=method,
                                 headers={"Authorization": f"Bearer {ADMIN}", "Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=30) as r:
            return r.status, json.loads(r.read() or b"null")
    except urllib.error.HTTPError as err:
        return err.code, json.loads(err.read() or b"null")


@pytest.fixture(autouse=True)
def admin_token(monkeypatch):
    monkeypatch.setenv("BODYCAP_ADMIN_TOKEN", ADMIN)


class Served:
    def __init__(self, tmp: Path, sessions: Path):
        self.tmp = tmp
        self.sessions_dir = sessions
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        port = free_port()
        self.api = f"http://127.0.0.1:{port}/api/v1"
        self.server = spawn("serve", "--zenoh-listen", endpoint, "--http", f"127.0.0.1:{port}", "--suits", SUIT,
                            "--sessions", str(sessions), "--server-id", "disktest", log=tmp / "server.log")
        self.node = spawn("node", "sim", "--zenoh-connect", endpoint, "--suit", SUIT, "--segments", SEGMENTS,
                          "--motion", "walk", log=tmp / "node.log")
        self.session = client_session(endpoint)
        self.frames = FrameCollector(self.session, SUIT)

    def sessions(self) -> list[dict]:
        try:
            code, body = _call(self.api + "/sessions")
        except OSError:
            return []
        return body if code == 200 else []

    def failed(self) -> dict | None:
        return next((s for s in self.sessions() if s["state"] == "failed" and s.get("error")), None)

    def recording(self) -> dict | None:
        return next((s for s in self.sessions() if s["state"] == "recording"), None)

    def frames_keep_coming(self, n: int = 100) -> dict:
        """The next ``n`` frames arrive, none missing; their figures."""
        start = self.frames.latest()["seq"]
        end = self.frames.wait_for(lambda d: d["seq"] >= start + n, 20.0)
        assert end is not None, "the live path stopped:\n" + self.log()
        fig = frame_figures([(t, d) for t, d in self.frames.since(0.0) if start <= d["seq"] <= end[1]["seq"]], 100.0)
        assert fig["missing"] == 0, fig
        return fig

    def log(self) -> str:
        return (self.tmp / "server.log").read_text(errors="replace")[-3000:]

    def close(self) -> None:
        self.frames.close()
        self.session.close()
        stop(self.node)
        stop(self.server)


def _reason(error: str) -> str:
    """The OS reason of an error message (after the file name), else its start."""
    i = error.find(".mcap: ")
    return error[i + 7:i + 90] if i >= 0 else error[:90]


def _remount(point: Path, options: str) -> None:
    subprocess.run(["mount", "-o", f"remount,{options}", str(point)], check=True, capture_output=True)


@pytest.fixture
def tmpfs():
    """A 512 KiB tmpfs for the sessions (needs root and mount rights; skipped otherwise)."""
    with mounted_tmpfs("size=512k") as point:
        yield point


def _streaming(s: Served) -> None:
    assert wait_until(s.recording, 60.0, interval=0.2), "nothing records:\n" + s.log()
    assert s.frames.wait_for(lambda d: d["seq"] >= 1, 20.0) is not None, s.log()


def test_full_disk_is_an_error_the_live_path_keeps_going_and_recording_resumes_on_start(tmp_path, tmpfs):
    s = Served(tmp_path, tmpfs)
    try:
        _streaming(s)
        failed = wait_until(s.failed, 120.0, interval=0.3)
        assert failed is not None, f"the 512 KiB tmpfs never filled: {s.sessions()}\n{s.log()}"
        assert "No space left" in failed["error"], failed
        during = s.frames_keep_coming()
        code, body = _call(s.api + "/sessions", "POST", {"suit": SUIT})
        assert code == 507, (code, body)
        assert s.recording() is None, "a session records on a full disk"
        _remount(tmpfs, "size=64m")  # space returns
        assert s.recording() is None, "recording resumed by itself"  # the recorder waits for an explicit start
        code, body = _call(s.api + "/sessions", "POST", {"suit": SUIT})
        assert code == 201, (code, body)
        grown = wait_until(lambda: next((x for x in s.sessions() if x["id"] == body["id"]
                                         and x["raw_samples"] > 0), None), 30.0, interval=0.2)
        assert grown is not None, s.sessions()
        report("disk_full", error=_reason(failed["error"]), post_while_full=507, frames_during=during["received"],
               frames_missing=during["missing"], resumed_after_start=True, new_session=body["id"])
    finally:
        s.close()


def test_read_only_folder_is_an_error_and_the_live_path_keeps_going(tmp_path, tmpfs):
    _remount(tmpfs, "ro")  # before the server starts: a folder it can read but not write
    s = Served(tmp_path, tmpfs)
    try:
        assert s.frames.wait_for(lambda d: d["seq"] >= 1, 30.0) is not None, s.log()
        failed = wait_until(s.failed, 30.0, interval=0.2)  # the automatic start fails, and says so
        assert failed is not None and "Read-only" in failed["error"], f"{s.sessions()}\n{s.log()}"
        code, body = _call(s.api + "/sessions", "POST", {"suit": SUIT})
        assert code in (503, 507), (code, body)
        assert "Read-only file system" in body["message"], body
        during = s.frames_keep_coming()
        _remount(tmpfs, "rw")
        code_after, again = _call(s.api + "/sessions", "POST", {"suit": SUIT})
        assert code_after == 201, (code_after, again)
        report("read_only", post_answer=f"{code} {body['error']}", error=_reason(failed["error"]),
               frames_during=during["received"], frames_missing=during["missing"], post_after_rw=code_after)
    finally:
        s.close()


def test_folder_removed_while_recording_is_an_error_and_the_live_path_keeps_going(tmp_path):
    folder = tmp_path / "sessions"
    s = Served(tmp_path, folder)
    try:
        _streaming(s)
        shutil.rmtree(folder)
        failed = wait_until(s.failed, 30.0, interval=0.2)
        assert failed is not None, f"the removal is not reported: {s.sessions()}\n{s.log()}"
        during = s.frames_keep_coming()
        code, body = _call(s.api + "/sessions", "POST", {"suit": SUIT})
        report("folder_removed", error=_reason(failed["error"]), frames_during=during["received"],
               frames_missing=during["missing"], post_after=code,
               new_file=bool(code == 201 and list(folder.glob("*.mcap"))))
        assert code in (201, 503, 507), (code, body)
        if code == 201:
            assert wait_until(lambda: list(folder.glob(f"{SUIT}_*.mcap")), 10.0), "201 but no file"
        folder.mkdir(exist_ok=True)  # the folder is back: an explicit start records again
        code, body = _call(s.api + "/sessions", "POST", {"suit": SUIT})
        assert code == 201, (code, body)
        assert wait_until(lambda: list(folder.glob(f"{SUIT}_*.mcap")), 10.0), "201 but no file"
    finally:
        s.close()
