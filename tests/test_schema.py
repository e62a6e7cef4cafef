"""Schema testing with schemathesis against the service's own OpenAPI (GET /openapi.json).

For every operation, a bounded number of generated requests (valid and invalid by the schema):
no 5xx, and every response matches the schema the route documents (body, content type). The
checks that expect a schema-valid body to be accepted are left out: a string is a valid BVH by
the schema but not by the parser, and the 422 for it is right.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from dmin.service.app import _openapi_schema, create_app
from dmin.service.settings import Settings
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, settings

schemathesis = pytest.importorskip("schemathesis")
from schemathesis.checks import not_a_server_error  # noqa: E402
from schemathesis.specs.openapi.checks import (  # noqa: E402
    content_type_conformance,
    response_schema_conformance,
)

CHECKS = [not_a_server_error, response_schema_conformance, content_type_conformance]
# Examples per operation; ~10 operations, well under a minute on a busy CI machine.
EXAMPLES = 12


@pytest.fixture(scope="module")
def client(onnx_pair: tuple[Path, Path]) -> Iterator[TestClient]:
    settings_ = Settings(
        generator_path=onnx_pair[0], ain_path=onnx_pair[1], warmup=False, max_benchmark_runs=3
    )
    with TestClient(create_app(settings_), raise_server_exceptions=False) as c:
        yield c


# The OpenAPI document does not depend on the model, so it is built at import time (the lazy
# from_fixture loader does not work with this pytest), from an app that never starts.
schema = schemathesis.openapi.from_dict(_openapi_schema(create_app(Settings(warmup=False))))


def _text(value: Any) -> Any:
    if isinstance(value, bytes | str) or hasattr(value, "read"):
        return value
    return (str(value).lower() if isinstance(value, bool) else str(value)).encode()


def _form_parts(files: Any) -> list[tuple[str, Any]]:
    """schemathesis hands httpx some multipart fields as bare ints/bools (also as the content of
    a file part), which httpx cannot encode: it fails inside the test client's receive, and the
    app reports that as a 500. Send each one as text, as a browser does."""
    items = files.items() if isinstance(files, dict) else files
    out = []
    for name, value in items:
        if isinstance(value, tuple):
            out.append((name, (value[0], _text(value[1]), *value[2:])))
        else:
            out.append((name, (None, _text(value))))
    return out


@schema.parametrize()
@settings(
    max_examples=EXAMPLES,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=list(HealthCheck),
)
def test_api_conforms_to_its_schema(case: Any, client: TestClient) -> None:
    if case.path == "/benchmark" and case.query:
        # Runs are bounded by DMIN_MAX_BENCHMARK_RUNS (3 here); larger frame lists still cost.
        case.query = {k: v for k, v in case.query.items() if k != "frames"}
    kwargs = case.as_transport_kwargs(base_url="http://testserver")
    if "files" in kwargs:
        kwargs["files"] = _form_parts(kwargs["files"])
    r = client.request(**kwargs)
    assert r.status_code < 500, (case.method, case.path, r.text[:500], repr(kwargs)[:500])
    case.validate_response(r, checks=CHECKS)
