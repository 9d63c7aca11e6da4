"""Regressions: sequence numbers ≥ 2⁶³ with a dropped non-finite sample are recorded; errors of
items the recorder cannot write are logged rate-limited; PATCH takes the shape POST takes."""

from __future__ import annotations

import logging
import time

import numpy as np
import pytest

from server.protocol import wire
from server.session.recorder import Recorder

from tests.sessions.api_helpers import ADMIN, served
from tests.sessions.helpers import decoded, feed, messages, wait_for


@pytest.mark.parametrize("seq, drop", [(2**63 + 5, True), (2**64 - 3, True), (2**64 - 3, False)])
def test_a_batch_with_a_huge_sequence_number_and_a_dropped_sample_is_recorded(tmp_path, seq, drop):
    gyr = np.zeros((5, 3))
    if drop:
        gyr[2, 1] = np.nan  # the decoder drops this sample; the others keep their own numbers
    payload = wire.encode_batch(7, seq, np.arange(5) * 10_000, gyr, np.ones((5, 3)) * [0, 0, 9.81])
    batch = wire.decode_batch(payload)
    assert batch.dropped == int(drop)
    with Recorder(tmp_path, min_stream_s=0) as rec:
        rec.raw("big", "pelvis", payload, batch, time.time_ns())
        assert wait_for(lambda: rec.status()["queue_depth"] == 0 and rec.list_sessions())
        assert wait_for(lambda: rec.list_sessions()[0].raw_samples == 5 - int(drop))
    assert rec.status()["bad_input"] == 0
    (path,) = tmp_path.glob("big_*.mcap")
    assert [m.data for _, m in messages(path)["/raw/pelvis"]] == [payload]
    want = [(seq + i) % 2**64 for i in ((0, 1, 3, 4) if drop else range(5))]
    if "/imu/pelvis" in messages(path):  # per-sample messages, when the layout writes them
        assert [d["seq"] for d in decoded(path, "/imu/pelvis")] == want


def test_errors_of_items_that_cannot_be_written_are_logged_rate_limited(tmp_path, caplog):
    caplog.set_level(logging.ERROR, logger="bodycap.recorder")
    with Recorder(tmp_path, min_stream_s=0, log_interval_s=60) as rec:
        feed(rec, "s1", ["pelvis"], batches=1)
        for _ in range(300):
            rec.raw("s1", "pelvis", b"junk", None, time.time_ns())  # no batch: cannot be written
        assert wait_for(lambda: rec.status()["bad_input"] == 300)
    lines = [r for r in caplog.records if r.name == "bodycap.recorder" and "could not write" in r.getMessage()]
    assert len(lines) == 1


def test_patch_takes_the_labels_shape_of_post_and_the_flat_one_and_refuses_unknown_fields(tmp_path):
    with served(tmp_path / "sessions") as (rec, _service, _app, http):
        sid = http.post("/sessions", json={"suit": "s1", "labels": {"subject": "ann"}}, headers=ADMIN).json()["id"]
        r = http.patch(f"/sessions/{sid}", json={"labels": {"trial": "t1", "notes": "windy"}}, headers=ADMIN)
        assert r.status_code == 200, r.text
        assert r.json()["labels"] == {"subject": "ann", "trial": "t1", "notes": "windy"}
        r = http.patch(f"/sessions/{sid}", json={"trial": "t2"}, headers=ADMIN)  # flat, documented too
        assert r.status_code == 200 and r.json()["labels"]["trial"] == "t2"
        for bad in ({"labelz": {"trial": "x"}}, {"labels": {"subjekt": "x"}}, {"colour": "red"},
                    {"labels": {"trial": "x"}, "subject": "y"}, {"labels": "x"}):
            r = http.patch(f"/sessions/{sid}", json=bad, headers=ADMIN)
            assert r.status_code == 422, (bad, r.text)
        assert http.get(f"/sessions/{sid}").json()["labels"] == {"subject": "ann", "trial": "t2", "notes": "windy"}
