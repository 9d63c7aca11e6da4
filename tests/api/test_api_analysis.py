"""``GET /api/v1/sessions/{id}/analysis`` has a response model, and real analyses fit it.

Two real session files are analysed by ``server.offline.analyze.summary``: one with raw samples
only (joint angles reprocessed) and one with recorded skeleton frames; each summary must
validate against :class:`server.schemas.SessionAnalysis` with no field the model leaves out.
"""

from __future__ import annotations

import time

from api_synthetic import SyntheticView

from api import create_app
from server.offline import analyze
from server.protocol import wire
from server.schemas import JointAngleRange, SegmentDataQuality, SessionAnalysis
from server.session.recorder import Recorder
from tests.sessions.helpers import make_payload, simulated_session


def _fits_exactly(summary: dict) -> SessionAnalysis:
    model = SessionAnalysis.model_validate(summary)
    assert set(summary) == set(SessionAnalysis.model_fields)
    for joint in summary["joints"]:
        assert set(joint) == set(JointAngleRange.model_fields)
    for segment in summary["segments"]:
        assert set(segment) == set(SegmentDataQuality.model_fields)
    assert model.model_dump() == summary  # nothing coerced or dropped
    return model


def test_a_reprocessed_analysis_validates_against_the_model(tmp_path):
    path = simulated_session(tmp_path, suit="ana", duration_s=4.0, calibrate_at_s=2.5)
    model = _fits_exactly(analyze.summary(path))
    assert model.source == "reprocessed" and model.suit == "ana"
    assert model.joints and len(model.segments) == 15


def test_an_analysis_of_recorded_frames_validates_against_the_model(tmp_path):
    frames = SyntheticView(suits=("rec",), segments=("pelvis", "thigh_l", "shank_l"))
    frames.calibrate("rec", "n-pose")  # frames mark the segments ok: joint angles are kept
    t0 = time.time()
    with Recorder(tmp_path, idle_timeout_s=600) as rec:
        for k in range(40):
            payload = make_payload(0, 10 * k, 10)
            rec.raw("rec", "pelvis", payload, wire.decode_batch(payload), int((t0 + 0.1 * k) * 1e9))
            frame = frames.make_frame("rec", k, t0 + 0.1 * k)
            rec.frame(frame, frame.model_dump_json().encode())
    path = next(tmp_path.glob("rec_*.mcap"))
    model = _fits_exactly(analyze.summary(path))
    assert model.source == "recorded frames" and model.complete_file
    assert any(j.joint == "knee_l" and j.range_of_motion_deg > 0 for j in model.joints)
    assert [s.segment for s in model.segments] == ["pelvis"]


def test_the_openapi_documents_the_analysis_answer():
    schema = create_app(SyntheticView()).openapi()
    answer = schema["paths"]["/api/v1/sessions/{session_id}/analysis"]["get"]["responses"]["200"]
    assert answer["content"]["application/json"]["schema"] == {"$ref": "#/components/schemas/SessionAnalysis"}
    assert {"joints", "segments", "source"} <= set(schema["components"]["schemas"]["SessionAnalysis"]["properties"])
