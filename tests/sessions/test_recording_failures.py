"""A session that cannot be recorded is an error that says why, and stays visible.

``POST /api/v1/sessions`` creates the session file before it answers: a missing or read-only
folder answers 503 ``recording_failed`` and a full disk 507 ``insufficient_storage``, each with
the OS reason; the failed session stays in the list and the recorder's status holds the error
until a start succeeds.  A suit the runtime does not know is 404 and creates nothing.
"""

from __future__ import annotations

import errno
import os
import shutil
import time


from server.protocol import wire
from tests.sessions.api_helpers import ADMIN, served, tmpfs
from tests.sessions.helpers import SEGMENTS15, make_payload, wait_for


def _failed_and_listed(rec, http, answer, reason: str) -> str:
    body = answer.json()
    assert reason in body["message"], body
    listed = http.get("/sessions").json()
    (failed,) = [s for s in listed if s["state"] == "failed"]
    assert reason in failed["error"] and failed["suit"] == "s1"
    one = http.get(f"/sessions/{failed['id']}")
    assert one.status_code == 200 and one.json()["state"] == "failed"
    assert reason in rec.status()["error"] and rec.recording_status()["ok"] is False
    return failed["id"]


def test_a_removed_sessions_folder_answers_503_with_the_reason_and_recovers(tmp_path):
    with served(tmp_path / "sessions") as (rec, _service, _app, http):
        shutil.rmtree(rec.sessions_dir)
        r = http.post("/sessions", json={"suit": "s1"}, headers=ADMIN)
        assert r.status_code == 503 and r.json()["error"] == "recording_failed", r.text
        sid = _failed_and_listed(rec, http, r, os.strerror(errno.ENOENT))
        assert not rec.sessions_dir.exists()  # nothing was created behind the user's back

        rec.sessions_dir.mkdir()
        r = http.post("/sessions", json={"suit": "s1"}, headers=ADMIN)
        assert r.status_code == 201 and r.json()["state"] == "recording"
        assert rec.status()["error"] is None
        assert (rec.sessions_dir / f"{r.json()['id']}.mcap").is_file()
        assert http.delete(f"/sessions/{sid}", headers=ADMIN).status_code == 204  # the failed one can go
        assert sid not in [s["id"] for s in http.get("/sessions").json()]


def test_a_read_only_sessions_folder_answers_503_with_the_reason(tmp_path):
    if os.geteuid() != 0:
        folder = tmp_path / "ro"
        folder.mkdir()
        folder.chmod(0o555)
        reason = os.strerror(errno.EACCES)
        ctx = None
    else:  # root ignores permissions: a read-only mount
        ctx = tmpfs("ro,size=64k")
        folder = ctx.__enter__()
        reason = os.strerror(errno.EROFS)
    try:
        with served(folder) as (rec, _service, _app, http):
            r = http.post("/sessions", json={"suit": "s1", "labels": {"subject": "ann"}}, headers=ADMIN)
            assert r.status_code == 503, r.text
            _failed_and_listed(rec, http, r, reason)
            assert list(folder.iterdir()) == []
    finally:
        if ctx is not None:
            ctx.__exit__(None, None, None)


def test_a_full_disk_answers_507_with_the_reason(tmp_path):
    with tmpfs("size=64k") as folder:
        with open(folder / "filler", "wb", buffering=0) as f:  # fill the disk to the last block
            try:
                while True:
                    f.write(b"\0" * 4096)
            except OSError as exc:
                assert exc.errno == errno.ENOSPC
        with served(folder) as (rec, _service, _app, http):
            r = http.post("/sessions", json={"suit": "s1"}, headers=ADMIN)
            assert r.status_code == 507 and r.json()["error"] == "insufficient_storage", r.text
            _failed_and_listed(rec, http, r, os.strerror(errno.ENOSPC))


def test_a_disk_that_fills_while_recording_lists_the_disk_error_not_truncated(tmp_path):
    with tmpfs("size=192k") as folder:
        with served(folder, min_stream_s=0) as (rec, _service, _app, http):
            seq, deadline = 0, time.monotonic() + 20
            while rec.status()["error"] is None and time.monotonic() < deadline:
                for i, seg in enumerate(SEGMENTS15):
                    p = make_payload(i, seq, 10)
                    rec.raw("s1", seg, p, wire.decode_batch(p), time.time_ns())
                seq += 10
                time.sleep(0.002)  # pacing: let the writer fill the disk gradually
            assert rec.status()["error"], "the tmpfs never filled"
            (info,) = http.get("/sessions").json()
            assert info["state"] == "failed" and os.strerror(errno.ENOSPC) in info["error"]
            assert http.get(f"/sessions/{info['id']}").json()["state"] == "failed"


def test_starting_a_session_for_an_unknown_suit_is_404_and_creates_nothing(tmp_path):
    with served(tmp_path / "sessions") as (rec, _service, _app, http):
        r = http.post("/sessions", json={"suit": "nobody"}, headers=ADMIN)
        assert r.status_code == 404 and r.json()["error"] == "unknown_suit"
        assert list(rec.sessions_dir.iterdir()) == []
        assert http.get("/sessions").json() == []


def test_the_number_of_suits_recording_at_once_is_capped_for_explicit_starts(tmp_path):
    with served(tmp_path / "sessions", max_recording_suits=1) as (rec, _service, _app, http):
        assert http.post("/sessions", json={"suit": "s1"}, headers=ADMIN).status_code == 201
        r = http.post("/sessions", json={"suit": "s2"}, headers=ADMIN)
        assert r.status_code == 503 and r.json()["error"] == "recording_capacity", r.text
        again = http.post("/sessions", json={"suit": "s1"}, headers=ADMIN)  # the same suit: a new session
        assert again.status_code == 201
        assert wait_for(lambda: len(rec.status()["active"]) == 1)
