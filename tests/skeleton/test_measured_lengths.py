"""Subject-specific segment lengths: the model, forward kinematics, anthropometry files, and a
recorded session that resolves to the same skeleton offline (analyze, export, reprocess)."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

import skeleton
from skeleton import anthropometry
from skeleton.model import MAX_LENGTH_M, MAX_LENGTHS, MIN_LENGTH_M, BodyModelError, check_lengths, load_preset

MEASURED = {"thigh_l": 0.47, "thigh_r": 0.46, "shank_l": 0.41, "torso": 0.40}


def _random_orientations(model, frames: int = 5, seed: int = 3) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    out = {}
    for name in model.names:
        q = rng.normal(size=(frames, 4))
        out[name] = q / np.linalg.norm(q, axis=1, keepdims=True)
    return out


# --- the model -------------------------------------------------------------------------------
def test_measured_lengths_replace_the_height_scaled_ones_and_the_rest_stay():
    base = load_preset("full_body", 1.80)
    model = base.with_lengths(MEASURED)
    for name in base.names:
        expected = MEASURED.get(name, base.segment(name).length)
        assert model.segment(name).length == pytest.approx(expected), name
    assert set(model.measured) == set(MEASURED)
    assert model.to_dict()["measured"] == [n for n in base.names if n in MEASURED]
    assert "measured" not in base.to_dict()  # a preset as it is: no key
    assert base.with_lengths({}) is base


def test_a_longer_torso_carries_the_shoulders_and_longer_legs_keep_the_feet_on_the_floor():
    base = load_preset("full_body", 1.80)
    model = base.with_lengths(MEASURED)
    shoulder = np.asarray(model.segment("upper_arm_l").offset)
    assert shoulder[2] == pytest.approx(0.40)  # at the top of the measured torso
    assert shoulder[1] == pytest.approx(base.segment("upper_arm_l").offset[1])  # shoulder width kept
    # N-pose (every segment frame aligned): the lowest ankle stays at the preset's ankle height
    identity = {n: np.array([[1.0, 0.0, 0.0, 0.0]]) for n in base.names}
    for m in (base, model):
        pos = skeleton.forward_kinematics(m, identity)  # the root at (0, 0, root_height)
        assert min(pos["foot_l"][0, 2], pos["foot_r"][0, 2]) == pytest.approx(0.039 * 1.80, abs=1e-9)
    # the longer leg stands: right, 0.46 + 0.246·H (left: 0.47 + 0.41)
    assert model.root_height == pytest.approx(0.039 * 1.80 + 0.46 + 0.246 * 1.80)


def test_rescaling_keeps_measured_lengths_in_metres():
    model = load_preset("lower_body", 1.80).with_lengths({"thigh_l": 0.47})
    short = model.scaled(1.50)
    assert short.segment("thigh_l").length == pytest.approx(0.47)
    assert short.segment("thigh_r").length == pytest.approx(0.245 * 1.50)
    assert short.measured == ("thigh_l",)
    back = short.scaled(1.80)
    assert back.lengths == pytest.approx(model.lengths)
    assert back.root_height == pytest.approx(model.root_height)


def test_forward_kinematics_uses_the_measured_lengths_whatever_the_pose():
    model = load_preset("full_body", 1.70).with_lengths(MEASURED)
    q = _random_orientations(model)
    pos = skeleton.forward_kinematics(model, q)
    ends = skeleton.distal_positions(model, q, pos)
    for chain, child in (("thigh_l", "shank_l"), ("thigh_r", "shank_r"), ("shank_l", "foot_l")):
        assert np.linalg.norm(pos[child] - pos[chain], axis=1) == pytest.approx(MEASURED.get(
            chain, model.segment(chain).length))
    assert np.linalg.norm(ends["torso"] - pos["torso"], axis=1) == pytest.approx(0.40)


@pytest.mark.parametrize("lengths, named", [
    ({"tentacle": 0.3}, "lengths.tentacle"),
    ({"thigh_l": MIN_LENGTH_M / 2}, "lengths.thigh_l"),
    ({"shank_r": MAX_LENGTH_M + 0.1}, "lengths.shank_r"),
    ({"foot_l": float("nan")}, "lengths.foot_l"),
    ({"foot_l": "long"}, "lengths.foot_l"),
    ({"foot_l": True}, "lengths.foot_l"),
])
def test_bad_lengths_are_refused_naming_the_segment(lengths, named):
    with pytest.raises(BodyModelError, match=named.replace(".", r"\.")):
        check_lengths(load_preset("full_body"), lengths)


def test_too_many_lengths_are_refused():
    with pytest.raises(BodyModelError, match=f"at most {MAX_LENGTHS}"):
        check_lengths(load_preset("full_body"), {f"s{i}": 0.3 for i in range(MAX_LENGTHS + 1)})


# --- anthropometry files ---------------------------------------------------------------------
def test_an_anthropometry_file_gives_a_default_and_per_suit_bodies(tmp_path):
    path = tmp_path / "subjects.toml"
    path.write_text('preset = "lower_body"\nheight_m = 1.82\n[lengths]\nthigh_l = 0.47\n\n'
                    '[suits.lab-2]\nheight_m = 1.64\n[suits.lab-2.lengths]\nshank_l = 0.39\n\n'
                    '[suits.lab-3]\nheight_m = 1.70\n', encoding="utf-8")
    found = anthropometry.load(path)
    assert found.for_suit("other") == anthropometry.BodySpec("lower_body", 1.82, {"thigh_l": 0.47})
    assert found.for_suit("lab-2") == anthropometry.BodySpec("lower_body", 1.64, {"shank_l": 0.39})
    assert found.for_suit("lab-3").lengths == {"thigh_l": 0.47}  # same preset: the top level's
    model = anthropometry.body_model("lower_body", 1.64, found.for_suit("lab-2").lengths)
    assert model.segment("shank_l").length == pytest.approx(0.39)
    json_path = tmp_path / "subject.json"
    json_path.write_text(json.dumps({"height_m": 1.9, "lengths": {"torso": 0.5}}), encoding="utf-8")
    assert anthropometry.load(json_path).default == anthropometry.BodySpec(None, 1.9, {"torso": 0.5})


@pytest.mark.parametrize("text, named", [
    ('heigth_m = 1.8\n', "'heigth_m'"),
    ('preset = "octopus"\n', "preset"),
    ('height_m = 7\n', "height_m"),
    ('[lengths]\nthigh_x = 0.4\n', "lengths.thigh_x"),
    ('[lengths]\nthigh_l = 4\n', "lengths.thigh_l"),
    ('[suits.a]\npreset = "arm"\n[suits.a.lengths]\nthigh_l = 0.4\n', "suits.a.lengths.thigh_l"),
    ('[suits.a]\ncolour = "red"\n', "suits.a.colour"),
    ('preset = \n', "not valid TOML"),
])
def test_a_bad_anthropometry_file_is_refused_naming_the_key(tmp_path, text, named):
    path = tmp_path / "bad.toml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(BodyModelError) as err:
        anthropometry.load(path)
    assert named in str(err.value) and "bad.toml" in str(err.value)


# --- a recorded session ----------------------------------------------------------------------
SUIT = "lab-1"
LEG_LENGTHS = {"thigh_l": 0.47, "thigh_r": 0.46, "shank_l": 0.41}


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """A session recorded by the real runtime and recorder, the suit's body given with measured
    leg lengths (``RuntimeConfig.lengths``, what ``bodycap serve --body`` sets)."""
    from skeleton.simulate import simulate_suit

    from server.live.runtime import Runtime, RuntimeConfig
    from server.protocol import keys, wire
    from server.session.recorder import Recorder
    from tests.pipeline_helpers import wait_until

    directory = tmp_path_factory.mktemp("measured")
    chunks = simulate_suit(load_preset("lower_body", 1.80), "walk", 4.0, rate_hz=100.0, seed=2)
    names = list(chunks)
    n = len(chunks[names[0]].t)
    recorder = Recorder(directory, flush_interval_s=0.2, idle_timeout_s=600)
    rt = Runtime(None, RuntimeConfig(preset="lower_body", height_m=1.80, lengths=dict(LEG_LENGTHS)),
                 recorder=recorder).start()
    try:
        t0 = time.time()
        for start in range(0, n, 10):
            for i, seg in enumerate(names):
                c, sl = chunks[seg], slice(start, min(n, start + 10))
                t_us = (c.t[sl] * 1e6).astype(np.int64) + 5_000_000 * (i + 1)
                payload = wire.encode_batch(300 + i, start, t_us, c.gyr[sl], c.acc[sl], c.mag[sl])
                assert rt.ingest.handle_payload(keys.imu(SUIT, seg), payload, t0 + float(c.t[sl][-1]))
        total = n * len(names)
        assert wait_until(lambda: rt.metrics()["samples_fused_total"] >= total, 60.0), "samples not fused"
        live = rt.registry.require(SUIT).model
    finally:
        rt.close()
        recorder.close()
    return next(directory.glob(f"{SUIT}_*.mcap")), live


def test_the_session_config_records_the_measured_lengths(recording):
    from server.session import load

    path, live = recording
    config = load.load_session(path, frames=False, orientations=False).config
    assert config["body_lengths"] == LEG_LENGTHS
    assert config["body"]["measured"] == ["thigh_l", "shank_l", "thigh_r"]
    assert live.segment("shank_l").length == pytest.approx(0.41)


def test_a_recorded_session_resolves_the_same_model_offline(recording):
    from server.session import load
    from server.session.body import session_model

    path, live = recording
    data = load.load_session(path, frames=True, orientations=False)
    model = session_model(data.config, sorted(data.segments))
    assert model.to_dict() == live.to_dict()
    # another height rescales only what was not measured
    taller = session_model(data.config, sorted(data.segments), height_m=1.95)
    assert taller.segment("thigh_l").length == pytest.approx(0.47)
    assert taller.segment("shank_r").length == pytest.approx(0.246 * 1.95)
    # the same preset named again keeps the measured lengths; another preset has none
    assert session_model(data.config, [], preset="lower_body").lengths == pytest.approx(live.lengths)
    assert session_model(data.config, [], preset="full_body").measured is None


def _bvh_offsets(text: str) -> dict[str, np.ndarray]:
    out, lines = {}, text.splitlines()
    for i, line in enumerate(lines):
        words = line.split()
        if words and words[0] in ("ROOT", "JOINT"):
            out[words[1]] = np.array([float(v) for v in lines[i + 2].split()[1:4]])
    return out


def test_the_exported_bvh_and_c3d_carry_the_measured_lengths(recording, tmp_path):
    from server.cli import main

    path, live = recording
    bvh = tmp_path / "walk.bvh"
    assert main(["export", str(path), "--format", "bvh", "-o", str(bvh), "--include-uncalibrated"]) == 0
    offsets = _bvh_offsets(bvh.read_text(encoding="utf-8"))
    assert np.linalg.norm(offsets["shank_l"]) == pytest.approx(0.47, abs=1e-6)   # thigh_l
    assert np.linalg.norm(offsets["shank_r"]) == pytest.approx(0.46, abs=1e-6)   # thigh_r
    assert np.linalg.norm(offsets["foot_l"]) == pytest.approx(0.41, abs=1e-6)    # shank_l
    assert np.linalg.norm(offsets["foot_r"]) == pytest.approx(live.segment("shank_r").length, abs=1e-6)
    ezc3d = pytest.importorskip("ezc3d", reason="ezc3d (the C3D writer's library) is not installed")
    c3d = tmp_path / "walk.c3d"
    assert main(["export", str(path), "--format", "c3d", "-o", str(c3d), "--include-uncalibrated"]) == 0
    f = ezc3d.c3d(str(c3d))
    labels = f["parameters"]["POINT"]["LABELS"]["value"]
    points = f["data"]["points"][:3]  # (3, markers, frames), millimetres
    for seg, length in LEG_LENGTHS.items():
        prox, end = labels.index(f"{seg}_prox"), labels.index(f"{seg}_end")
        assert np.linalg.norm(points[:, end] - points[:, prox], axis=0) == pytest.approx(length * 1000, abs=0.01)


def test_body_file_on_the_offline_commands_overrides_the_recording(recording, tmp_path):
    from server.cli import main
    from server.session import load
    from server.session.body import session_model

    path, _live = recording
    body = tmp_path / "subject.toml"
    body.write_text("[lengths]\nthigh_l = 0.50\nshank_r = 0.43\n", encoding="utf-8")
    bvh = tmp_path / "override.bvh"
    assert main(["export", str(path), "--format", "bvh", "-o", str(bvh), "--include-uncalibrated",
                 "--body", str(body)]) == 0
    offsets = _bvh_offsets(bvh.read_text(encoding="utf-8"))
    assert np.linalg.norm(offsets["shank_l"]) == pytest.approx(0.50, abs=1e-6)
    assert np.linalg.norm(offsets["foot_r"]) == pytest.approx(0.43, abs=1e-6)
    assert np.linalg.norm(offsets["shank_r"]) == pytest.approx(0.245 * 1.80, abs=1e-6)  # no longer measured
    out = tmp_path / "re.mcap"
    assert main(["reprocess", str(path), "-o", str(out), "--body", str(body)]) == 0
    redone = load.load_session(out, frames=False, orientations=False).config
    model = session_model(redone, [])
    assert model.segment("thigh_l").length == pytest.approx(0.50)
    assert set(model.measured) == {"thigh_l", "shank_r"}
    report = tmp_path / "report"
    assert main(["analyze", str(path), "-o", str(report), "--body", str(body)]) == 0
    assert (report / "report.html").is_file()
    bad = tmp_path / "bad.toml"
    bad.write_text("[lengths]\nfemur = 0.5\n", encoding="utf-8")
    assert main(["export", str(path), "--format", "bvh", "-o", str(tmp_path / "x.bvh"), "--body", str(bad)]) == 1
