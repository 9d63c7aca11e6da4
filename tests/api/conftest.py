"""Fixtures of the API tests: a synthetic runtime view and a real uvicorn server on loopback."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from api_synthetic import SyntheticView  # noqa: E402

from api import HttpServer, create_app  # noqa: E402


@pytest.fixture
def view():
    v = SyntheticView().start()
    yield v
    v.stop()


@pytest.fixture
def serve():
    """``serve(view, **create_app_options) -> HttpServer`` started on a free loopback port."""
    servers = []

    def start(view, **options):
        server = HttpServer(create_app(view, **options), "127.0.0.1", 0).start()
        servers.append(server)
        return server

    yield start
    for server in servers:
        server.stop()
