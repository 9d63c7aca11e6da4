"""Shared parts of the sessions API tests: a runtime view with known suits, a served app."""

from __future__ import annotations

import contextlib
import subprocess
import uuid
from pathlib import Path

import httpx
import pytest

from api import HttpServer, create_app
from server.interface import UnknownSuit
from server.offline.service import JobPool, RecordedSessions
from server.session.recorder import Recorder

ADMIN = {"Authorization": "Bearer admin-secret"}


class IdleRuntime:
    """A runtime view whose suits stream nothing (the sessions API only asks whether a suit exists)."""

    def __init__(self, known=("s1", "s2")):
        self.known = set(known)

    def suits(self):
        return []

    def suit(self, suit):
        if suit not in self.known:
            raise UnknownSuit(suit)
        return None

    def latest_frame(self, suit):
        raise UnknownSuit(suit)

    def add_frame_listener(self, listener):
        return lambda: None

    def calibrate(self, suit, pose):
        raise UnknownSuit(suit)

    def body(self, suit):
        raise UnknownSuit(suit)

    def set_body(self, suit, preset, height_m):
        raise UnknownSuit(suit)

    def metrics(self):
        return {}


@contextlib.contextmanager
def served(sessions_dir: Path, *, jobs: JobPool | None = None, read_token: str | None = None, **recorder_kw):
    """``(recorder, service, app, client)`` of a real recorder behind a real uvicorn server."""
    rec = Recorder(sessions_dir, **{"idle_timeout_s": 60, "flush_interval_s": 0.1, **recorder_kw})
    service = RecordedSessions(rec, rec.sessions_dir, jobs=jobs)
    app = create_app(IdleRuntime(), sessions=service, admin_token="admin-secret", read_token=read_token)
    server = HttpServer(app, "127.0.0.1", 0).start()
    try:
        with httpx.Client(base_url=f"{server.url}/api/v1", timeout=30) as client:
            yield rec, service, app, client
    finally:
        server.stop()
        service.jobs.close()
        rec.close()


@contextlib.contextmanager
def tmpfs(options: str):
    """A tmpfs mounted with ``options`` (needs root and mount rights); skips with the reason otherwise."""
    mount_point = Path("/tmp") / f"bodycap-tmpfs-{uuid.uuid4().hex[:8]}"
    mount_point.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(mount_point)],
                          capture_output=True, text=True)
    if done.returncode != 0:
        mount_point.rmdir()
        pytest.skip(f"cannot mount a tmpfs ({done.stderr.strip() or 'not root'})")
    try:
        yield mount_point
    finally:
        subprocess.run(["umount", "-l", str(mount_point)], check=False)
        mount_point.rmdir()
