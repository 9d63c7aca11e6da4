"""Fixtures of the node tests: the C node built once per session (or skipped with the reason)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tests"))

from c_node_helpers import C_NODE, build_c_node  # noqa: E402  (after the path insert)


@pytest.fixture(scope="session")
def c_node() -> Path:
    """Path of bodycap-c-node, built here if needed; skips with the build's reason when zenoh-pico,
    cmake or a compiler is missing."""
    run = build_c_node()
    if run.returncode == 3:
        pytest.skip(run.stderr.strip().splitlines()[-1])
    assert run.returncode == 0, run.stdout + run.stderr
    return C_NODE
