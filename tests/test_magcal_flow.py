"""The magnetometer-calibration flow around ``estimators.magcal``: ``bodycap magcal`` on a
recording, live installation and fitting through the HTTP API, the recorded ``magcal`` event
and configuration, and reprocessing that applies it.

A sensor is simulated with numpy (a hand-turned path, ``tests/estimators/test_magcal.py``), its
magnetometer read through a known hard- and soft-iron distortion.  Everything else is real: the
``bodycap`` command as a child process, a :class:`server.live.runtime.Runtime` fed wire payloads
through its ingest (as zenoh hands them over), the API on uvicorn on loopback, the Recorder
writing MCAP files.
"""

from __future__ import annotations

import json
import subprocess
import time

import httpx
import numpy as np
import pytest

from api import HttpServer, create_app
from estimators import quaternion as quat
from estimators.frames import GRAVITY
from server.live.config import RuntimeConfig
from server.live.runtime import Runtime
from server.protocol import keys, wire
from server.session import layout
from server.session.load import load_session
from server.session.recorder import Recorder
from tests.estimators.test_magcal import distortion, expected_matrix, field_in_sensor, hand_turned
from tests.pipeline_helpers import REPO, bodycap_command

SUIT = "s1"
SEG = "forearm_r"     # turned through all directions
STILL = "hand_r"      # turned about one axis only: not enough directions
RATE = 100.0
TOKEN = "admin-secret"


class Sensor:
    """A simulated sensor: orientation (N,4) sensor-to-earth, gyro, accelerometer, true and
    distorted magnetometer, node time."""

    def __init__(self, rng, n, S, o, *, still=False, one_axis=False, t0_us=1_000_000, rms_rad_s=1.2):
        q0 = quat.normalize(np.array([0.9, 0.1, 0.3, 0.2]))
        if still:
            self.q = np.tile(q0, (n, 1))
            w = np.zeros((n, 3))
        elif one_axis:  # about the sensor's z axis at 0.8 rad/s
            w = np.tile([0.0, 0.0, 0.8], (n, 1))
            self.q = quat.multiply(np.broadcast_to(q0, (n, 4)), quat.exp_map(w * (np.arange(n)[:, None] / RATE)))
        else:
            self.q, w = hand_turned(rng, n, RATE, rms_rad_s=rms_rad_s)
        b = field_in_sensor(self.q)
        self.gyr = w + rng.normal(0.0, 0.003, w.shape)
        g = np.broadcast_to([0.0, 0.0, GRAVITY], (n, 3))
        self.acc = quat.rotate(quat.conjugate(self.q), g) + rng.normal(0.0, 0.03, w.shape)
        self.mag_true = b + rng.normal(0.0, 0.3, b.shape)
        self.mag = b @ S.T + o + rng.normal(0.0, 0.3, b.shape)
        self.t_us = t0_us + np.arange(n, dtype=np.int64) * int(1e6 / RATE)

    def part(self, start, stop):
        """The samples ``start:stop`` as a sensor of their own (the path goes on)."""
        out = object.__new__(Sensor)
        for name in ("q", "gyr", "acc", "mag_true", "mag", "t_us"):
            setattr(out, name, getattr(self, name)[start:stop])
        return out


@pytest.fixture
def distorted():
    rng = np.random.default_rng(3)
    S, o = distortion(rng, symmetric=True)
    return rng, S, o


def feed(rt, segment, sensor, clock, recv0, batch=10, seq0=0):
    """Every ``batch`` samples as one payload through the ingest, fused at once; the segment's
    newest output and the index of its last sample after each payload."""
    outputs = []
    n = len(sensor.t_us)
    for start in range(0, n, batch):
        sl = slice(start, min(n, start + batch))
        p = wire.encode_batch(clock, seq0 + start, sensor.t_us[sl], sensor.gyr[sl], sensor.acc[sl], sensor.mag[sl])
        recv = recv0 + (sensor.t_us[sl][-1] - sensor.t_us[0]) * 1e-6
        assert rt.ingest.handle_payload(keys.imu(SUIT, segment), p, recv)
        rt.process(rt.queue.drain(0.0))
        seg = rt.registry.require(SUIT).segments[segment]
        outputs.append((sl.stop - 1, seg.history.latest.copy()))
    return outputs


def heading_rmse_deg(q, q_ref):
    e = quat.multiply(q, quat.conjugate(q_ref))
    h = np.degrees(2.0 * np.arctan2(np.abs(e[:, 3]), np.abs(e[:, 0])))
    return float(np.sqrt(np.mean(h * h)))


def output_heading_rmse(outputs, sensor, skip_s=8.0):
    keep = [(k, q) for k, q in outputs if k >= skip_s * RATE]
    return heading_rmse_deg(np.array([q for _, q in keep]), sensor.q[[k for k, _ in keep]])


# --- the CLI on a recording -------------------------------------------------------------------------


def record(directory, parts, config=None):
    """Record ``parts`` ``[(segment, sensor, clock id)]`` through the Recorder (receive time =
    sample time + 3 ms); returns the file."""
    t0 = time.time_ns()
    with Recorder(directory, flush_interval_s=0.2, idle_timeout_s=600) as rec:
        rec.set_config(SUIT, {"body_model": "arm", "height_m": 1.75, "frame_rate_hz": 100.0, **(config or {})})
        n = max(len(s.t_us) for _, s, _ in parts)
        for start in range(0, n, 10):
            for segment, s, clock in parts:
                sl = slice(start, min(len(s.t_us), start + 10))
                if sl.start >= sl.stop:
                    continue
                p = wire.encode_batch(clock, start, s.t_us[sl], s.gyr[sl], s.acc[sl], s.mag[sl])
                rec.raw(SUIT, segment, p, wire.decode_batch(p), t0 + int((s.t_us[sl][-1] - s.t_us[0]) * 1e3) + 3_000_000)
    return next(directory.glob(f"{SUIT}_*.mcap"))


def run_cli(*args):
    return subprocess.run(bodycap_command("magcal", *map(str, args)), cwd=REPO, capture_output=True, text=True,
                          timeout=120)


def test_bodycap_magcal_recovers_the_distortion_of_a_recording_and_names_refusals(tmp_path, distorted):
    rng, S, o = distorted
    turned = Sensor(rng, 3000, S, o)
    one_axis = Sensor(rng, 3000, S, o, one_axis=True)
    path = record(tmp_path, [(SEG, turned, 41), (STILL, one_axis, 42)])
    out = tmp_path / "magcal.json"
    proc = run_cli(path, "-o", out)
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(out.read_text())
    assert doc["suit"] == SUIT and list(doc["segments"]) == [SEG]
    entry = doc["segments"][SEG]
    assert entry["clock_id"] == 41
    cal = entry["calibration"]
    assert np.max(np.abs(np.array(cal["offset_ut"]) - o)) < 1.0
    assert np.linalg.norm(np.array(cal["matrix"]) - expected_matrix(S), 2) < 0.01
    assert cal["coverage"] > 0.5
    lines = {line.split(":")[0]: line for line in proc.stdout.splitlines()}
    assert "ok" in lines[SEG] and "coverage" in lines[SEG] and "residual" in lines[SEG] and "field" in lines[SEG]
    assert "refused" in lines[STILL] and "too few directions" in lines[STILL]
    # a window of the first second only: too few directions for the turned segment too
    proc = run_cli(path, "--segment", SEG, "--window", "0:1")
    assert proc.returncode == 1 and "refused" in proc.stdout
    proc = run_cli(path, "--window", "5")
    assert proc.returncode == 2 and "START:END" in proc.stderr


# --- live, through the API --------------------------------------------------------------------------


@pytest.fixture
def live(tmp_path):
    rec = Recorder(tmp_path, flush_interval_s=0.2, idle_timeout_s=600)
    rt = Runtime(None, RuntimeConfig(preset="arm"), recorder=rec)  # fed by the test, no threads
    server = HttpServer(create_app(rt, admin_token=TOKEN), "127.0.0.1", 0).start()
    client = httpx.Client(base_url=server.url, timeout=30.0)
    yield rt, rec, client
    client.close()
    server.stop()
    rt.close()
    rec.close()


ADMIN = {"Authorization": f"Bearer {TOKEN}"}
MAGCAL = f"/api/v1/suits/{SUIT}/segments/{SEG}/magcal"


def test_a_fit_through_the_api_corrects_what_the_filter_sees_and_is_recorded(live, tmp_path, distorted):
    rt, rec, client = live
    rng, S, o = distorted
    path = Sensor(rng, 5500, S, o, rms_rad_s=1.0)
    moving, test = path.part(0, 3000), path.part(3000, 5500)  # the calibration movement, then on
    t0 = time.time()
    feed(rt, SEG, moving, 5, t0)
    # without the admin token nothing is fitted or stored
    assert client.post(MAGCAL + "/fit", params={"seconds": 20}).status_code == 401
    assert client.get(MAGCAL).status_code == 404
    r = client.post(MAGCAL + "/fit", params={"seconds": 20}, headers=ADMIN)
    assert r.status_code == 200, r.text
    shown = r.json()
    assert shown["state"] == "applied" and shown["clock_id"] == 5
    assert np.max(np.abs(np.array(shown["calibration"]["offset_ut"]) - o)) < 1.0
    assert client.get(MAGCAL).json()["calibration"] == shown["calibration"]
    status = {s["name"]: s for s in client.get(f"/api/v1/suits/{SUIT}").json()["segments"]}
    assert status[SEG]["magcal"] == "applied" and status[STILL]["magcal"] is None

    # the same motion into a second runtime without a calibration: heading against the truth
    calibrated = feed(rt, SEG, test, 5, t0 + 30.0, seq0=3000)
    plain_rt = Runtime(None, RuntimeConfig(preset="arm"))
    feed(plain_rt, SEG, moving, 5, t0)
    plain = feed(plain_rt, SEG, test, 5, t0 + 30.0, seq0=3000)
    plain_rt.close()
    with_cal, without = output_heading_rmse(calibrated, test), output_heading_rmse(plain, test)
    assert without > 3.0 and with_cal < 1.5 and with_cal < without / 3, (with_cal, without)

    # recorded: the magcal event and the configuration; reprocessing applies the calibration
    rec.close()
    path = next(tmp_path.glob(f"{SUIT}_*.mcap"))
    data = load_session(path, frames=False, orientations=False)
    events = [e for e in data.events if e["kind"] == "magcal"]
    assert len(events) == 1 and events[0]["data"]["segment"] == SEG and events[0]["data"]["action"] == "install"
    assert data.config["magcal"][SEG]["calibration"] == shown["calibration"]
    from server.offline import reprocess

    fixed = heading_rmse_deg(reprocess.estimate(data).q[SEG][3000 + 800:], test.q[800:])
    del data.metadata[layout.META_CONFIG]["magcal"]  # the same recording without its calibration
    bent = heading_rmse_deg(reprocess.estimate(data).q[SEG][3000 + 800:], test.q[800:])
    assert fixed < 1.5 and bent > 3.0, (fixed, bent)


def test_refusals_store_nothing(live, distorted):
    rt, rec, client = live
    rng, S, o = distorted
    one_axis = Sensor(rng, 1000, S, o, one_axis=True)
    feed(rt, STILL, one_axis, 6, time.time())
    url = f"/api/v1/suits/{SUIT}/segments/{STILL}/magcal"
    # too few directions: the library's reason, 422
    r = client.post(url + "/fit", params={"seconds": 10}, headers=ADMIN)
    assert r.status_code == 422 and "too few directions" in r.json()["message"]
    # a calibration made for another clock id (another node, or before a restart)
    good = {"offset_ut": [1.0, 2.0, 3.0], "matrix": np.eye(3).tolist(), "field_norm_ut": 48.0}
    r = client.put(url, json={"clock_id": 99, "calibration": good}, headers=ADMIN)
    assert r.status_code == 422 and "clock id 99" in r.json()["message"]
    # malformed: not a soft-iron matrix, a field far from the earth's, seconds out of range
    r = client.put(url, json={"clock_id": 6, "calibration": {**good, "matrix": [[5, 0, 0], [0, 1, 0], [0, 0, 1]]}},
                   headers=ADMIN)
    assert r.status_code == 422 and "matrix" in r.json()["message"]
    r = client.put(url, json={"clock_id": 6, "calibration": {**good, "field_norm_ut": 300.0}}, headers=ADMIN)
    assert r.status_code == 422 and "field norm" in r.json()["message"]
    assert client.post(url + "/fit", params={"seconds": 600}, headers=ADMIN).status_code == 422
    # no token, unknown segment, unknown suit
    assert client.put(url, json={"clock_id": 6, "calibration": good}).status_code == 401
    r = client.put(f"/api/v1/suits/{SUIT}/segments/tentacle/magcal", json={"clock_id": 6, "calibration": good},
                   headers=ADMIN)
    assert r.status_code == 404 and r.json()["error"] == "unknown_segment"
    assert client.get(f"/api/v1/suits/nosuch/segments/{STILL}/magcal").status_code == 404
    assert client.get(url).status_code == 404
    assert rt.magcal_store.documents(SUIT) == {}
    # the good one is taken (the node's clock id), then removed
    r = client.put(url, json={"clock_id": None, "calibration": good}, headers=ADMIN)
    assert r.status_code == 200 and r.json()["clock_id"] == 6
    assert client.delete(url, headers=ADMIN).status_code == 204
    assert client.delete(url, headers=ADMIN).status_code == 404
    assert client.get(url).status_code == 404


def test_a_node_restart_leaves_the_calibration_unapplied_and_stale(live, distorted):
    rt, rec, client = live
    rng, S, o = distorted
    a = Sensor(rng, 300, S, o, still=True)
    t0 = time.time()
    feed(rt, SEG, a, 5, t0)
    doc = {"clock_id": 5, "calibration": {"offset_ut": o.tolist(), "matrix": expected_matrix(S).tolist(),
                                          "field_norm_ut": 48.0}}
    assert client.put(MAGCAL, json=doc, headers=ADMIN).status_code == 200
    store = rt.magcal_store
    idx = rt.registry.require(SUIT).segments[SEG].index
    mag = a.mag[:4]
    corrected = store.correct(np.full(4, idx), np.full(4, 5), mag)
    np.testing.assert_allclose(corrected, (mag - o) @ expected_matrix(S).T)
    # the node restarts with another clock id (after the old stream went stale)
    b = Sensor(rng, 300, S, o, still=True, t0_us=9_000_000)
    feed(rt, SEG, b, 8, t0 + 3.0 + rt.config.stale_after_s + 0.5)
    assert rt.ingest.clock_id(SUIT, SEG) == 8
    status = {s.name: s for s in rt.suit(SUIT).segments}
    assert status[SEG].magcal == "stale"
    assert client.get(MAGCAL).json()["state"] == "stale"
    np.testing.assert_array_equal(store.correct(np.full(4, idx), np.full(4, 8), mag), mag)
    # the old document is refused for the new node; a new one for its clock id is applied
    r = client.put(MAGCAL, json=doc, headers=ADMIN)
    assert r.status_code == 422 and "clock id 5" in r.json()["message"]
    assert client.put(MAGCAL, json={**doc, "clock_id": 8}, headers=ADMIN).status_code == 200
    feed(rt, SEG, Sensor(rng, 20, S, o, still=True, t0_us=12_100_000), 8, t0 + 7.0, seq0=300)
    assert client.get(MAGCAL).json()["state"] == "applied"


def test_one_sample_payloads_fill_the_ring_and_a_fit_recovers_the_distortion(distorted):
    rng, S, o = distorted
    s = Sensor(rng, 2500, S, o)
    rt = Runtime(None, RuntimeConfig(preset="arm"))
    t0 = time.time()
    try:
        for k in range(len(s.t_us)):  # one sample per payload, each drain fused at once, as nodes send them
            p = wire.encode_batch(3, k, s.t_us[k:k + 1], s.gyr[k:k + 1], s.acc[k:k + 1], s.mag[k:k + 1])
            assert rt.ingest.handle_payload(keys.imu(SUIT, SEG), p, t0 + k / RATE)
            if k % 7 == 6 or k == len(s.t_us) - 1:
                rt.process(rt.queue.drain(0.0))
        shown = rt.fit_magcal(SUIT, SEG, 25.0)
        assert shown["clock_id"] == 3 and shown["calibration"]["samples"] == 2500 // 4
        assert np.max(np.abs(np.array(shown["calibration"]["offset_ut"]) - o)) < 1.0
        assert np.linalg.norm(np.array(shown["calibration"]["matrix"]) - expected_matrix(S), 2) < 0.01
    finally:
        rt.close()


def test_a_calibration_follows_its_segment_not_its_filter_instance():
    """An evicted segment's filter instance given to another segment: the calibration leaves the
    instance (and waits for its segment's next batch), the ring's rows are dropped."""
    from estimators.magcal import MagCalibration
    from server.live.magcal import MagCalStore
    from server.live.sink import NULL_SINK

    store = MagCalStore(NULL_SINK)
    cal = MagCalibration([10.0, 0.0, 0.0], np.eye(3), 48.0)
    store.install(SUIT, SEG, cal, 5, 0)
    inst, clock, mag = np.array([0]), np.array([5]), np.array([[20.0, 1.0, 2.0]])
    np.testing.assert_allclose(store.correct(inst, clock, mag), [[10.0, 1.0, 2.0]])
    rows, counts = store.ring_rows(inst, np.array([0]))
    store.record(inst[rows], counts, np.array([1_000]), clock[rows], mag[rows])
    assert len(store.recent(0, 5, 10.0)) == 1
    store.rebind({0: (SUIT, SEG)})
    np.testing.assert_allclose(store.correct(inst, clock, mag), [[10.0, 1.0, 2.0]])
    store.rebind({0: (SUIT, STILL)})  # instance 0 now holds another segment
    np.testing.assert_array_equal(store.correct(inst, clock, mag), mag)
    assert store.waiting and len(store.recent(0, 5, 10.0)) == 0
    store.bind_pending([(SUIT, SEG, 3)])  # its segment's next batch, on instance 3
    np.testing.assert_allclose(store.correct(np.array([3]), clock, mag), [[10.0, 1.0, 2.0]])
    assert store.take_resets() == [0, 3] and store.take_resets() == []


# --- live hard-iron tracking ------------------------------------------------------------------------

CLEAN = "upper_arm_r"  # a node whose offset stays


def feed_many(rt, parts, recv0, start, stop, batch=10):
    """Samples ``start:stop`` of each ``(segment, sensor, clock id)`` as payloads of ``batch``
    samples, one drain per batch index (every segment in it); each segment's newest output and
    the index of its last sample after each drain."""
    outputs = {segment: [] for segment, _, _ in parts}
    t_first = parts[0][1].t_us[0]
    for a in range(start, stop, batch):
        sl = slice(a, min(stop, a + batch))
        for segment, s, clock in parts:
            p = wire.encode_batch(clock, a, s.t_us[sl], s.gyr[sl], s.acc[sl], s.mag[sl])
            assert rt.ingest.handle_payload(keys.imu(SUIT, segment), p, recv0 + (s.t_us[sl][-1] - t_first) * 1e-6)
        rt.process(rt.queue.drain(0.0))
        suit = rt.registry.require(SUIT)
        for segment, _, _ in parts:
            outputs[segment].append((sl.stop - 1, suit.segments[segment].history.latest.copy()))
    return outputs


def window_heading_rmse(outputs, sensor, start_s, stop_s):
    keep = [(k, q) for k, q in outputs if start_s * RATE <= k < stop_s * RATE]
    return heading_rmse_deg(np.array([q for _, q in keep]), sensor.q[[k for k, _ in keep]])


CAL_S, RAMP_END_S, END_S = 30.0, 180.0, 380.0


def test_the_installed_offset_follows_a_slow_drift_live_and_in_reprocessing(live, tmp_path, distorted):
    """Three nodes on one real runtime and API: two with the same slowly drifting hard-iron
    offset — one calibration tracking, one installed with ``"track": false`` — and a clean one."""
    rt, rec, client = live
    rng, S, o = distorted
    n = int(END_S * RATE)
    drifting = Sensor(rng, n, S, o, rms_rad_s=1.0)
    t = np.arange(n) / RATE
    drift = np.array([4.0, -3.0, 2.5]) * np.clip((t - CAL_S) / (RAMP_END_S - CAL_S), 0.0, 1.0)[:, None]
    drifting.mag = drifting.mag + drift  # 5.6 µT over 150 s after the calibration movement, then held
    clean = Sensor(rng, n, S, o, rms_rad_s=1.0)
    parts = [(SEG, drifting, 5), (STILL, drifting, 6), (CLEAN, clean, 7)]
    t0 = time.time()
    k0 = int(CAL_S * RATE)
    feed_many(rt, parts, t0, 0, k0)

    def url(segment):
        return f"/api/v1/suits/{SUIT}/segments/{segment}/magcal"

    shown = {}
    for segment in (SEG, CLEAN):
        r = client.post(url(segment) + "/fit", params={"seconds": 25}, headers=ADMIN)
        assert r.status_code == 200, r.text
        shown[segment] = r.json()
    fixed_doc = {"clock_id": 6, "calibration": shown[SEG]["calibration"], "track": False}
    r = client.put(url(STILL), json=fixed_doc, headers=ADMIN)
    assert r.status_code == 200, r.text
    assert r.json()["track"] is False
    r = client.put(url(STILL), json={**fixed_doc, "track": "no"}, headers=ADMIN)
    assert r.status_code == 422
    # at installation the tracked offset is the fitted one: nothing jumps
    for segment in (SEG, CLEAN):
        doc = shown[segment]
        assert doc["track"] is True and doc["tracked_updates"] == 0 and doc["tracked_moved_ut"] == 0.0
        assert doc["offset_tracked_ut"] == doc["calibration"]["offset_ut"]
    fitted = np.array(shown[SEG]["calibration"]["offset_ut"])
    assert np.linalg.norm(fitted - o) < 0.5

    out = feed_many(rt, parts, t0 + 1.0, k0, n)
    got = {segment: client.get(url(segment)).json() for segment, _, _ in parts}
    status = {s["name"]: s for s in client.get(f"/api/v1/suits/{SUIT}").json()["segments"]}
    truth = o + drift[-1]
    tracked = np.array(got[SEG]["offset_tracked_ut"])
    err = float(np.linalg.norm(tracked - truth))
    moved_clean = got[CLEAN]["tracked_moved_ut"]
    print(f"tracked offset {err:.3f} µT from the drifted truth (drift {np.linalg.norm(drift[-1]):.2f} µT); "
          f"clean node moved {moved_clean:.3f} µT; updates {got[SEG]['tracked_updates']}")
    assert err < 0.5, (tracked, truth)
    assert got[SEG]["tracked_updates"] > 0.9 * (n - k0)
    assert status[SEG]["magcal_moved_ut"] == pytest.approx(got[SEG]["tracked_moved_ut"])
    assert abs(status[SEG]["magcal_moved_ut"] - np.linalg.norm(drift[-1])) < 0.5
    assert moved_clean < 0.3
    assert got[STILL]["offset_tracked_ut"] == got[STILL]["calibration"]["offset_ut"]
    assert status[STILL]["magcal_moved_ut"] is None and status[STILL]["magcal"] == "applied"

    # heading: settled after the installation's filter restart, and at the end better than the
    # calibration that does not track
    after_install = window_heading_rmse(out[SEG], drifting, CAL_S + 8.0, CAL_S + 30.0)
    end_tracked = window_heading_rmse(out[SEG], drifting, END_S - 100.0, END_S)
    end_fixed = window_heading_rmse(out[STILL], drifting, END_S - 100.0, END_S)
    end_clean = window_heading_rmse(out[CLEAN], clean, END_S - 100.0, END_S)
    print(f"heading RMSE: after install {after_install:.2f}°, last 100 s tracked {end_tracked:.2f}°, "
          f"not tracked {end_fixed:.2f}°, clean {end_clean:.2f}°")
    assert after_install < 1.5 and end_clean < 1.5
    assert end_tracked < 1.5 and end_tracked < end_fixed / 2, (end_tracked, end_fixed)

    # recorded: track events for the drifting tracked segment, at least 0.5 µT apart; reprocessing
    # tracks again from the fitted offset and ends where the live server ended
    rec.close()
    path = next(tmp_path.glob(f"{SUIT}_*.mcap"))
    data = load_session(path, frames=False, orientations=False)
    track_events = [e["data"] for e in data.events if e["kind"] == "magcal" and e["data"]["action"] == "track"]
    by_seg = {segment: [d for d in track_events if d["segment"] == segment] for segment, _, _ in parts}
    assert len(by_seg[SEG]) >= 5 and not by_seg[STILL]
    offsets = np.array([d["offset_tracked_ut"] for d in by_seg[SEG]])
    assert np.all(np.linalg.norm(np.diff(offsets, axis=0), axis=1) >= 0.5 - 1e-9)
    assert data.config["magcal"][SEG]["track"] is True and data.config["magcal"][STILL]["track"] is False
    from server.offline import reprocess

    est = reprocess.estimate(data)
    offline = np.array(est.magcal_tracked[SEG]["offset_tracked_ut"])
    agree = float(np.linalg.norm(offline - tracked))
    offline_heading = heading_rmse_deg(est.q[SEG][-int(100 * RATE):], drifting.q[-int(100 * RATE):])
    print(f"offline tracked offset {agree:.3f} µT from the live one; offline heading RMSE last 100 s "
          f"{offline_heading:.2f}°")
    assert agree < 0.2 and STILL not in est.magcal_tracked
    assert offline_heading < 1.5
    notes = reprocess.magcal_notes(data, est)
    assert any(SEG in line and "last live record" in line for line in notes)


def test_tracking_in_drains_of_many_ranks_is_the_sequential_rule_and_restarts_from_the_fit():
    """The store's tracking over drains of several rows per instance equals one tracker per
    instance stepped sample after sample; a clock-id change and a new installation restart it
    from the fitted offset; ``track=False`` keeps the fitted one."""
    from estimators import magcal
    from server.live.magcal import MagCalStore
    from server.live.sink import NULL_SINK

    rng = np.random.default_rng(8)
    S, o = distortion(rng, symmetric=True)
    q, _ = hand_turned(rng, 3000, RATE)
    cal = magcal.fit(field_in_sensor(q) @ S.T + o + rng.normal(0.0, 0.3, (3000, 3)))
    shift = np.array([3.0, -2.0, 1.0])
    raw = field_in_sensor(q) @ S.T + o + shift + rng.normal(0.0, 0.3, (3000, 3))
    store = MagCalStore(NULL_SINK)
    store.install(SUIT, SEG, cal, 5, 0)
    store.install(SUIT, STILL, cal, 5, 1)
    store.install(SUIT, CLEAN, cal, 5, 2, track=False)
    ref = [magcal.HardIronTracker(cal, RATE) for _ in range(2)]
    # a drain: 7 rows of instance 0, 3 of instance 1, 5 of instance 2, interleaved at random
    k = [0, 0, 0]
    for _ in range(100):
        inst = rng.permutation(np.repeat(np.arange(3), (7, 3, 5)))
        rank = np.array([np.count_nonzero(inst[:j] == inst[j]) for j in range(len(inst))])
        mag = np.array([raw[k[i] + r] for i, r in zip(inst, rank)])
        for i, count in enumerate((7, 3, 5)):
            k[i] += count
        out = store.correct(inst, np.full(len(inst), 5), mag, rank, np.full(len(inst), 1.0 / RATE))
        for i in range(2):
            np.testing.assert_allclose(out[inst == i], ref[i].update(mag[inst == i]), atol=1e-9)
        np.testing.assert_allclose(out[inst == 2], cal.apply(mag[inst == 2]), atol=1e-9)
    shown = store.shown(SUIT, SEG)
    np.testing.assert_allclose(shown["offset_tracked_ut"], ref[0].offset, atol=1e-9)
    assert shown["tracked_updates"] == ref[0].updates and shown["tracked_moved_ut"] > 0.2
    np.testing.assert_allclose(store.shown(SUIT, STILL)["offset_tracked_ut"], ref[1].offset, atol=1e-9)
    assert store.shown(SUIT, CLEAN)["offset_tracked_ut"] == cal.to_dict()["offset_ut"]
    assert store.moved(SUIT, CLEAN) is None and store.moved(SUIT, SEG) == shown["tracked_moved_ut"]
    # a row of another clock id: not corrected, the tracking starts again from the fit
    one = raw[:1]
    np.testing.assert_array_equal(store.correct(np.array([0]), np.array([9]), one, np.array([0]), np.array([0.01])), one)
    assert store.state(SUIT, SEG) == "stale" and store.moved(SUIT, SEG) == 0.0
    # a new installation starts from its fitted offset
    assert store.moved(SUIT, STILL) > 0.05
    store.install(SUIT, STILL, cal, 5, 1)
    assert store.moved(SUIT, STILL) == 0.0 and store.shown(SUIT, STILL)["tracked_updates"] == 0
