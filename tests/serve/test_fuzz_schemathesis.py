"""Fuzz the live server with schemathesis against its own OpenAPI schema (bounded: ~50 examples per operation
and mode): no 5xx except a 503 at capacity, every error is JSON {"detail": str}, and the server stays up."""

import pytest
import requests

schemathesis = pytest.importorskip("schemathesis", reason="fuzz test needs schemathesis (pip install schemathesis)")
from hypothesis import HealthCheck, Phase, given, settings  # noqa: E402
from hypothesis.errors import Unsatisfiable  # noqa: E402

MAX_EXAMPLES = 50


def test_fuzz_openapi_no_500(server):
    from schemathesis import GenerationMode

    schema = schemathesis.openapi.from_url(server.url + "/openapi.json")
    ops = [r.ok() for r in schema.get_all_operations()]
    assert {op.path for op in ops} >= {"/v1/estimate", "/v1/health", "/v1/objects"}
    seen: dict[int, int] = {}
    session = requests.Session()
    for op in ops:
        for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE):

            @given(case=op.as_strategy(generation_mode=mode))
            @settings(max_examples=MAX_EXAMPLES, deadline=None, database=None, derandomize=True,
                      phases=[Phase.explicit, Phase.generate], suppress_health_check=list(HealthCheck))
            def run(case):
                r = case.call(base_url=server.url, session=session, timeout=30)
                seen[r.status_code] = seen.get(r.status_code, 0) + 1
                assert r.status_code < 500 or r.status_code == 503, (case.as_curl_command(), r.text[:300])
                if r.status_code >= 400:
                    body = r.json()
                    assert isinstance(body.get("detail"), str), r.text[:300]

            try:
                run()
            except Unsatisfiable:
                assert mode == GenerationMode.NEGATIVE  # no invalid input exists for a parameterless GET
    assert requests.get(server.url + "/v1/health", timeout=10).json()["status"] == "ok"
    print("schemathesis status counts:", dict(sorted(seen.items())))
    assert sum(seen.values()) >= MAX_EXAMPLES
