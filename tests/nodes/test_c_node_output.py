"""What bodycap-c-node sends, recorded to a file (``--connect record:FILE``) instead of zenoh.

Golden vectors: samples of every ``tests/vectors`` vector go through the C node (CSV source) and
come out as the same bytes as the vector (batches of up to 64 samples: longer vectors are
compared with the Python encoder on the same chunks).  The simulator is deterministic and
plausible; NaN and saturated values are passed through for the server to judge; bad segment
lists are refused at start with the reason.
"""

from __future__ import annotations

import json
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest

from server.protocol import wire

REPO = Path(__file__).resolve().parents[2]
VECTORS = REPO / "tests" / "vectors"
MAX_BATCH = 64  # BODYCAP_NODE_MAX_BATCH


def read_records(path: Path) -> list[tuple[str, bytes]]:
    data = path.read_bytes()
    out, at = [], 0
    while at < len(data):
        (klen,) = struct.unpack_from("<H", data, at)
        key = data[at + 2:at + 2 + klen].decode()
        at += 2 + klen
        (plen,) = struct.unpack_from("<I", data, at)
        out.append((key, data[at + 4:at + 4 + plen]))
        at += 4 + plen
    return out


def run_node(c_node: Path, *args: str, timeout: float = 30.0) -> subprocess.CompletedProcess:
    return subprocess.run([str(c_node), *args], capture_output=True, text=True, timeout=timeout)


def value(x) -> str:
    return repr(float(np.float32(float(x)))) if not isinstance(x, str) else x


def test_c_node_batches_are_the_golden_vectors_byte_for_byte(c_node, tmp_path):
    checked = 0
    for doc in (json.loads(p.read_text()) for p in sorted(VECTORS.glob("*.json"))):
        has_mag = doc["mag"] is not None
        lines = []
        for i, t in enumerate(doc["t_us"]):
            fields = ["seg", str(t)] + [value(v) for v in doc["gyr"][i] + doc["acc"][i]]
            fields += [value(v) for v in doc["mag"][i]] if has_mag else []
            lines.append(",".join(fields))
        csv = tmp_path / f"{doc['name']}.csv"
        csv.write_text("\n".join(lines) + "\n")
        out = tmp_path / f"{doc['name']}.rec"
        n = len(doc["t_us"])
        batch = min(n, MAX_BATCH)
        run = run_node(c_node, "--suit", "vec", "--segments", "seg", "--connect", f"record:{out}",
                       "--source", f"csv:{csv}", "--rate", "5000", "--batch", str(batch),
                       "--clock-id", str(doc["clock_id"]), "--first-seq", str(doc["seq"]),
                       *([] if has_mag else ["--no-mag"]))
        assert run.returncode == 0, run.stderr
        records = read_records(out)
        assert {k for k, _ in records} == {"bodycap/vec/imu/seg"}
        payloads = [p for _, p in records]
        if n <= MAX_BATCH:
            assert payloads == [bytes.fromhex(doc["hex"])], doc["name"]
        else:
            ref = wire.decode_batch(bytes.fromhex(doc["hex"]))
            expected = [wire.encode_batch(ref.clock_id, (ref.seq + a) % 2**64, ref.t_us[a:a + batch],
                                          ref.gyr[a:a + batch], ref.acc[a:a + batch],
                                          None if ref.mag is None else ref.mag[a:a + batch])
                        for a in range(0, n, batch)]
            assert payloads == expected, doc["name"]
        checked += 1
    assert checked >= 6


def sim_records(c_node, tmp_path, name, *extra):
    out = tmp_path / f"{name}.rec"
    run = run_node(c_node, "--suit", "sim", "--segments", "pelvis,thigh_l,foot_r", "--connect", f"record:{out}",
                   "--rate", "2000", "--batch", "10", "--samples", "400", "--clock-id", "99", "--seed", "5", *extra)
    assert run.returncode == 0, run.stderr
    return run, read_records(out)


def by_segment(records):
    segs: dict[str, list[wire.Batch]] = {}
    for key, payload in records:
        segs.setdefault(key.rsplit("/", 1)[1], []).append(wire.decode_batch(payload))
    return segs


def test_simulator_is_deterministic_plausible_and_encoded_like_python(c_node, tmp_path):
    _, first = sim_records(c_node, tmp_path, "a")
    _, second = sim_records(c_node, tmp_path, "b")
    a, b = by_segment(first), by_segment(second)
    assert set(a) == {"pelvis", "thigh_l", "foot_r"}
    for seg, batches in a.items():
        t = np.concatenate([x.t_us for x in batches])
        assert len(t) >= 400 and np.all(np.diff(t) == 500), "2000 Hz: 500 µs apart"
        seqs = [x.seq for x in batches]
        assert seqs == list(range(0, 10 * len(batches), 10)) and {x.clock_id for x in batches} == {99}
        gyr = np.concatenate([x.gyr for x in batches])
        acc = np.concatenate([x.acc for x in batches])
        mag = np.concatenate([x.mag for x in batches])
        other = np.concatenate([x.gyr for x in b[seg]])[:len(gyr)]
        assert np.array_equal(gyr[:len(other)], other), "same seed, same samples"
        assert np.allclose(np.linalg.norm(acc, axis=1), 9.81, atol=0.2), "gravity only: a swing, no travel"
        assert np.allclose(np.linalg.norm(mag, axis=1), np.hypot(20, 40), atol=1.5)
        assert 0.1 < np.abs(gyr[:, 0]).max() < 5.0 and np.abs(gyr[:, 1:]).max() < 0.05
        for x in batches:  # the C encoder and the Python encoder agree on these samples
            assert wire.encode_batch(x.clock_id, x.seq, x.t_us, x.gyr, x.acc, x.mag) == \
                next(p for k, p in first if wire.decode_batch(p).seq == x.seq and k.endswith("/" + seg))
    assert not np.array_equal(np.concatenate([x.gyr for x in a["pelvis"]]),
                              np.concatenate([x.gyr for x in a["thigh_l"]])[:len(np.concatenate([x.gyr for x in a["pelvis"]]))])


def test_nan_and_saturated_values_are_passed_through_for_the_server_to_judge(c_node, tmp_path):
    _, nan = sim_records(c_node, tmp_path, "nan", "--fault", "nan")
    pelvis = [wire.decode_batch(p) for k, p in nan if k.endswith("/pelvis")]
    assert sum(b.dropped for b in pelvis) >= 40, "every 10th pelvis sample has a NaN gyroscope: the decoder drops it"
    assert all(b.dropped == 0 for k, p in nan if not k.endswith("/pelvis") for b in [wire.decode_batch(p)])
    _, sat = sim_records(c_node, tmp_path, "sat", "--fault", "saturate")
    acc = np.concatenate([wire.decode_batch(p).acc for k, p in sat if k.endswith("/pelvis")])
    full = np.isclose(np.abs(acc), 156.9064, atol=1e-3).all(axis=1)
    assert full.sum() >= 40 and np.all(np.flatnonzero(full) % 10 == 9)


@pytest.mark.parametrize("segments, reason", [
    ("pelvis,torso,pelvis", "duplicate segment 'pelvis'"),
    ("pelvis,Torso", "invalid segment name 'Torso'"),
    ("pelvis,,torso", "invalid segment name ''"),
    ("a" * 65, "invalid segment name"),
    ("pelvis,torso/x", "invalid segment name 'torso/x'"),
])
def test_a_bad_segment_list_is_refused_at_start_with_the_reason(c_node, tmp_path, segments, reason):
    run = run_node(c_node, "--suit", "lab", "--segments", segments, "--connect", f"record:{tmp_path / 'x.rec'}",
                   "--duration", "1", timeout=10)
    assert run.returncode == 2 and reason in run.stderr and "refused" in run.stderr, run.stderr
    assert not (tmp_path / "x.rec").exists(), "nothing was sent"


def test_a_bad_suit_name_is_refused(c_node, tmp_path):
    run = run_node(c_node, "--suit", "Lab!", "--segments", "pelvis", "--connect", f"record:{tmp_path / 'x.rec'}",
                   timeout=10)
    assert run.returncode == 2 and "invalid suit name" in run.stderr


def test_the_build_says_what_is_missing_without_zenoh_pico(tmp_path):
    from c_node_helpers import build_c_node

    run = build_c_node({"ZENOH_PICO_DIR": str(tmp_path / "nowhere"), "ZENOH_PICO_TARBALL": ""})
    assert run.returncode == 3 and "ZENOH_PICO_DIR" in run.stderr and "does not exist" in run.stderr, run.stderr
    run = build_c_node({"ZENOH_PICO_DIR": "", "ZENOH_PICO_TARBALL": str(tmp_path / "zenoh-pico-1.9.0.tar.gz")})
    assert run.returncode == 3 and "zenoh-pico not found" in run.stderr and "ZENOH_PICO_DIR" in run.stderr, run.stderr
