"""The C99 encoder in clients/c/ reproduces every golden vector byte for byte.

Builds clients/c/test_vectors.c with the system compiler (``cc -std=c99 -Wall -Wextra -Werror``)
into a temporary folder and runs it on the vectors' inputs, which this test writes as plain text
(floats as their float32 bit patterns) so the C side needs no JSON parser.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
C_DIR = ROOT / "clients" / "c"
VECTORS = ROOT / "tests" / "vectors"
CC = shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")


def bits(row) -> str:
    return " ".join(f"{int(np.float32(float(v)).view(np.uint32)):08x}" for v in row)


def write_inputs(path: Path) -> int:
    lines = ["bodycap-wire-vectors 1"]
    docs = [json.loads(p.read_text()) for p in sorted(VECTORS.glob("*.json"))]
    for d in docs:
        has_mag = d["mag"] is not None
        lines.append(f"vector {d['name']} {d['clock_id']} {d['seq']} {len(d['t_us'])} {int(has_mag)}")
        for i, t in enumerate(d["t_us"]):
            fields = [str(t), bits(d["gyr"][i]), bits(d["acc"][i])] + ([bits(d["mag"][i])] if has_mag else [])
            lines.append(" ".join(fields))
    lines.append("end")
    path.write_text("\n".join(lines) + "\n")
    return len(docs)


@pytest.fixture(scope="module")
def program(tmp_path_factory):
    if CC is None:
        pytest.skip("no C compiler (cc, gcc or clang) on PATH: the C encoder test needs one")
    out = tmp_path_factory.mktemp("c_encoder") / "test_vectors"
    cmd = [CC, "-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O2", "-o", str(out),
           str(C_DIR / "test_vectors.c"), str(C_DIR / "bodycap_wire.c")]
    build = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert build.returncode == 0, f"compile failed:\n{build.stderr}"
    return out


def test_c_encoder_reproduces_every_golden_vector(program, tmp_path):
    n = write_inputs(tmp_path / "inputs.txt")
    run = subprocess.run([str(program), str(tmp_path / "inputs.txt"), str(VECTORS)],
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stdout + run.stderr
    assert f"{n} vectors, 0 failures" in run.stdout and run.stdout.count("\nok ") + 1 >= n


def test_c_test_program_fails_on_a_corrupted_vector(program, tmp_path):
    vectors = tmp_path / "vectors"
    shutil.copytree(VECTORS, vectors)
    victim = vectors / "walk_100_mag.bin"
    data = bytearray(victim.read_bytes())
    data[100] ^= 0x01
    victim.write_bytes(bytes(data))
    write_inputs(tmp_path / "inputs.txt")
    run = subprocess.run([str(program), str(tmp_path / "inputs.txt"), str(vectors)],
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 1 and "FAIL walk_100_mag: byte 100" in run.stdout
