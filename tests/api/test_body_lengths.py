"""``PUT``/``GET /api/v1/suits/{suit}/body`` with measured segment lengths, against the real
runtime (no zenoh session: raw batches handed to its ingest) behind a real uvicorn server; and
``bodycap serve --body FILE`` mapped onto the runtime's configuration."""

from __future__ import annotations

import argparse
import time

import httpx
import numpy as np
import pytest
from api_synthetic import SyntheticView

import skeleton
from server.live.runtime import Runtime, RuntimeConfig
from server.protocol import keys, wire
from server.schemas import MAX_LENGTH_M, MAX_LENGTHS, MIN_LENGTH_M
from tests.pipeline_helpers import wait_until

SUIT = "s1"
LEG = ("pelvis", "thigh_l", "shank_l", "foot_l")
URL = "/api/v1/suits/{}/body"


def _wait_until(predicate, timeout_s: float = 10.0):
    return wait_until(predicate, timeout_s, 0.02)


class Feeder:
    """Hands raw batches of a few segments of suits to a runtime's ingest, at rest, node clocks
    running from 1 s; each call sends the next batch of every segment."""

    def __init__(self, rt: Runtime):
        self.rt = rt
        self.seq: dict[tuple[str, str], int] = {}

    def send(self, suit: str, segments=LEG, n: int = 10) -> None:
        for i, seg in enumerate(segments):
            seq = self.seq.get((suit, seg), 0)
            t_us = (1_000_000 + np.arange(seq, seq + n) * 10_000).astype(np.int64)
            payload = wire.encode_batch(50 + i, seq, t_us, np.zeros((n, 3)), np.tile([0.0, 0.0, 9.81], (n, 1)),
                                        np.tile([0.0, 20.0, -40.0], (n, 1)))
            assert self.rt.ingest.handle_payload(keys.imu(suit, seg), payload, time.time())
            self.seq[(suit, seg)] = seq + n


@pytest.fixture
def runtime():
    rt = Runtime(None, RuntimeConfig()).start()
    feeder = Feeder(rt)
    feeder.send(SUIT)
    assert _wait_until(lambda: rt.suits()), "the runtime did not take the batch"
    rt.feeder = feeder
    yield rt
    rt.close()


@pytest.fixture
def api(runtime, serve):
    return serve(runtime, demo=True).url


def _put(url, suit=SUIT, **body):
    return httpx.put(url + URL.format(suit), json=body, timeout=10)


def _get(url, suit=SUIT):
    r = httpx.get(url + URL.format(suit), timeout=10)
    assert r.status_code == 200, r.text
    return r.json()


def test_measured_lengths_override_the_height_scaled_ones_and_get_says_which(api):
    r = _put(api, preset="full_body", height_m=1.80, lengths={"thigh_l": 0.47, "shank_l": 0.41})
    assert r.status_code == 200, r.text
    body = _get(api)
    assert r.json() == body
    preset = skeleton.load_preset("full_body", 1.80)
    assert (body["preset"], body["height_m"]) == ("full_body", 1.80)
    assert list(body["lengths"]) == list(preset.names)  # every segment, model order
    assert body["measured"] == ["thigh_l", "shank_l"]
    for name, length in body["lengths"].items():
        expected = {"thigh_l": 0.47, "shank_l": 0.41}.get(name, preset.segment(name).length)
        assert length == pytest.approx(expected), name


def test_lengths_stay_across_a_new_height_and_go_with_an_empty_table_or_another_preset(api):
    assert _put(api, preset="full_body", height_m=1.80, lengths={"thigh_l": 0.47}).status_code == 200
    assert _put(api, preset="full_body", height_m=1.60).status_code == 200  # lengths left out: kept
    body = _get(api)
    assert body["measured"] == ["thigh_l"] and body["lengths"]["thigh_l"] == pytest.approx(0.47)
    assert body["lengths"]["thigh_r"] == pytest.approx(0.245 * 1.60)
    assert _put(api, preset="full_body", height_m=1.60, lengths={}).status_code == 200
    assert _get(api)["measured"] == []
    assert _put(api, preset="full_body", height_m=1.60, lengths={"torso": 0.5}).status_code == 200
    assert _put(api, preset="lower_body", height_m=1.60).status_code == 200
    body = _get(api)
    assert body["measured"] == [] and "torso" not in body["lengths"]


@pytest.mark.parametrize("lengths, named", [
    ({"tentacle": 0.3}, "tentacle"),
    ({"head": 0.3}, "head"),  # a segment of another preset than the one asked for (lower_body)
    ({"thigh_l": MIN_LENGTH_M / 2}, "thigh_l"),
    ({"thigh_l": MAX_LENGTH_M * 2}, "thigh_l"),
    ({"thigh_l": "long"}, "thigh_l"),
    ({"Thigh L": 0.4}, "Thigh L"),
])
def test_a_bad_length_is_422_naming_the_segment(api, lengths, named):
    before = _get(api)
    r = _put(api, preset="lower_body", height_m=1.75, lengths=lengths)
    assert r.status_code == 422, r.text
    assert named in r.text
    assert _get(api) == before  # nothing changed


def test_too_many_lengths_are_422(api):
    r = _put(api, preset="full_body", height_m=1.75, lengths={f"s{i}": 0.3 for i in range(MAX_LENGTHS + 1)})
    assert r.status_code == 422 and "lengths" in r.text


def test_live_frames_use_the_measured_lengths_and_the_calibration_stays(runtime, api):
    model = runtime.registry.require(SUIT).model
    quats = {s: np.tile([1.0, 0.0, 0.0, 0.0], (50, 1)) for s in model.names}
    gyrs = {s: np.zeros((50, 3)) for s in model.names}
    runtime.calibration.install(SUIT, skeleton.calibrate(model, "n-pose", quats, gyrs, heading_deg=0.0).to_dict())
    assert runtime.suit(SUIT).calibration == "n-pose"
    assert _put(api, preset="full_body", height_m=1.75, lengths={"thigh_l": 0.52, "shank_l": 0.37}).status_code == 200
    assert runtime.suit(SUIT).calibration == "n-pose"  # same preset: calibration kept

    def measured_frame():
        runtime.feeder.send(SUIT)
        frame = runtime.latest_frame(SUIT)
        if frame is None or not {"thigh_l", "shank_l", "foot_l"} <= set(frame.segments):
            return None
        p = {s: np.array(frame.segments[s].position) for s in ("thigh_l", "shank_l", "foot_l")}
        thigh, shank = np.linalg.norm(p["shank_l"] - p["thigh_l"]), np.linalg.norm(p["foot_l"] - p["shank_l"])
        return (thigh, shank) if abs(thigh - 0.52) < 1e-3 else None

    thigh, shank = _wait_until(measured_frame) or (None, None)
    assert thigh == pytest.approx(0.52, abs=1e-4) and shank == pytest.approx(0.37, abs=1e-4)
    assert _put(api, preset="lower_body", height_m=1.75).status_code == 200
    assert runtime.suit(SUIT).calibration is None  # another segment tree: calibration dropped


def test_two_suits_of_one_preset_and_height_each_get_their_own_lengths(runtime, api):
    runtime.feeder.send("s2")
    assert _wait_until(lambda: "s2" in [s.suit for s in runtime.suits()])
    assert _put(api, "s1", preset="full_body", height_m=1.75, lengths={"thigh_l": 0.40}).status_code == 200
    assert _put(api, "s2", preset="full_body", height_m=1.75, lengths={"thigh_l": 0.55}).status_code == 200

    def thighs():
        for suit in ("s1", "s2"):
            runtime.feeder.send(suit)
        out = []
        for suit in ("s1", "s2"):
            frame = runtime.latest_frame(suit)
            if frame is None or not {"thigh_l", "shank_l"} <= set(frame.segments):
                return None
            p = frame.segments
            out.append(float(np.linalg.norm(np.array(p["shank_l"].position) - np.array(p["thigh_l"].position))))
        return out if abs(out[0] - 0.40) < 1e-3 and abs(out[1] - 0.55) < 1e-3 else None

    assert _wait_until(thighs), "each suit's frames carry its own thigh length"


@pytest.mark.parametrize("kind", ["runtime", "synthetic"])
def test_the_synthetic_view_refuses_lengths_as_the_runtime_does(runtime, kind):
    view = runtime if kind == "runtime" else SyntheticView(suits=(SUIT,))
    with pytest.raises(ValueError, match="tentacle"):
        view.set_body(SUIT, "full_body", 1.75, {"tentacle": 0.3})
    with pytest.raises(ValueError, match="thigh_l"):
        view.set_body(SUIT, "full_body", 1.75, {"thigh_l": 5.0})
    view.set_body(SUIT, "full_body", 1.75, {"thigh_l": 0.47})
    lengths, measured = view.body_lengths(SUIT)
    assert measured == ["thigh_l"] and lengths["thigh_l"] == pytest.approx(0.47)


# --- bodycap serve --body FILE ---------------------------------------------------------------
def _serve_args(tmp_path, text: str | None, **options) -> argparse.Namespace:
    from server.commands.serve_options import add_server_arguments

    parser = argparse.ArgumentParser()
    add_server_arguments(parser)
    argv = [f"--{k.replace('_', '-')}={v}" for k, v in options.items()]
    if text is not None:
        path = tmp_path / "body.toml"
        path.write_text(text, encoding="utf-8")
        argv.append(f"--body={path}")
    return parser.parse_args(argv)


def test_serve_body_file_gives_every_suit_and_named_suits_their_body(tmp_path, serve):
    from server.commands.serve_options import body_config

    args = _serve_args(tmp_path, 'height_m = 1.82\n[lengths]\nthigh_l = 0.47\n\n'
                                 '[suits.s2]\npreset = "lower_body"\nheight_m = 1.64\n[suits.s2.lengths]\nshank_r = 0.38\n',
                       preset="full_body", height="1.70")
    rt = Runtime(None, RuntimeConfig(**body_config(args, {}))).start()
    try:
        feeder = Feeder(rt)
        for suit in ("s1", "s2"):
            feeder.send(suit)
        assert _wait_until(lambda: len(rt.suits()) == 2)
        url = serve(rt, demo=True).url
        s1, s2 = _get(url, "s1"), _get(url, "s2")
    finally:
        rt.close()
    assert (s1["preset"], s1["height_m"], s1["measured"]) == ("full_body", 1.82, ["thigh_l"])
    assert s1["lengths"]["thigh_l"] == pytest.approx(0.47)
    assert (s2["preset"], s2["height_m"], s2["measured"]) == ("lower_body", 1.64, ["shank_r"])
    assert s2["lengths"]["shank_r"] == pytest.approx(0.38)


@pytest.mark.parametrize("text, named", [
    ("[lengths]\nfemur = 0.4\n", "lengths.femur"),
    ("[suits.s2]\npreset = \"arm\"\n[suits.s2.lengths]\nthigh_l = 0.4\n", "suits.s2"),
    ("hieght_m = 1.8\n", "hieght_m"),
])
def test_serve_body_file_errors_name_the_key(tmp_path, text, named):
    from server.commands.serve_options import body_config

    with pytest.raises(ValueError) as err:
        body_config(_serve_args(tmp_path, text), {})
    assert named in str(err.value) and "--body" in str(err.value)
