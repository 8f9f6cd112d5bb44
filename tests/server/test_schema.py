"""The OpenAPI document is the truth: schemathesis sends generated requests, valid and
invalid, to a live `legibility serve`, and no answer may be a server error or
contradict the document (status code, content type, body, headers). Bounded and
derandomised: the same requests on every run, a fixed number per operation."""

from __future__ import annotations

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from tests.factories import ADMIN, learning_config
from tests.servers import Server, free_port

#: Examples per operation, per generation mode and per credential: ~15 operations x 2 x 3.
EXAMPLES = 12
CHECKS = [
    not_a_server_error,
    status_code_conformance,
    content_type_conformance,
    response_schema_conformance,
    response_headers_conformance,
]


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    url = f"sqlite:///{tmp_path_factory.mktemp('schema') / 'study.sqlite'}"
    server = Server(url, free_port())
    server.start()
    # A study with one participant, so generated requests can also reach real data.
    config = learning_config(slug="s", practice=[{"path": [[8, 4], [8, 3]], "goal": 1}],
                             questionnaire=[{"id": "q", "text": "Why?", "required": False}])  # fmt: skip
    assert httpx.post(f"{server.base}/api/v1/admin/studies", json=config, headers=ADMIN).status_code == 201
    joined = httpx.post(f"{server.base}/api/v1/studies/s/participants", json={"consent": True, "PROLIFIC_PID": "p"})
    server.participant = {"Authorization": f"Bearer {joined.json()['token']}"}
    yield server
    server.stop()


#: Operations that would end the fixture's participation or pause its study for the rest.
SKIP = {"admin": ("/withdraw", "/pause"), "participant": ("/withdraw",), "none": ()}


def fuzz(operation, mode: GenerationMode, *, base: str, headers: dict, credential: str) -> list[str]:
    """Send EXAMPLES generated requests to one operation; the failures, described."""
    failures: list[str] = []
    if operation.path.endswith(SKIP[credential]):
        return failures

    @settings(max_examples=EXAMPLES, derandomize=True, deadline=None, database=None,
              phases=[Phase.explicit, Phase.generate], suppress_health_check=list(HealthCheck))  # fmt: skip
    @given(case=operation.as_strategy(generation_mode=mode))
    def check(case) -> None:
        try:
            case.call_and_validate(base_url=base, headers=headers, checks=CHECKS)
        except (Exception, BaseExceptionGroup) as exc:  # collect all, report all
            failures.append(f"{operation.method.upper()} {operation.path} [{mode.value}]: {exc}"[:1500])

    try:
        check()
    except Unsatisfiable:  # no invalid request exists (an operation without inputs)
        assert mode is GenerationMode.NEGATIVE
    return failures


@pytest.mark.parametrize("credential", ["none", "admin", "participant"])
def test_no_server_errors_and_no_answer_contradicts_the_schema(live, credential):
    schema = schemathesis.openapi.from_url(f"{live.base}/openapi.json")
    headers = {"none": {}, "admin": ADMIN, "participant": live.participant}[credential]
    failures: list[str] = []
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) >= 14
    for operation in operations:
        for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE):
            failures += fuzz(operation, mode, base=live.base, headers=headers, credential=credential)
    assert not failures, "\n\n".join(failures[:10])


def _documented(tmp_path) -> dict:
    from server.app import create_app
    from server.settings import Settings

    settings = Settings(database_url=f"sqlite:///{tmp_path / 'never-opened.sqlite'}", background_worker=False)
    return create_app(settings).openapi()


def test_every_route_documents_its_answer_and_its_refusals(tmp_path):
    """Each operation names its success body (a response model or a declared file type) and
    every refusal its handler can give, each with the one error body; the generated check above
    only finds what the document claims."""
    document = _documented(tmp_path)
    error_body = {"$ref": "#/components/schemas/ErrorBody"}
    problems = []
    for path, operations in document["paths"].items():
        for method, operation in operations.items():
            name, responses = f"{method.upper()} {path}", operation["responses"]
            success = [code for code in responses if code.startswith("2")]
            contents = [responses[code].get("content", {}) for code in success]
            if method == "head":  # GET's status and headers, never a body (health and ready, for probes)
                if not success or any(contents):
                    problems.append(f"{name}: a HEAD answer documented with a body, or none for {success}")
            elif not success or not all(c and all(m.get("schema") for m in c.values()) for c in contents):
                problems.append(f"{name}: no documented body for {success}")
            expected = {"413", "422", "503"}
            expected |= {"401"} if "/admin/" in path or path.startswith("/api/v1/participant/") else set()
            expected |= {"404"} if "{" in path else set()
            missing = expected - set(responses)
            if missing:
                problems.append(f"{name}: refusals {sorted(missing)} undocumented")
            for code, answer in responses.items():
                schema = answer.get("content", {}).get("application/json", {}).get("schema")
                if code[0] in "45" and schema != error_body:
                    problems.append(f"{name}: {code} is not documented as an ErrorBody")
    assert not problems, "\n".join(problems)
    assert len(document["paths"]) >= 12
