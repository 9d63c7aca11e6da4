"""The reliability suite (docs/reliability.md): attacks and failures on a live server, bounded in time.

Every test runs a fast size by default (part of ``make test``); ``BODYCAP_RELIABILITY=full``
(``make reliability``) runs the full sizes and the tests marked ``slow``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # pipeline_helpers

from reliability_helpers import FULL  # noqa: E402


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: a long reliability test, run by `make reliability` only")


def pytest_collection_modifyitems(config, items):
    if FULL:
        return
    skip = pytest.mark.skip(reason="long reliability test: run `make reliability` (BODYCAP_RELIABILITY=full)")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)
