"""The synthetic runtime view of the API tests is held to the real runtime.

``api_synthetic.SyntheticView`` stands in for ``server.live.runtime.Runtime`` in the API tests;
what those tests prove holds for the server only while both answer alike.  Checked here against
a real ``Runtime`` (no zenoh session: one raw batch handed to its ingest makes a suit appear):
the ``server.interface.RuntimeView`` methods and their parameters, the refusals (unknown suit,
unknown preset, a height outside the one range, calibration) and the bounds.
"""

from __future__ import annotations

import inspect
import math
import time

import numpy as np
import pytest
from api_synthetic import SyntheticView

import skeleton
from server.interface import CalibrationRefused, RuntimeView, TooManyMarkers, UnknownSegment, UnknownSuit
from server.live.runtime import Runtime, RuntimeConfig
from server.protocol import keys, wire
from server.schemas import MAX_HEIGHT_M, MIN_HEIGHT_M, CalibrationReport, Directory, SuitStatus
from tests.pipeline_helpers import wait_until

SUIT = "s1"

PROTOCOL_METHODS = sorted(name for name, member in vars(RuntimeView).items()
                          if inspect.isfunction(member) and not name.startswith("_"))


def _wait_until(predicate, timeout_s: float = 5.0):
    return wait_until(predicate, timeout_s, 0.02)


@pytest.fixture
def runtime():
    rt = Runtime(None, RuntimeConfig()).start()
    payload = wire.encode_batch(1, 0, np.array([1_000], dtype=np.int64), np.zeros((1, 3)),
                                np.array([[0.0, 0.0, 9.81]]), None)
    assert rt.ingest.handle_payload(keys.imu(SUIT, "pelvis"), payload, time.time())
    assert _wait_until(lambda: rt.suits()), "the runtime did not take the batch"
    yield rt
    rt.close()


@pytest.fixture
def synthetic():
    return SyntheticView(suits=(SUIT,))  # not started: the refusals need no frames


@pytest.fixture(params=["runtime", "synthetic"])
def view(request):
    return request.getfixturevalue(request.param)


MAGCAL_DOC = {"clock_id": 1, "calibration": {"offset_ut": [10.0, -5.0, 2.0],
                                             "matrix": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
                                             "field_norm_ut": 48.0}}


def _parameters(method) -> list[tuple]:
    return [(p.name, p.kind, p.default) for p in inspect.signature(method).parameters.values()]


def test_the_protocol_is_what_the_api_uses():
    assert PROTOCOL_METHODS == ["add_frame_listener", "body", "body_lengths", "calibrate", "clear_magcal",
                                "directory", "fit_magcal", "latest_frame", "magcal", "mark", "metrics",
                                "set_body", "set_magcal", "suit", "suits"]


@pytest.mark.parametrize("name", PROTOCOL_METHODS)
def test_both_views_have_each_protocol_method_with_its_parameters(name):
    expected = _parameters(getattr(RuntimeView, name))
    assert _parameters(getattr(Runtime, name)) == expected, f"Runtime.{name}"
    assert _parameters(getattr(SyntheticView, name)) == expected, f"SyntheticView.{name}"


@pytest.mark.parametrize("call", [
    lambda v: v.suit("nosuch"),
    lambda v: v.latest_frame("nosuch"),
    lambda v: v.body("nosuch"),
    lambda v: v.set_body("nosuch", "full_body", 1.7),
    lambda v: v.set_body("nosuch", "octopus", 1.7),
    lambda v: v.calibrate("nosuch", "n-pose"),
    lambda v: v.mark("nosuch", "jump"),
    lambda v: v.magcal("nosuch", "pelvis"),
    lambda v: v.set_magcal("nosuch", "pelvis", MAGCAL_DOC),
    lambda v: v.fit_magcal("nosuch", "pelvis", 10.0),
], ids=["suit", "latest_frame", "body", "set_body", "set_body-bad-preset", "calibrate", "mark", "magcal",
        "set_magcal", "fit_magcal"])
def test_an_unknown_suit_is_refused_with_unknown_suit(view, call):
    with pytest.raises(UnknownSuit):
        call(view)


@pytest.mark.parametrize("height", [MIN_HEIGHT_M, 1.75, MAX_HEIGHT_M])
@pytest.mark.parametrize("preset", skeleton.PRESETS)
def test_every_preset_and_height_in_the_range_is_taken(view, preset, height):
    view.set_body(SUIT, preset, height)
    assert view.body(SUIT) == (preset, height)
    status = view.suit(SUIT)
    assert (status.body_model, status.height_m) == (preset, height)


@pytest.mark.parametrize("height", [MIN_HEIGHT_M - 1e-6, MAX_HEIGHT_M + 1e-6, 0.0, -1.75, math.nan, math.inf,
                                    "tall", None])
def test_a_height_outside_the_range_is_refused_with_value_error(view, height):
    before = view.body(SUIT)
    with pytest.raises(ValueError):
        view.set_body(SUIT, "full_body", height)
    assert view.body(SUIT) == before


def test_the_height_refusal_names_the_range(view):
    with pytest.raises(ValueError) as err:
        view.set_body(SUIT, "full_body", MAX_HEIGHT_M + 1)
    assert f"{MIN_HEIGHT_M:g}" in str(err.value) and f"{MAX_HEIGHT_M:g}" in str(err.value)


def test_an_unknown_preset_is_refused_with_value_error(view):
    before = view.body(SUIT)
    with pytest.raises(ValueError, match="octopus"):
        view.set_body(SUIT, "octopus", 1.7)
    assert view.body(SUIT) == before


@pytest.mark.parametrize("pose", ["lotus", "heading-reset"])
def test_an_unknown_pose_or_a_heading_reset_before_calibration_is_refused(view, pose):
    with pytest.raises(CalibrationRefused) as err:
        view.calibrate(SUIT, pose)
    assert str(err.value)  # the reason, for the 409 answer


def test_a_refused_calibration_is_calibration_refused(runtime, synthetic):
    # the real runtime refuses a suit that has not streamed for its calibration window; the
    # synthetic view refuses a T-pose: the API sees the same type either way
    with pytest.raises(CalibrationRefused):
        runtime.calibrate(SUIT, "n-pose")
    with pytest.raises(CalibrationRefused):
        synthetic.calibrate(SUIT, "t-pose")
    assert isinstance(synthetic.calibrate(SUIT, "n-pose"), CalibrationReport)
    assert isinstance(synthetic.calibrate(SUIT, "heading-reset"), CalibrationReport)


@pytest.mark.parametrize("label, time_offset_s", [("", 0.0), ("x" * 65, 0.0), ("a\nb", 0.0), ("late", -301.0),
                                                  ("early", 301.0), ("nan", math.nan)])
def test_a_bad_marker_is_refused_with_value_error(view, label, time_offset_s):
    with pytest.raises(ValueError):
        view.mark(SUIT, label, time.time() + time_offset_s)


def test_markers_are_echoed_and_a_flood_is_too_many_markers(view):
    t = time.time() - 2.0
    event = view.mark(SUIT, "jump", t)
    assert event == {"suit": SUIT, "kind": "marker", "time": t, "data": {"label": "jump", "source": "api"}}
    assert view.mark(SUIT, "now")["time"] >= t
    with pytest.raises(TooManyMarkers) as err:
        for _ in range(1000):  # far more than a second's allowance, however slow the machine
            view.mark(SUIT, "flood")
    assert 0 < err.value.retry_after_s <= 1.0


def test_reads_answer_the_published_models(view):
    suits = view.suits()
    assert [s.suit for s in suits] == [SUIT] and all(isinstance(s, SuitStatus) for s in suits)
    assert isinstance(view.suit(SUIT), SuitStatus) and view.suit(SUIT).suit == SUIT
    frame = view.latest_frame(SUIT)
    assert frame is None or frame.suit == SUIT
    preset, height = view.body(SUIT)
    assert preset in skeleton.PRESETS and MIN_HEIGHT_M <= height <= MAX_HEIGHT_M
    for name, value in view.metrics().items():
        assert isinstance(name, str)
        values = value.values() if isinstance(value, dict) else [value]
        assert all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values), name


def test_a_frame_listener_is_removed_by_the_function_it_returns(view):
    remove = view.add_frame_listener(lambda frame, data: None)
    assert callable(remove)
    remove()
    remove()  # removing twice is harmless


def test_the_directory_names_this_server_and_lists_its_suits_as_owned(view):
    directory = view.directory()
    assert isinstance(directory, Directory)
    me = [s for s in directory.servers if s.this]
    assert len(me) == 1 and me[0].server_id == directory.server_id and SUIT in me[0].suits
    entry = {d.suit: d for d in directory.suits}[SUIT]
    assert (entry.state, entry.owner) == ("owned", directory.server_id)
    assert view.suit(SUIT).server_id == directory.server_id


def test_a_magnetometer_calibration_is_installed_shown_and_removed(view):
    assert view.magcal(SUIT, "pelvis") is None
    shown = view.set_magcal(SUIT, "pelvis", MAGCAL_DOC)
    assert shown["segment"] == "pelvis" and shown["state"] == "applied" and shown["clock_id"] == 1
    assert shown["calibration"]["offset_ut"] == [10.0, -5.0, 2.0]
    assert view.magcal(SUIT, "pelvis")["clock_id"] == 1
    assert view.clear_magcal(SUIT, "pelvis") is True
    assert view.clear_magcal(SUIT, "pelvis") is False and view.magcal(SUIT, "pelvis") is None


@pytest.mark.parametrize("document, reason", [
    ({"clock_id": 7, "calibration": MAGCAL_DOC["calibration"]}, "clock id 7"),
    ({"clock_id": 1, "calibration": {**MAGCAL_DOC["calibration"], "field_norm_ut": 500.0}}, "field norm"),
    ({"clock_id": 1, "calibration": {**MAGCAL_DOC["calibration"], "matrix": [[1, 0, 0], [0, 1, 0]]}}, "matrix"),
    ({"clock_id": 1}, "calibration"),
], ids=["other-clock-id", "field-norm", "matrix-shape", "no-calibration"])
def test_a_bad_magnetometer_calibration_is_refused_with_value_error_and_nothing_stored(view, document, reason):
    with pytest.raises(ValueError, match=reason):
        view.set_magcal(SUIT, "pelvis", document)
    assert view.magcal(SUIT, "pelvis") is None


def test_magnetometer_calibration_of_an_unknown_segment_or_a_fit_without_samples_is_refused(view):
    with pytest.raises(UnknownSegment):
        view.set_magcal(SUIT, "tentacle", MAGCAL_DOC)
    with pytest.raises(UnknownSegment):
        view.magcal(SUIT, "tentacle")
    with pytest.raises(ValueError, match="samples"):
        view.fit_magcal(SUIT, "pelvis", 10.0)
    assert view.magcal(SUIT, "pelvis") is None
