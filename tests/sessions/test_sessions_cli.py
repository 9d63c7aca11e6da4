"""``bodycap sessions list|recover`` on a real sessions directory."""

from __future__ import annotations

import argparse
import json

from server.commands import sessions as sessions_cmd
from server.interface import SessionLabels
from server.session.recorder import Recorder

from tests.sessions.helpers import feed, wait_for


def _cli(*argv: str) -> int:
    parser = argparse.ArgumentParser()
    sessions_cmd.register(parser.add_subparsers())
    args = parser.parse_args(argv)
    return args.func(args)


def test_list_shows_sessions_with_state_samples_and_labels(tmp_path, capsys):
    with Recorder(tmp_path, min_stream_s=0) as rec:
        feed(rec, "s1", ["pelvis", "torso"], batches=3)
        sid = wait_for(lambda: rec.list_sessions())[0].id
        rec.label_session(sid, SessionLabels(subject="alice"))
    assert _cli("sessions", "list", "--sessions", str(tmp_path)) == 0
    out = capsys.readouterr().out
    assert sid in out and "finished" in out and "subject=alice" in out and " 30 " in out
    assert _cli("sessions", "list", "--sessions", str(tmp_path), "--json") == 0
    (info,) = json.loads(capsys.readouterr().out)
    assert info["id"] == sid and info["raw_samples"] == 30 and info["segments"] == ["pelvis", "torso"]
    assert _cli("sessions", "list", "--sessions", str(tmp_path / "missing")) == 1


def test_recover_prints_what_it_kept_and_fails_clearly(tmp_path, capsys):
    with Recorder(tmp_path, min_stream_s=0) as rec:
        feed(rec, "s1", ["pelvis"], batches=4)
    path = next(tmp_path.glob("*.mcap"))
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size - 300])
    assert _cli("sessions", "recover", str(cut), "-o", str(tmp_path / "ok.mcap")) == 0
    out = capsys.readouterr().out
    assert "truncated" in out and "/raw/pelvis" in out
    assert _cli("sessions", "recover", str(cut), "-o", str(tmp_path / "ok.mcap")) == 1
    assert "exists" in capsys.readouterr().err
    assert _cli("sessions", "recover", str(tmp_path / "none.mcap")) == 1
