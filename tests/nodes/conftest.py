"""Fixtures of the node tests: the C node built once per session (or skipped with the reason)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tests"))

C_DIR = REPO / "clients" / "c"
C_NODE = C_DIR / "build" / "bodycap-c-node"


def build_c_node(env_extra: dict | None = None) -> subprocess.CompletedProcess:
    """``clients/c/build-node.sh`` (what ``make c-node`` runs) with the caller's environment."""
    env = dict(os.environ, **(env_extra or {}))
    return subprocess.run(["sh", str(C_DIR / "build-node.sh")], capture_output=True, text=True, env=env,
                          timeout=600)


@pytest.fixture(scope="session")
def c_node() -> Path:
    """Path of bodycap-c-node, built here if needed; skips with the build's reason when zenoh-pico,
    cmake or a compiler is missing."""
    run = build_c_node()
    if run.returncode == 3:
        pytest.skip(run.stderr.strip().splitlines()[-1])
    assert run.returncode == 0, run.stdout + run.stderr
    return C_NODE
