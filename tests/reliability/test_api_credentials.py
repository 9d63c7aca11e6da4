"""API fuzz at all three credential levels: schemathesis over the whole OpenAPI, no, read and admin token.

The app runs with both tokens configured over the synthetic runtime view of the API tests and the
real recorder and session service on a temporary folder.  For each operation (the never-ending SSE route left out) and
each credential level, schemathesis draws N cases (5; 100 under ``make reliability``) and checks
every answer: no 5xx, status code documented, body matching the documented schema (and the
auth checks of schemathesis: missing or wrong credentials must be refused).
"""

from __future__ import annotations

import sys
from collections import Counter
from pathlib import Path

import pytest

schemathesis = pytest.importorskip("schemathesis", reason="schemathesis is in the dev extras")

from hypothesis import HealthCheck, given, settings  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "api"))  # api_synthetic

from reliability_helpers import FULL, report  # noqa: E402

ADMIN = "reliability-admin-token"
READ = "reliability-read-token"
EXAMPLES = 100 if FULL else 5
# Findings reported and not yet fixed, each (method path, schemathesis message): kept out of the
# verdict but counted and printed.  None open.
KNOWN: set[tuple[str, str]] = set()
LEVELS = {"none": {}, "read": {"Authorization": f"Bearer {READ}"}, "admin": {"Authorization": f"Bearer {ADMIN}"}}


def _runner(operation, level: str, headers: dict, codes: Counter):
    @given(case=operation.as_strategy())
    @settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck), database=None)
    def run(case):
        response = case.call_and_validate(headers=headers)
        codes[(level, response.status_code // 100)] += 1
        assert response.status_code < 500, f"{level}: {response.status_code}"

    return run


def test_every_operation_at_every_credential_level_keeps_its_schema_and_never_answers_5xx(tmp_path):
    from api import HttpServer, create_app
    from api_synthetic import SyntheticView
    from server.offline.service import RecordedSessions
    from server.session.recorder import Recorder

    view = SyntheticView(rate_hz=50).start()
    recorder = Recorder(tmp_path / "sessions")
    server = HttpServer(create_app(view, sessions=RecordedSessions(recorder, recorder.sessions_dir),
                                   admin_token=ADMIN, read_token=READ), "127.0.0.1", 0).start()
    failures: list[str] = []
    known: list[str] = []
    codes: Counter = Counter()
    operations = 0
    try:
        schema = schemathesis.openapi.from_url(server.url + "/openapi.json").exclude(path_regex=r"/events$")
        for result in schema.get_all_operations():
            operation = result.ok()
            operations += 1
            for level, headers in LEVELS.items():
                run = _runner(operation, level, headers, codes)
                try:
                    run()
                except (Exception, BaseExceptionGroup) as exc:  # noqa: BLE001 — collected, reported below
                    name = f"{operation.method.upper()} {operation.path}"
                    inner = [str(e) for e in getattr(exc, "exceptions", [exc])]
                    if all(any(op == name and msg in text for op, msg in KNOWN) for text in inner):
                        known.append(f"[{level}] {name}")
                        continue
                    failures.append(f"[{level}] {operation.method.upper()} {operation.path}: {exc}\n"
                                    + "\n".join(str(e).strip() for e in getattr(exc, "exceptions", [])))
    finally:
        server.stop()
        recorder.close()
        view.stop()
    figures = {f"{level}_{k}xx": n for (level, k), n in sorted(codes.items())}
    report("api_credentials", operations=operations, examples_per_level=EXAMPLES, calls=sum(codes.values()),
           failures=len(failures), known_findings=known, **figures)
    assert operations >= 10
    assert not any(k == 5 for _, k in codes), codes
    assert not failures, "\n\n".join(failures)
