"""Fuzzing with schemathesis against the live server's own OpenAPI: no 5xx, no response that breaks
the schema it declares, for a bounded number of generated requests per operation."""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from service_helpers import TOKEN, images, make_repo, pngs, running, settings_for

schemathesis = pytest.importorskip("schemathesis")
from schemathesis.checks import not_a_server_error  # noqa: E402
from schemathesis.specs.openapi.checks import response_schema_conformance  # noqa: E402

EXAMPLES = 25  # per operation: ~300 requests in all, about 10 s


def test_generated_requests_get_no_5xx_and_conform(tmp_path: Path) -> None:
    repo = make_repo(tmp_path, versions=2)
    with running(settings_for(repo)) as server:
        with server.client() as client:
            client.put("/v1/goals/known", json={"image": pngs(images(1))[0]})
        schema = schemathesis.openapi.from_url(f"{server.url}/openapi.json")
        failures: list[str] = []
        statuses: dict[int, int] = {}
        operations = [result.ok() for result in schema.get_all_operations()]
        assert len(operations) >= 10
        for operation in operations:

            @settings(
                max_examples=EXAMPLES,
                deadline=None,
                database=None,
                suppress_health_check=list(HealthCheck),
                derandomize=True,
            )
            @given(case=operation.as_strategy())
            def run(case: object) -> None:
                headers = {"Authorization": f"Bearer {TOKEN}"}
                response = case.call(base_url=server.url, headers=headers)  # type: ignore[attr-defined]
                statuses[response.status_code] = statuses.get(response.status_code, 0) + 1
                try:
                    case.validate_response(  # type: ignore[attr-defined]
                        response, checks=[not_a_server_error, response_schema_conformance], headers=headers
                    )
                except Exception as exc:
                    label = case.operation.label  # type: ignore[attr-defined]
                    failures.append(f"{label}: {response.status_code}: {str(exc)[:400]}")

            run()
        with server.client() as client:
            assert client.get("/readyz").status_code == 200
    assert not failures, "\n".join(failures[:5])
    print(f"schemathesis: {sum(statuses.values())} requests, statuses {sorted(statuses.items())}")
    assert 200 in statuses and sum(statuses.values()) >= 5 * len(operations), statuses
