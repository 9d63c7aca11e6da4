"""Session ids, metadata values and the recorded body model: one rule each."""

from __future__ import annotations

import json

import pytest
import skeleton

from server.offline import reprocess
from server.protocol import keys
from server.session import body, ids, layout

T0 = 1_767_225_600 * 10**9  # 2026-01-01T00:00:00Z


@pytest.mark.parametrize("suit", ["a", "suit-1_x", "z" * keys.NAME_MAX_LEN])
def test_new_session_ids_follow_the_name_rule_of_the_keys(suit, tmp_path):
    keys.check_name(suit)
    sid = ids.new_session_id(suit, T0)
    assert sid == f"{suit}_20260101T000000Z" and ids.NEW_ID_RE.match(sid) and ids.valid_session_id(sid)
    (tmp_path / f"{sid}.mcap").touch()
    again = ids.new_session_id(suit, T0, {f"{sid}-2"}, tmp_path)
    assert again == f"{sid}-3" and ids.NEW_ID_RE.match(again)


@pytest.mark.parametrize("suit", ["Upper", "dot.ted", "z" * (keys.NAME_MAX_LEN + 1), ""])
def test_names_the_keys_refuse_are_not_new_session_ids(suit):
    with pytest.raises(ValueError):
        keys.check_name(suit)
    assert not ids.NEW_ID_RE.match(f"{suit}_20260101T000000Z")


def test_ids_to_read_are_plain_file_stems():
    assert ids.valid_session_id("sim_20260101T000000Z.recovered")
    for bad in ("../x", "a/b", "..", ".hidden", "", None, 3):
        assert not ids.valid_session_id(bad)


def test_metadata_values_round_trip_and_parameters_parse_the_same_way():
    config = {"body_model": "arm", "height_m": 1.8, "flag": True, "parents": {"a": None}, "note": "x y"}
    strings = layout.meta_strings(config)
    assert all(isinstance(v, str) for v in strings.values())
    assert layout.decode_meta(strings) == config
    assert layout.json_or_text("[1, 2]") == [1, 2] and layout.json_or_text("abc") == "abc"
    assert reprocess.parse_params(["k=0.5", "name=abc", "on=true"]) == \
        {"k": layout.json_or_text("0.5"), "name": "abc", "on": True}


def test_the_writers_tree_and_the_offline_model_come_from_the_same_configuration():
    arm = skeleton.load_preset("arm")
    tree = {s.name: s.parent for s in arm.segments}
    for config in ({"body_model": "arm"}, {"body": arm.model_dump(mode="json")},
                   {"body": json.dumps(arm.model_dump(mode="json"))}):
        assert body.body_parents(config) == tree
        model = body.session_model(layout.decode_meta(layout.meta_strings(config)), [])
        assert {s.name: s.parent for s in model.segments} == tree
    given = {"a": None, "b": "a"}
    assert body.body_parents({"body_model": "arm", "segment_parents": json.dumps(given)}) == given
    assert body.body_parents({}) == {} and body.body_parents({"body_model": "no-such-model"}) == {}
    # nothing recorded: the first preset that holds every recorded segment
    assert body.session_model({}, ["torso", "forearm_r"]).names == arm.names
    assert body.session_model({"body_model": "arm"}, [], preset="full_body").names == \
        skeleton.load_preset("full_body").names
