"""Property-based run of schemathesis against the OpenAPI: no input makes the API answer 500,
and every answer matches the documented status codes and schemas.

The live streams are left out (the WebSocket is not in OpenAPI; the SSE route never ends by
design).  The session store is the real recorder on a temporary directory.  Both tokens are
configured and requests carry the admin token, so schemathesis's auth checks (missing or wrong
credentials must get 401/403) run too.
"""

from __future__ import annotations

import pytest

schemathesis = pytest.importorskip("schemathesis", reason="schemathesis is in the dev extras")

from hypothesis import HealthCheck, settings  # noqa: E402

from api import HttpServer, create_app  # noqa: E402
from api_synthetic import SyntheticView  # noqa: E402


ADMIN = "schemathesis-admin-token"
READ = "schemathesis-read-token"


def test_no_input_makes_the_api_fail_or_break_its_schema(tmp_path):
    from hypothesis import given

    from server.offline.service import RecordedSessions
    from server.session.recorder import Recorder

    view = SyntheticView(rate_hz=50).start()
    recorder = Recorder(tmp_path / "sessions")
    server = HttpServer(create_app(view, sessions=RecordedSessions(recorder, recorder.sessions_dir), admin_token=ADMIN, read_token=READ),
                        "127.0.0.1", 0).start()
    failures = []
    tested = []
    try:
        schema = schemathesis.openapi.from_url(server.url + "/openapi.json").exclude(path_regex=r"/events$")
        for result in schema.get_all_operations():
            operation = result.ok()
            tested.append(f"{operation.method.upper()} {operation.path}")

            @given(case=operation.as_strategy())
            @settings(max_examples=50, deadline=None, suppress_health_check=list(HealthCheck), database=None)
            def run(case):
                case.call_and_validate(headers={"Authorization": f"Bearer {ADMIN}"})

            try:
                run()
            except Exception as exc:  # noqa: BLE001 — collected, reported below
                failures.append(f"{operation.method.upper()} {operation.path}: {exc}")
    finally:
        server.stop()
        recorder.close()
        view.stop()
    assert len(tested) >= 10, tested
    assert not failures, "\n\n".join(failures)
