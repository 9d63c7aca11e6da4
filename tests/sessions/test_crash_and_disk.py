"""Crash safety: SIGKILL loses at most about the recorder's flush interval, recover rebuilds a valid indexed file, and a
full disk stops recording loudly without touching the callers or what was already written."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from server.session import rawpack
from server.session import reader as session_reader
from server.session import store as sessions
from server.protocol import wire
from server.session.recorder import Recorder

from tests.sessions.api_helpers import tmpfs
from tests.sessions.helpers import SEGMENTS15, make_payload, wait_for

REPO = Path(__file__).resolve().parents[2]

CHILD = r"""
import sys, time
from server.protocol import wire
from server.session.recorder import Recorder
from tests.sessions.helpers import SEGMENTS15, make_payload
rec = Recorder(sys.argv[1])  # flush_interval_s: its default
seq, k, t0 = 0, 0, time.monotonic()
while True:
    for i, seg in enumerate(SEGMENTS15):
        p = make_payload(i, seq, 10)
        rec.raw("crash", seg, p, wire.decode_batch(p), time.time_ns())
    seq += 10
    k += 1
    print(seq, flush=True)
    time.sleep(max(0.0, t0 + k * 0.1 - time.monotonic()))  # pacing: a 100 Hz suit, 10 samples a batch
"""


def _recorded_seqs(path: Path) -> dict[str, list[int]]:
    out: dict[str, list[int]] = {}
    for topic, msg in session_reader.iter_messages(path, prefixes=("/raw/",)):
        b = wire.decode_batch(msg.data)
        out.setdefault(topic[5:], []).extend(range(b.seq, b.seq + len(b)))
    return out


def _killed_session(tmp_path: Path) -> tuple[Path, int]:
    """Run a recording child at 15 × 100 Hz for 3.5 s of data, SIGKILL it; (its file, samples submitted)."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    child = subprocess.Popen([sys.executable, "-c", CHILD, str(tmp_path)], cwd=REPO, env=env,
                             stdout=subprocess.PIPE, text=True)
    try:
        for line in child.stdout:  # one line per 0.1 s batch: 35 lines are 3.5 s of data
            if int(line) >= 350:
                break
        child.send_signal(signal.SIGKILL)
        rest = child.stdout.read().split()
        child.wait(10)
    finally:
        if child.poll() is None:
            child.kill()
    submitted = int(rest[-1]) if rest else int(line)
    files = list(tmp_path.glob("crash_*.mcap"))
    assert len(files) == 1, files
    return files[0], submitted


def test_sigkill_loses_at_most_about_the_flush_interval_and_recover_makes_a_valid_indexed_file(tmp_path):
    path, submitted = _killed_session(tmp_path)
    assert not session_reader.is_complete(path)
    listed = sessions.list_sessions(tmp_path)
    assert [(i.id, i.state) for i in listed] == [(path.stem, "truncated")]

    seqs = _recorded_seqs(path)
    assert set(seqs) == set(SEGMENTS15)
    for seg, got in seqs.items():
        assert got == list(range(len(got))), f"{seg}: recorded samples are not a contiguous prefix"
        lost_s = (submitted - len(got)) / 100.0
        # the flush interval (0.2 s) + one 0.1 s batch, with room for a busy machine
        assert lost_s <= 0.8, f"{seg}: lost {lost_s:.2f} s of data"

    report = sessions.recover(path)
    out = Path(report.output)
    assert out.name == f"{path.stem}.recovered.mcap"
    assert not report.source_complete and report.messages > 0
    with open(out, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes, "recovered file has no index"
        assert summary.statistics.message_count == report.messages
        n_raw = sum(len(rawpack.unpack(m.data, m.log_time)) for _, _, m in reader.iter_messages(topics=["/raw/pelvis"]))
        assert {m.name for m in reader.iter_metadata()} >= {"bodycap.session", "bodycap.labels"}
    assert n_raw * 10 == len(seqs["pelvis"])
    assert _recorded_seqs(out) == seqs
    info = sessions.read_session_info(out)
    assert info.state == "finished" and info.raw_samples == sum(len(v) for v in seqs.values())


def test_recover_refuses_to_overwrite_and_rejects_non_mcap(tmp_path):
    bogus = tmp_path / "x.mcap"
    bogus.write_bytes(b"not an mcap file at all")
    with pytest.raises(ValueError, match="no readable MCAP record"):
        sessions.recover(bogus)
    assert not (tmp_path / "x.recovered.mcap").exists()
    (tmp_path / "x.recovered.mcap").write_bytes(b"")
    with pytest.raises(FileExistsError):
        sessions.recover(bogus)


@pytest.fixture
def small_tmpfs():
    """A 192 KiB tmpfs (needs root and mount rights); skipped with the reason otherwise."""
    with tmpfs("size=192k") as mount_point:
        yield mount_point


def test_disk_full_stops_recording_with_a_clear_error_and_keeps_what_was_written(small_tmpfs, tmp_path):
    rec = Recorder(small_tmpfs, flush_interval_s=0.05)
    try:
        seq = 0
        deadline = time.monotonic() + 20
        while rec.status()["error"] is None and time.monotonic() < deadline:
            for i, seg in enumerate(SEGMENTS15):
                p = make_payload(i, seq, 10)
                b = wire.decode_batch(p)
                rec.raw("full", seg, p, b, time.time_ns())  # never raises, full disk or not
            seq += 10
            time.sleep(0.002)  # pacing: let the writer fill the disk gradually
        st = rec.status()
        assert st["error"] is not None, "the tmpfs never filled"
        assert "No space left on device" in st["error"] and "recording stopped" in st["error"]
        assert st["recording"] is False and rec.recording_status()["ok"] is False
        sid = next(iter(sessions.list_sessions(small_tmpfs))).id
        info = rec.get_session(sid)
        assert info.state == "failed" and "No space left" in info.error
        # callers keep calling; nothing raises, the data is counted as not recorded
        p = make_payload(0, seq, 10)
        rec.raw("full", "pelvis", p, wire.decode_batch(p), time.time_ns())
        assert wait_for(lambda: rec.status()["not_recorded"] >= 1)
    finally:
        rec.close()
    path = next(small_tmpfs.glob("full_*.mcap"))
    report = sessions.recover(path, tmp_path / "rescued.mcap")
    seqs = _recorded_seqs(tmp_path / "rescued.mcap")
    assert report.messages > 0 and seqs
    for seg, got in seqs.items():
        assert got == list(range(len(got)))
    assert max(len(v) for v in seqs.values()) >= 50


def test_a_session_file_removed_while_recording_is_reported_not_silently_lost(tmp_path):
    rec = Recorder(tmp_path / "s", flush_interval_s=0.05, min_stream_s=0)
    try:
        p = make_payload(0, 0, 5)
        rec.raw("gone", "pelvis", p, wire.decode_batch(p), time.time_ns())
        path = wait_for(lambda: next((tmp_path / "s").glob("gone_*.mcap"), None))
        path.unlink()
        assert wait_for(lambda: rec.status()["error"])
        assert "removed while recording" in rec.status()["error"]
        p = make_payload(0, 5, 5)
        rec.raw("gone", "pelvis", p, wire.decode_batch(p), time.time_ns())  # never raises
    finally:
        rec.close()
