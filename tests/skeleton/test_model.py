"""Body models: presets, scaling with height, validation errors that name the field and line."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

import skeleton
from skeleton import BodyModelError, load_model, load_preset

FULL_BODY = {"pelvis", "torso", "head", "upper_arm_l", "upper_arm_r", "forearm_l", "forearm_r", "hand_l", "hand_r",
             "thigh_l", "thigh_r", "shank_l", "shank_r", "foot_l", "foot_r"}


def test_presets_have_the_documented_segments():
    assert {s.name for s in load_preset("full_body").segments} == FULL_BODY
    assert {s.name for s in load_preset("lower_body").segments} == {"pelvis", "thigh_l", "thigh_r", "shank_l", "shank_r", "foot_l", "foot_r"}
    assert {s.name for s in load_preset("upper_body").segments} == FULL_BODY - {"thigh_l", "thigh_r", "shank_l", "shank_r", "foot_l", "foot_r"}
    arm = load_preset("arm")
    assert [s.name for s in arm.segments] == ["torso", "upper_arm_r", "forearm_r", "hand_r"]
    assert arm.root.name == "torso" and arm.root.parent is None


def test_segment_lengths_are_proportional_to_height():
    short, tall = load_preset("full_body", 1.50), load_preset("full_body", 1.90)
    for a, b in zip(short.segments, tall.segments):
        assert a.name == b.name
        assert b.length / a.length == pytest.approx(1.90 / 1.50, rel=1e-12)
    assert tall.root_height / short.root_height == pytest.approx(1.90 / 1.50)
    # Drillis & Contini ratios: thigh 0.245 H, forearm 0.146 H
    assert tall.segment("thigh_l").length == pytest.approx(0.245 * 1.90)
    assert tall.segment("forearm_r").length == pytest.approx(0.146 * 1.90)


def test_segments_expose_parent_length_and_unit_axis():
    m = load_preset("full_body", 1.75)
    for s in m.segments:
        assert s.length > 0
        assert sum(c * c for c in s.axis) == pytest.approx(1.0)
    assert m.segment("pelvis").parent is None
    assert m.segment("shank_l").parent == "thigh_l"
    assert m.segment("foot_r").axis == (1.0, 0.0, 0.0)


def test_unknown_preset_and_bad_height_get_clear_errors():
    with pytest.raises(BodyModelError, match="unknown body model preset 'legs'.*full_body"):
        load_preset("legs")
    for bad in (0.0, -1.7, float("nan"), 12.0, "tall"):
        with pytest.raises(BodyModelError, match="height_m"):
            load_preset("full_body", bad)


def _write(tmp_path: Path, segments: list[dict], name: str = "m.json") -> Path:
    lines = ["{", '  "name": "test",', '  "height_m": 1.0,', '  "root_height": 0.5,', '  "segments": [']
    lines += [f"    {json.dumps(s)}" + ("," if i < len(segments) - 1 else "") for i, s in enumerate(segments)]
    lines += ["  ]", "}"]
    p = tmp_path / name
    p.write_text("\n".join(lines) + "\n")
    return p


ROOT = {"name": "pelvis", "parent": None, "length": 0.1, "axis": [0, 0, 1]}
THIGH = {"name": "thigh", "parent": "pelvis", "length": 0.25, "axis": [0, 0, -1]}


@pytest.mark.parametrize(
    "segments, line, needle",
    [
        ([ROOT, {**THIGH, "parent": "pelvs"}], 7, "unknown parent 'pelvs'"),
        ([ROOT, {**THIGH, "length": -0.2}], 7, "length: Input should be greater than 0"),
        ([ROOT, THIGH, {**THIGH}], 8, "duplicate segment name"),
        ([ROOT, {**THIGH, "parent": None}], 7, "two roots"),
        ([ROOT, {**THIGH, "parent": "shank"}, {"name": "shank", "parent": "thigh", "length": 0.2, "axis": [0, 0, -1]}], 7, "cycle"),
        ([ROOT, {**THIGH, "axis": [0, 0, 0]}], 7, "axis"),
        ([ROOT, {**THIGH, "name": "Thigh!"}], 7, "name: String should match pattern"),
        ([ROOT, {**THIGH, "lenght": 0.2}], 7, "lenght: Extra inputs are not permitted"),
    ],
)
def test_invalid_model_error_names_the_line_and_field(tmp_path, segments, line, needle):
    p = _write(tmp_path, segments)
    with pytest.raises(BodyModelError) as err:
        load_model(p)
    msg = str(err.value)
    assert f"m.json line {line}" in msg, msg
    assert needle in msg, msg


def test_json_syntax_error_names_the_line(tmp_path):
    p = tmp_path / "broken.json"
    p.write_text('{\n  "name": "x",\n  "segments": [\n    {"name": "a",}\n  ]\n}\n')
    with pytest.raises(BodyModelError, match="broken.json line 4"):
        load_model(p)


def test_toml_model_loads_and_scales(tmp_path):
    p = tmp_path / "arm.toml"
    p.write_text(
        'name = "two_links"\nheight_m = 1.0\nroot_height = 1.0\n\n'
        '[[segments]]\nname = "upper"\nlength = 0.3\naxis = [0, 0, -1]\n\n'
        '[[segments]]\nname = "lower"\nparent = "upper"\nlength = 0.25\naxis = [0, 0, -1]\n'
    )
    m = load_model(p, height_m=2.0)
    assert m.names == ("upper", "lower")
    assert m.segment("lower").length == pytest.approx(0.5)
    assert m.offset_of("lower").tolist() == pytest.approx([0.0, 0.0, -0.6])


def test_model_round_trips_through_its_dict():
    m = load_preset("upper_body", 1.62)
    assert skeleton.model_from_dict(m.to_dict()) == m


def test_skeleton_imports_neither_server_nor_api():
    code = ("import sys, skeleton, skeleton.simulate, skeleton.export; "
            "bad = [m for m in sys.modules if m.split('.')[0] in ('server', 'api')]; "
            "assert not bad, bad")
    root = Path(__file__).resolve().parents[2]
    subprocess.run([sys.executable, "-c", code], check=True, cwd=root)
