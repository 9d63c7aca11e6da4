"""The pipeline's pieces without processes: ingest counting, batched filter stepping, segment
histories, calibration matrices and frame assembly (in-process, no zenoh session needed)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

import estimators
import skeleton
from estimators import quaternion as qt
from server.protocol import wire
from server.live.frames import MountMap, SegmentHistory
from server.live.ingest import Ingest, SampleItem, WorkQueue
from server.live.config import RuntimeConfig
from server.live.runtime import Runtime
from server.schemas import SkeletonFrame
from skeleton.simulate import simulate_suit
from pipeline_helpers import wait_until


def _batch(seq, t_us, n=1, clock=1):
    t = np.asarray(t_us, dtype=np.int64).reshape(-1)
    return wire.encode_batch(clock, seq, t, np.zeros((len(t), 3)), np.tile([0.0, 0.0, 9.81], (len(t), 1)), None)


def test_ingest_counts_every_rejected_payload_by_node_and_reason_and_enqueues_only_good_ones():
    q = WorkQueue()
    ing = Ingest(q)
    key = "bodycap/s1/imu/pelvis"
    assert ing.handle_payload(key, _batch(0, [10, 20]), 0.0)
    assert not ing.handle_payload(key, b"garbage", 0.0)
    assert not ing.handle_payload(key, _batch(0, [10, 20]), 0.0)           # same seq again
    assert ing.handle_payload(key, _batch(5, [50]), 0.0)                     # 3 samples missing
    assert not ing.handle_payload("bodycap/S1/imu/pelvis", _batch(0, [1]), 0.0)  # invalid suit name
    drops = ing.counters.snapshot()
    assert drops[("s1", "pelvis")] == {"truncated": 1, "seq_repeat": 1, "seq_gap": 3}
    assert drops[("?", "?")] == {"bad_key": 1}
    assert len(q) == 2


def test_one_drain_with_many_samples_per_segment_fuses_like_sample_by_sample_stepping():
    model = skeleton.load_preset("arm")
    chunks = simulate_suit(model, "arm-swing", 1.0, seed=3)
    t0 = 1_700_000_000.0
    items = []
    for name, c in chunks.items():
        t_us = np.round(c.t * 1e6).astype(np.int64) + 5_000_000
        for k in range(0, len(t_us), 7):  # batches of 7 samples
            sl = slice(k, k + 7)
            b = wire.decode_batch(wire.encode_batch(1, k, t_us[sl], c.gyr[sl], c.acc[sl], c.mag[sl]))
            items.append(SampleItem("s1", name, b, b"", t0 + c.t[sl][-1], False))
    rt = Runtime(None, RuntimeConfig(preset="arm"))
    rt.process(items)  # everything in one drain: many bank.step rounds
    reference = estimators.FilterBank(100.0, 0)
    for name, c in chunks.items():
        i = reference.add(1)
        seg = rt.registry.suits["s1"].segments[name]
        q_ref = None
        for k in range(len(c.t)):
            dt = 0.01
            q_ref = reference.step(i, c.gyr[k:k + 1].astype(np.float32).astype(float),
                                   c.acc[k:k + 1].astype(np.float32).astype(float),
                                   c.mag[k:k + 1].astype(np.float32).astype(float), [dt])[0]
        assert np.allclose(seg.history.latest, q_ref, atol=1e-9), name
        assert seg.samples == len(c.t)
    # one bank.step call per sample index, each advancing every segment at once
    assert rt.worker.step_calls == len(next(iter(chunks.values())).t)


def test_segment_history_slerps_between_outputs_and_holds_at_both_ends():
    h = SegmentHistory(capacity=8)
    qa = qt.identity()
    qb = qt.from_axis_angle(np.array([0.0, 0.0, 1.0]), np.pi / 2)
    h.append(np.array([1.0, 2.0]), np.stack([qa, qb]), np.zeros((2, 3)))
    mid = h.at(1.5)
    assert np.degrees(qt.angle_between(mid, qa)) == pytest.approx(45.0, abs=1e-9)
    assert np.allclose(h.at(0.0), qa) and np.allclose(h.at(5.0), qb)
    for k in range(20):  # overflow keeps the newest `capacity` outputs, still time-sorted
        h.append(np.array([3.0 + k]), qb[None], np.zeros((1, 3)))
    assert len(h) == 8 and h.latest_time == 22.0 and np.all(np.diff(h.times) >= 0)


def test_append_one_keeps_the_history_of_append_through_wrap_around_and_a_clock_step_back():
    rng = np.random.default_rng(2)
    one, many = SegmentHistory(capacity=8), SegmentHistory(capacity=8)
    t = np.cumsum(rng.uniform(0.005, 0.015, 60))
    t[30] = t[29] - 0.02  # the clock estimate stepped back: clamped to the newest time
    q = qt.normalize(rng.normal(size=(60, 4)))
    g = rng.normal(size=(60, 3))
    for i in range(60):
        one.append_one(float(t[i]), q[i], g[i])
        many.append(t[i:i + 1], q[i:i + 1], g[i:i + 1])
        assert len(one) == len(many) and one.last_t == many.last_t
        np.testing.assert_array_equal(one.times, many.times)
        np.testing.assert_array_equal(one.quats, many.quats)
        np.testing.assert_array_equal(one.gyros, many.gyros)
        np.testing.assert_array_equal(one.last_q, many.last_q)
    assert len(one) == 8 and np.all(np.diff(one.times) >= 0)


def test_mount_map_matrices_apply_a_calibration_exactly_like_calibration_apply():
    model = skeleton.load_preset("full_body")
    chunks = simulate_suit(model, "still", 2.5, seed=5)
    window = slice(20, 220)
    cal = skeleton.calibrate(model, "n-pose", {n: c.q_sensor[window] for n, c in chunks.items()},
                             {n: c.gyr[window] for n, c in chunks.items()})
    mounts = MountMap(cal, [s.name for s in model.segments])
    assert mounts.matrices is not None
    q = qt.normalize(np.random.default_rng(0).normal(size=(5, 4)))
    for name in cal.segments:
        assert np.allclose(mounts.apply(name, q), cal.apply(name, q), atol=1e-12)


def test_frames_mark_never_seen_segments_missing_and_give_them_their_parents_orientation():
    model = skeleton.load_preset("full_body")
    chunks = simulate_suit(model, "still", 0.5, seed=1)
    rt = Runtime(None, RuntimeConfig())
    items = []
    for name in ("pelvis", "torso"):
        c = chunks[name]
        t_us = np.round(c.t * 1e6).astype(np.int64)
        b = wire.decode_batch(wire.encode_batch(1, 0, t_us, c.gyr, c.acc, c.mag))
        items.append(SampleItem("s1", name, b, b"", time.time(), False))
    rt.process(items)
    (made,) = rt.tick(time.time())
    segs = made.frame.segments
    assert segs["pelvis"].status == "uncalibrated" and segs["head"].status == "missing"
    assert np.allclose(segs["head"].orientation, segs["torso"].orientation)
    assert np.allclose(segs["thigh_l"].orientation, segs["pelvis"].orientation)
    present = skeleton.joint_angles(model, {"pelvis": qt.identity(), "torso": qt.identity()})
    assert set(made.frame.joints) == set(present)
    assert SkeletonFrame.model_validate_json(made.json).segments["head"].status == "missing"


def test_zenoh_config_defaults_server_listens_nodes_connect_no_multicast_and_files_are_overridable(tmp_path):
    import json as _json

    from server.protocol.zenoh_config import DEFAULT_ENDPOINT, build_config

    server = build_config("server")
    assert _json.loads(server.get_json("listen/endpoints")) == [DEFAULT_ENDPOINT]
    assert _json.loads(server.get_json("mode")) == "peer"
    assert _json.loads(server.get_json("scouting/multicast/enabled")) is False
    node = build_config("node")
    assert _json.loads(node.get_json("connect/endpoints")) == [DEFAULT_ENDPOINT]
    assert _json.loads(node.get_json("listen/endpoints")) == []
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "client", connect: { endpoints: ["tcp/10.0.0.1:7447"] } }')
    from_file = build_config("node", connect=["tcp/127.0.0.1:9"], config_file=f)
    assert _json.loads(from_file.get_json("mode")) == "client"
    assert _json.loads(from_file.get_json("connect/endpoints")) == ["tcp/127.0.0.1:9"]
    with pytest.raises(ValueError, match="invalid zenoh endpoint"):
        build_config("node", connect=["127.0.0.1:7447"])
    with pytest.raises(ValueError, match="not found"):
        build_config("server", config_file=tmp_path / "missing.json5")



def test_rotation_table_readings_are_those_of_a_rigid_sensor_on_the_turning_table():
    from clients.node.rotation_table import MAG_EARTH, RotationTable

    table = RotationTable(["a", "b"], 100.0, seed=1, still_s=1.0, noise=False)
    chunk = table.read(2000)["b"]
    assert np.allclose(qt.rotate(chunk.q_sensor, chunk.acc), [0.0, 0.0, 9.81], atol=1e-9)
    assert np.allclose(qt.rotate(chunk.q_sensor, chunk.mag), MAG_EARTH, atol=1e-9)
    q = chunk.q_sensor[0].copy()
    for k in range(1, len(chunk.t)):
        q = qt.normalize(qt.multiply(q, qt.exp_map(chunk.gyr[k] * 0.01)))
    assert np.degrees(qt.angle_between(q, chunk.q_sensor[-1])) < 1.0  # one step at the reversal
    yaw_rate = qt.rotate(chunk.q_sensor, chunk.gyr)[:, 2]
    assert set(np.round(np.degrees(np.unique(np.abs(yaw_rate))), 6)) == {0.0, 90.0}


def _assembler_inputs(model, rng):
    """Suits covering the encoder's cases: full and partial, calibrated or not, stale segments,
    values small enough to print with an exponent (``1e-06``), a negative zero."""
    from server.live.frames import SuitInput

    names = [s.name for s in model.segments]
    chunks = simulate_suit(model, "still", 2.5, seed=5)
    window = slice(20, 220)
    cal = skeleton.calibrate(model, "n-pose", {n: c.q_sensor[window] for n, c in chunks.items()},
                             {n: c.gyr[window] for n, c in chunks.items()})
    mounts = MountMap(cal, names)
    partial = [n for n in names if n not in ("head", "hand_l", "forearm_l")]
    tiny = np.array([1.0, 1e-6, -3e-7, 2.5e-6])
    suits = []
    for k, (segs, m) in enumerate([(names, None), (names, mounts), (partial, None), (partial, mounts),
                                   (["pelvis"], None), ([], None)]):
        q = qt.normalize(rng.normal(size=(len(segs), 4))) if segs else np.zeros((0, 4))
        if k == 0:
            q[0] = tiny / np.linalg.norm(tiny)
            q[1] = [1.0, -0.0, 0.0, 0.0]
        status = {n: ("stale" if i % 4 == 3 else "ok" if m is not None else "uncalibrated")
                  for i, n in enumerate(segs)}
        suits.append(SuitInput(f"s-{k}", 7 * k, 1765600000.0 + k / 3, list(segs), q, status, m))
    return suits


def test_templated_frame_json_has_the_keys_order_and_values_of_the_pydantic_encoding_and_validates():
    import json as _json

    from server.live.frames import FrameAssembler, LazySkeletonFrame

    model = skeleton.load_preset("full_body")
    fast = FrameAssembler(model)
    reference = FrameAssembler(model, pydantic_encoding=True)
    suits = _assembler_inputs(model, np.random.default_rng(3))
    made, ref = fast.build(suits), reference.build(suits)
    assert len(made) == len(ref) == len(suits)
    for s, m, r in zip(suits, made, ref):
        assert isinstance(m.frame, LazySkeletonFrame) and not isinstance(r.frame, LazySkeletonFrame)
        ours, theirs = _json.loads(m.json), _json.loads(r.json)
        assert ours == theirs                                   # same values
        assert _key_paths(ours) == _key_paths(theirs)           # same keys in the same order
        assert SkeletonFrame.model_validate_json(m.json) == r.frame
        assert set(ours["segments"]) == {x.name for x in model.segments}
        assert {n: v["status"] for n, v in ours["segments"].items()} == {
            x.name: s.status.get(x.name, "missing") for x in model.segments}
        assert m.orientations == [ours["segments"][n]["orientation"] for n in s.names]
    text = made[0].json.decode()
    assert "[1.000000,0.000001,-0.000000,0.000002]" in text  # tiny values and -0.0 were exercised
    assert made[2].frame.joints.keys() < made[0].frame.joints.keys()  # partial suits lose joints


def _reordered_full_body():
    """full_body with its segments listed so that the frame order (parents first, listing order)
    differs from model.order (breadth first, children of earlier parents first)."""
    base = skeleton.load_preset("full_body")
    doc = base.to_dict()
    depth = {}
    for name in base.order:
        parent = base.segment(name).parent
        depth[name] = 0 if parent is None else depth[parent] + 1
    rank = {n: i for i, n in enumerate(base.order)}
    doc["segments"] = sorted(doc["segments"], key=lambda seg: (depth[seg["name"]], -rank.get(seg.get("parent") or "", 0)))
    return skeleton.model_from_dict(doc)


@pytest.mark.parametrize("reordered", [False, True])
def test_frame_positions_and_joint_angles_are_the_skeleton_functions_of_the_published_orientations(reordered):
    """The assembler's batched kinematics (one KinematicsPlan call for every suit, its own
    segment order and parent inheritance) against skeleton.forward_kinematics / joint_angles
    called per suit on dicts — full, partial, calibrated and single-segment suits."""
    import json as _json

    from server.live.frames import ANGLE_DECIMALS, POS_DECIMALS, FrameAssembler

    model = _reordered_full_body() if reordered else skeleton.load_preset("full_body")
    if reordered:
        assert list(FrameAssembler(model).names) != list(model.order)
    suits = _assembler_inputs(model, np.random.default_rng(11))
    made = FrameAssembler(model).build(suits)
    checked = 0
    for s, m in zip(suits, made):
        doc = _json.loads(m.json)
        q = {n: np.array(doc["segments"][n]["orientation"]) for n in s.names}
        fk = skeleton.forward_kinematics(model, q)
        ja = skeleton.joint_angles(model, q, unwrap=False)
        # the published orientation is rounded to 1e-6: positions and angles agree to what
        # that rounding moves them
        for n, seg in doc["segments"].items():
            assert np.allclose(seg["position"], fk[n], atol=10 * 10.0 ** -POS_DECIMALS + 1e-5), (s.suit, n)
        assert set(doc["joints"]) == set(ja), s.suit
        for j, series in ja.items():
            assert doc["joints"][j]["names"] == series.names and doc["joints"][j]["convention"] == series.convention
            assert np.allclose(doc["joints"][j]["degrees"], series.degrees, atol=10 ** -ANGLE_DECIMALS + 2e-3), (s.suit, j)
            checked += 1
    assert checked >= 20, "full and partial suits have joints"


def _key_paths(doc, prefix=()):
    out = []
    if isinstance(doc, dict):
        for k, v in doc.items():
            out.append(prefix + (k,))
            out.extend(_key_paths(v, prefix + (k,)))
    return out


def test_lazy_frame_routes_by_suit_seq_time_without_parsing_and_parses_to_the_validated_frame_on_use():
    from server.live.frames import FrameAssembler

    model = skeleton.load_preset("full_body")
    asm = FrameAssembler(model)
    (m, *_rest) = asm.build(_assembler_inputs(model, np.random.default_rng(4)))
    f = m.frame
    assert (f.suit, f.seq, f.time) == ("s-0", 0, 1765600000.0)
    assert "segments" not in f.__dict__ and "joints" not in f.__dict__
    full = SkeletonFrame.model_validate_json(m.json)
    assert f.segments == full.segments and f.joints == full.joints
    assert f == full and f.model_dump() == full.model_dump()
    assert f.model_dump_json() == full.model_dump_json()
    chosen = {k: v for k, v in f.segments.items() if k == "pelvis"}
    assert list(f.model_copy(update={"segments": chosen}).segments) == ["pelvis"]


def test_frames_with_non_finite_values_fall_back_to_pydantic_and_stay_valid_json():
    import json as _json

    from server.live.frames import FrameAssembler, SuitInput

    model = skeleton.load_preset("full_body")
    asm = FrameAssembler(model)
    names = [s.name for s in model.segments]
    q = np.tile([1.0, 0.0, 0.0, 0.0], (len(names), 1))
    q[names.index("thigh_l")] = 0.0  # zero quaternion: NaN positions and angles downstream
    (m,) = asm.build([SuitInput("s1", 0, 1.0, names, q, {n: "ok" for n in names}, None)])
    doc = _json.loads(m.json)  # strict JSON: no NaN literal
    assert doc["segments"]["shank_l"]["position"] == [None, None, None]
    assert doc["segments"]["pelvis"]["position"] == m.frame.segments["pelvis"].position


def test_frame_thread_catches_up_after_a_stalled_tick_instead_of_skipping_frames():
    from server.live.config import FRAME_BACKLOG_S

    rate_hz = 100.0
    period = 1.0 / rate_hz
    rt = Runtime(None, RuntimeConfig(frame_rate_hz=rate_hz))
    calls: list[float] = []
    enough = threading.Event()

    def tick(now_wall):  # every 10th tick stalls 25 ms (2.5 periods, within the backlog)
        calls.append(time.perf_counter())
        if len(calls) % 10 == 0:
            time.sleep(0.025)  # the stall under test
        if len(calls) >= 120:
            enough.set()
        return []

    rt.tick = tick
    t_start = time.perf_counter()  # the frame thread's schedule starts after this
    rt.start()
    try:
        assert enough.wait(30.0), f"only {len(calls)} ticks in 30 s"
        late = rt.ticker.frames_late
    finally:
        rt.close()  # (wakes the thread early for one last tick: only the first 120 are checked)
    calls = calls[:120]
    assert late == 0, f"{late} ticks skipped after stalls within the backlog"
    # tick k (1-based) is run for schedule slot k: never before its slot (the rate is never
    # exceeded) and, catching up after each stall, never further behind than the backlog; a loop
    # that restarted its schedule after a late tick would be 12 stalls x 2.5 = 30 slots behind
    for k, t in enumerate(calls, start=1):
        assert t >= t_start + k * period - 1e-4, f"tick {k} ran before its slot"
    behind = (calls[-1] - t_start) / period - len(calls)
    assert behind <= FRAME_BACKLOG_S / period + 1, f"tick {len(calls)} ran {behind:.1f} periods late"


def test_ingest_counters_keep_exact_totals_under_concurrent_accepts_and_drops():
    from server.live.ingest import IngestCounters

    counters = IngestCounters()
    threads, rounds = 8, 20_000
    go = threading.Barrier(threads)

    def hammer(k: int) -> None:
        go.wait()
        for _ in range(rounds):
            counters.accept(3)
            counters.drop(("s1", "pelvis"), "seq_gap", 2)
            counters.drop((f"s{k}", "torso"), "overload")

    workers = [threading.Thread(target=hammer, args=(k,)) for k in range(threads)]
    for t in workers:
        t.start()
    for t in workers:
        t.join()
    assert counters.accepted_batches == threads * rounds
    assert counters.accepted_samples == 3 * threads * rounds
    drops = counters.snapshot()
    assert drops[("s1", "pelvis")] == {"seq_gap": 2 * threads * rounds}
    assert all(drops[(f"s{k}", "torso")] == {"overload": rounds} for k in range(threads))


def test_ingest_from_many_threads_counts_every_accepted_batch_and_sample():
    q = WorkQueue()
    ing = Ingest(q)
    threads, batches = 6, 400

    refused = []

    def publish(k: int) -> None:
        key = f"bodycap/s{k}/imu/pelvis"
        for i in range(batches):  # seq counts samples: 2 per batch, none missing
            if not ing.handle_payload(key, _batch(2 * i, [10 * i + 1, 10 * i + 2]), 0.0):
                refused.append((k, i))

    workers = [threading.Thread(target=publish, args=(k,)) for k in range(threads)]
    for t in workers:
        t.start()
    for t in workers:
        t.join()
    assert refused == []
    assert ing.counters.accepted_batches == threads * batches == len(q)
    assert ing.counters.accepted_samples == 2 * threads * batches
    assert ing.counters.snapshot() == {}


# -- admission, bounds and source ownership (docs/architecture.md, "Admission and eviction") -----

class _EventSink:
    """A recording sink keeping the events it is handed (the rest is dropped, like the null sink)."""

    def __init__(self):
        from server.live.sink import NullSink

        self._null = NullSink()
        self.events: list[tuple[str, str, dict]] = []
        self.raw = self._null.raw
        self.orientations = self._null.orientations
        self.frame = self._null.frame
        self.set_config = self._null.set_config

    def event(self, suit, kind, data=None, time_ns=None):
        self.events.append((suit, kind, dict(data or {})))


def _sample(ing, suit, segment, seq, t_us, recv, clock=1):
    return ing.handle_payload(f"bodycap/{suit}/imu/{segment}", _batch(seq, [t_us], clock=clock), recv)


def test_keys_a_server_does_not_expect_are_counted_and_dropped_without_creating_any_state():
    rt = Runtime(None, RuntimeConfig(preset="arm", max_suits=2, allowed_suits=("s1", "s2", "s3")))
    ing = rt.ingest
    assert _sample(ing, "s1", "torso", 0, 10, 100.0)                  # a segment of the arm model
    assert not _sample(ing, "s1", "thigh_l", 0, 10, 100.0)            # not in the suit's body model
    assert not _sample(ing, "evil", "torso", 0, 10, 100.0)            # not on the allow-list
    assert _sample(ing, "s2", "hand_r", 0, 10, 100.0)
    assert not _sample(ing, "s3", "torso", 0, 10, 100.0)              # a third suit: over the cap
    assert not ing.handle_liveliness("bodycap/s3/node/torso", True, 100.0)
    assert len(rt.queue) == 2
    rt.process(rt.queue.drain(0.0))
    assert rt.registry.names() == ["s1", "s2"] and rt.bank.n == 2
    assert set(rt.registry.require("s1").segments) == {"torso"}
    drops = ing.counters.snapshot()
    assert drops[("s1", "thigh_l")] == {"unknown_segment": 1}
    assert drops[("evil", "torso")] == {"unknown_suit": 1}
    assert drops[("s3", "torso")] == {"suit_cap": 2}
    assert ing.counters.rejected_by_reason() == {"unknown_segment": 1, "unknown_suit": 1, "suit_cap": 2}
    assert rt.suit("s1").rejected == {"unknown_segment": 1}
    metrics = rt.metrics()
    assert metrics["rejected_total"] == {"reason=suit_cap": 2.0, "reason=unknown_segment": 1.0,
                                         "reason=unknown_suit": 1.0}


def test_a_server_owning_some_suits_admits_only_those_and_a_body_model_change_admits_its_segments():
    rt = Runtime(None, RuntimeConfig(suits="lab-$*", preset="arm"))
    ing = rt.ingest
    assert not _sample(ing, "other", "torso", 0, 10, 1.0)
    assert _sample(ing, "lab-1", "torso", 0, 10, 1.0)
    rt.process(rt.queue.drain(0.0))
    assert not _sample(ing, "lab-1", "pelvis", 0, 10, 1.0)           # the arm model has no pelvis
    rt.set_body("lab-1", "full_body", 1.8)
    assert _sample(ing, "lab-1", "pelvis", 0, 10, 1.0)
    assert ing.counters.snapshot()[("other", "torso")] == {"unknown_suit": 1}


def test_counts_of_refused_keys_stay_bounded_and_their_sum_stays_exact():
    rt = Runtime(None, RuntimeConfig(max_suits=1))
    ing = rt.ingest
    for k in range(3000):
        _sample(ing, "s1", f"bogus-{k}", 0, 10, 1.0)
        _sample(ing, f"spoof-{k}", "pelvis", 0, 10, 1.0)
    drops = ing.counters.snapshot()
    assert len(drops) <= ing.counters.keep_keys + 2
    total = sum(n for per in drops.values() for n in per.values())
    assert total == 6000 - 1  # the first spoof suit was admitted (the cap is one suit)
    assert ing.counters.rejected_by_reason() == {"unknown_segment": 3000, "suit_cap": 2999}
    assert ing.admitted() == (1, 1) and len(rt.queue) == 1


def test_the_queue_is_bounded_in_bytes_and_overload_is_counted():
    q = WorkQueue(max_bytes=20_000)
    ing = Ingest(q)
    accepted = sum(ing.handle_payload("bodycap/s1/imu/pelvis", _batch(i, [10 * i + 10]), 0.0) for i in range(100))
    assert 0 < accepted < 100 and q.bytes <= 20_000
    assert ing.counters.snapshot()[("s1", "pelvis")] == {"overload": 100 - accepted}
    assert len(q.drain(0.0)) == accepted and q.bytes == 0


def test_silent_segments_are_evicted_their_filter_reused_and_quiet_suits_are_no_longer_walked():
    sink = _EventSink()
    rt = Runtime(None, RuntimeConfig(preset="arm", evict_after_s=30.0, stale_after_s=0.05), recorder=sink)
    ing = rt.ingest
    t0 = time.time()
    for i in range(120):  # past probation: an established stream
        assert _sample(ing, "s1", "torso", i, 10_000 * i, t0 + 0.01 * i)
    assert _sample(ing, "s2", "torso", 0, 10, t0)  # one stray message
    rt.process(rt.queue.drain(0.0))
    assert rt.bank.n == 2
    now = time.monotonic()
    assert len(rt.tick(time.time())) == 2  # frames while fresh
    rt.registry.sweep(now)
    assert set(rt.registry.suits) == {"s1", "s2"}

    def last_frames_sent():  # both stale: one last frame each shows it
        rt.tick(time.time())
        return not any(s.last_had_fresh for s in rt.registry.suits.values())

    assert wait_until(last_frames_sent, 5.0)
    rt.registry.sweep(time.monotonic())  # then the frame thread no longer walks them
    assert set(rt.registry.parked) == {"s1", "s2"} and rt.registry.suits == {}
    assert rt.tick(time.time()) == []
    assert rt.suit("s1").segments[0].status == "stale"   # still in the status while parked
    rt.registry.sweep(now + 6.0)  # the stray message is forgotten after the probation time
    assert rt.registry.names() == ["s1"] and ing.admitted() == (1, 1)
    assert sink.events == [("s2", "node_leave", {"segment": "torso", "reason": "evicted"})]
    rt.registry.sweep(now + 31.0)  # the established one after evict_after_s, then its suit
    assert rt.registry.names() == [] and ing.admitted() == (0, 0)
    assert rt.registry.evicted_segments == 2 and rt.registry.evicted_suits == 2
    with pytest.raises(Exception):
        rt.suit("s1")
    # a new stream gets a freed filter instance (reset): the bank does not grow
    assert _sample(ing, "s3", "hand_r", 0, 10, time.time())
    rt.process(rt.queue.drain(0.0))
    assert rt.bank.n == 2 and rt.suit("s3").segments[-1].samples == 1
    assert rt.metrics()["segments_evicted_total"] == 2.0


def test_a_second_source_on_a_held_segment_is_dropped_and_flagged_and_the_holder_keeps_its_filter():
    rt = Runtime(None, RuntimeConfig(preset="arm"))
    ing = rt.ingest
    t0 = time.time()
    assert _sample(ing, "s1", "torso", 0, 1_000, t0, clock=1)
    rt.process(rt.queue.drain(0.0))
    seg = rt.registry.require("s1").segments["torso"]
    aligner = seg.aligner
    for i in range(1, 20):  # the holder and a second node (another clock id) interleaved
        assert _sample(ing, "s1", "torso", i, 1_000 + 10_000 * i, t0 + 0.01 * i, clock=1)
        assert not _sample(ing, "s1", "torso", i, 5_000_000 + 10_000 * i, t0 + 0.01 * i, clock=2)
    # held back for a moment (the holder's token could be on its way out), then dropped
    assert _sample(ing, "s1", "torso", 20, 1_000 + 10_000 * 20, t0 + 0.45, clock=1)
    rt.process(rt.queue.drain(0.0))
    assert seg.aligner is aligner and seg.samples == 21  # never reset, never fused the other one
    stats = next(g for g in rt.suit("s1").segments if g.name == "torso")
    assert stats.conflict and stats.drops == {"duplicate_source": 19}
    assert not next(g for g in rt.suit("s1").segments if g.name == "hand_r").conflict
    # the holder silent past the stale time: the other source takes the segment over (a reset)
    late = t0 + 0.45 + rt.config.stale_after_s + 0.01
    assert _sample(ing, "s1", "torso", 100, 9_000_000, late, clock=2)
    (item,) = rt.queue.drain(0.0)
    assert item.restarted
    rt.process([item])
    assert seg.aligner is not aligner
    # a third source held back, then the holder's token vanishes: the held batch comes first
    assert not _sample(ing, "s1", "torso", 0, 10, late + 0.01, clock=3)
    assert ing.handle_liveliness("bodycap/s1/node/torso", False, late + 0.02)
    assert _sample(ing, "s1", "torso", 1, 10_010, late + 0.03, clock=3)
    taken = [i for i in rt.queue.drain(0.0) if hasattr(i, "batch")]
    assert [(i.batch.seq, i.restarted) for i in taken] == [(0, True), (1, False)]
    assert not ing.conflicts("s1", now=late + 3.0)


def test_the_clock_aligner_re_anchors_within_a_second_after_either_clock_steps():
    from server.live.clock import ClockAligner

    rng = np.random.default_rng(4)
    server0, node0 = 1_765_000_000.0, 50_000_000
    true_s = server0 + np.arange(0.0, 16.0, 0.01)
    delay = 0.0003 + rng.exponential(0.003, len(true_s))
    after = true_s >= server0 + 8.0
    for clock, step in (("server", 0.05), ("server", 0.4), ("server", -0.2), ("node", 0.3), ("node", -0.3),
                        ("node", -0.05)):
        node_us = np.round(node0 + (true_s - server0) * 1e6).astype(np.int64)
        truth = true_s.copy()
        arrival = true_s + delay
        if clock == "server":  # the server clock steps: arrivals and the right answer move with it
            arrival[after] += step
            truth[after] += step
        else:                  # the node clock steps: its stamps move, the right answer does not
            node_us[after] += int(step * 1e6)
        aligner = ClockAligner()
        err = np.empty(len(true_s))
        for i, (n, a) in enumerate(zip(node_us.tolist(), arrival.tolist())):
            aligner.observe(n, a)
            err[i] = abs(aligner.to_server(n) - truth[i]) * 1e3
        since = true_s - (server0 + 8.0)
        assert aligner.steps == 1 and aligner.resets == 0, (clock, step)
        assert err[(since > -7.0) & (since < 0)].max() < 2.0, (clock, step)
        assert err[since >= 1.05].max() < 2.0, (clock, step, err[since >= 1.05].max())


def test_a_source_that_follows_a_holder_without_its_token_leaving_gets_every_batch_once_it_is_stale():
    rt = Runtime(None, RuntimeConfig(preset="arm"))
    ing = rt.ingest
    t0 = time.time()
    for i in range(10):  # the holder streams, then stops (its token's DELETE never seen)
        assert _sample(ing, "s1", "torso", i, 10_000 * i, t0 + 0.01 * i, clock=1)
    for i in range(30):  # a successor (e.g. the same file replayed again): held back
        assert not _sample(ing, "s1", "torso", i, 10_000 * i, t0 + 0.1 + 0.001 * i, clock=2)
    assert len(rt.queue) == 10
    ing.settle(t0 + 0.09 + rt.config.stale_after_s / 2)  # the holder may still be there
    assert len(rt.queue) == 10
    ing.settle(t0 + 0.1 + rt.config.stale_after_s)  # silent past the stale time: handed over
    taken = rt.queue.drain(0.0)[10:]
    assert [(i.batch.clock_id, i.batch.seq, i.restarted) for i in taken] == \
        [(2, 0, True)] + [(2, k, False) for k in range(1, 30)]
    assert ing.counters.snapshot() == {}
