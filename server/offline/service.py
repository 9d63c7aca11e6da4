"""The sessions the API serves: a session store plus the analyses and exports of its files.

:class:`RecordedSessions` implements ``server.interface.SessionService`` over any
``SessionStore`` (the live recorder): listing, labels, start/stop and delete go to the store;
``session_analysis`` and ``session_export`` run the offline tools on the file the store names,
exports cached beside the sessions (``<sessions>/.exports/``) until the session file changes.
"""

from __future__ import annotations

import os
from pathlib import Path

from server.interface import SessionInfo, SessionLabels, SessionStore


class RecordedSessions:
    """``SessionService`` = a ``SessionStore`` + analyses and exports of its sessions."""

    def __init__(self, store: SessionStore, sessions_dir: str | os.PathLike):
        self.store = store
        self.sessions_dir = Path(sessions_dir)

    # --- the store's own operations ---------------------------------------------------------
    def list_sessions(self) -> list[SessionInfo]:
        return self.store.list_sessions()

    def get_session(self, session_id: str) -> SessionInfo:
        return self.store.get_session(session_id)

    def label_session(self, session_id: str, labels: SessionLabels) -> SessionInfo:
        return self.store.label_session(session_id, labels)

    def start_session(self, suit: str, labels: SessionLabels | None = None) -> SessionInfo:
        return self.store.start_session(suit, labels)

    def stop_session(self, session_id: str) -> SessionInfo:
        return self.store.stop_session(session_id)

    def delete_session(self, session_id: str) -> None:
        self.store.delete_session(session_id)

    def session_path(self, session_id: str) -> Path:
        return self.store.session_path(session_id)

    def recording_status(self) -> dict:
        return self.store.recording_status()

    # --- offline tools on a session's file --------------------------------------------------
    def session_analysis(self, session_id: str) -> dict:
        from server.offline import analyze

        return analyze.summary(self.session_path(session_id))

    def session_export(self, session_id: str, fmt: str) -> Path:
        from server.offline.export import FORMATS, export

        if fmt not in FORMATS:
            raise ValueError(f"unknown export format {fmt!r}: choose {', '.join(FORMATS)}")
        path = self.session_path(session_id)
        cache = self.sessions_dir / ".exports"
        cache.mkdir(exist_ok=True)
        out = cache / f"{path.stem}.{fmt}"
        if out.exists() and out.stat().st_mtime_ns >= path.stat().st_mtime_ns:
            return out
        tmp = cache / f".{path.stem}.{fmt}.tmp"
        export(path, fmt, tmp)
        os.replace(tmp, out)
        return out
