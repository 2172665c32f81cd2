"""HTTP behaviour that holds before any model is loaded: problem documents, limits, auth, metrics.

The app is used without its lifespan, so no checkpoint is loaded and model routes answer 503;
everything with a model is in test_e2e_server.py.
"""

import inspect
import json

import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.settings import Settings

PROBLEM = "application/problem+json"


@pytest.fixture
def client():
    return TestClient(create_app(Settings(max_body_bytes=1000, retry_after_s=6)), raise_server_exceptions=False)


def assert_problem(response, status):
    assert response.status_code == status, response.text
    assert response.headers["content-type"].startswith(PROBLEM)
    body = response.json()
    assert body["status"] == status
    assert all(isinstance(body[k], str) for k in ("type", "title", "detail"))
    return body


def test_livez_and_readyz_before_load(client):
    assert client.get("/livez").json() == {"status": "ok"}
    r = client.get("/readyz")
    assert_problem(r, 503)
    assert r.headers["retry-after"] == "6"  # REACHCAST_RETRY_AFTER_S


def test_404_and_405_are_problem_documents(client):
    assert_problem(client.get("/nope"), 404)
    assert_problem(client.delete("/livez"), 405)


def test_body_limit_by_content_length(client):
    r = client.post("/v1/forecast", content=b"x" * 2000, headers={"content-type": "application/json"})
    assert_problem(r, 413)


def test_body_limit_counts_a_chunked_body(client):
    def chunks():
        for _ in range(20):
            yield b"[" * 100

    r = client.post("/v1/forecast", content=chunks(), headers={"content-type": "application/json"})
    assert "content-length" not in r.request.headers
    assert_problem(r, 413)


def test_bad_content_length_is_400(client):
    assert_problem(client.post("/v1/forecast", content=b"{}", headers={"content-length": "abc"}), 400)


def test_model_routes_are_503_until_loaded(client):
    r = client.get("/v1/model")
    assert_problem(r, 503)
    assert r.headers["retry-after"] == "6"


def test_auth_when_a_key_is_set():
    app = create_app(Settings(api_key="s3cret"))
    c = TestClient(app, raise_server_exceptions=False)
    r = c.get("/v1/model")
    assert_problem(r, 401)
    assert r.headers["www-authenticate"] == "Bearer"
    assert_problem(c.get("/v1/model", headers={"Authorization": "Bearer wrong"}), 401)
    assert_problem(c.get("/v1/model", headers={"Authorization": "Basic s3cret"}), 401)
    assert_problem(c.get("/v1/model", headers={"Authorization": "Bearer s3cret"}), 503)  # past auth
    assert c.get("/livez").status_code == 200
    assert "s3cret" not in json.dumps(app.openapi())


def test_metrics_count_requests(client):
    client.get("/livez")
    client.get("/nope")
    client.get("/docs")
    client.get("/openapi.json")
    text = client.get("/metrics").text
    assert 'reachcast_http_requests_total{method="GET",route="/livez",status="200"}' in text
    assert 'route="unmatched",status="404"' in text
    # The routes Starlette serves itself are labelled by their path too, not as "unmatched".
    assert 'reachcast_http_requests_total{method="GET",route="/docs",status="200"}' in text
    assert 'reachcast_http_requests_total{method="GET",route="/openapi.json",status="200"}' in text
    assert "reachcast_queue_depth_bucket" in text and "reachcast_batch_agents_bucket" in text


def test_openapi_describes_problem_responses(client):
    doc = client.get("/openapi.json").json()
    assert "Problem" in doc["components"]["schemas"]
    op = doc["paths"]["/v1/forecast"]["post"]
    for code in ("401", "413", "415", "422", "500", "503"):
        assert PROBLEM in op["responses"][code]["content"], code
    assert "HTTPValidationError" not in doc["components"]["schemas"]
    assert "503" in doc["paths"]["/readyz"]["get"]["responses"]


def test_a_422_counts_every_error_it_found_even_past_the_cut():
    from service.errors import MAX_ERRORS, field_error, invalid

    many = invalid([field_error(["body", "agents", i], "bad") for i in range(MAX_ERRORS + 10)])
    assert len(many.errors) == MAX_ERRORS
    assert many.detail == f"body.agents.0: bad (and {MAX_ERRORS + 9} more; errors lists {MAX_ERRORS})"
    few = invalid([field_error(["body", "a"], "bad"), field_error(["body", "b"], "worse")])
    assert few.detail == "body.a: bad (and 1 more)" and invalid([field_error(["body"], "x")]).detail == "body: x"



def _is_async(call) -> bool:
    # A function, or an instance (HTTPBearer) whose __call__ is one.
    return inspect.iscoroutinefunction(call) or inspect.iscoroutinefunction(type(call).__call__)


def _dependency_calls(dependant):
    for dep in dependant.dependencies:
        yield dep.call
        yield from _dependency_calls(dep)


def test_no_request_runs_on_the_thread_pool():
    # FastAPI runs a plain-def endpoint or dependency on its thread pool: two thread hops per call, each a
    # wait for the scheduler on a busy machine.
    from fastapi.dependencies.utils import get_dependant
    from fastapi.routing import APIRoute

    from service.deps import bearer_auth
    from service.routes import health, v1

    routes = [r for router in (health, v1) for r in router.routes if isinstance(r, APIRoute)]
    assert "/v1/forecast" in {r.path for r in routes}
    check = bearer_auth("k")  # the dependency every /v1 route gets when the service has a key
    for name, call, dependant in [(r.path, r.endpoint, r.dependant) for r in routes] + [
            ("auth", check, get_dependant(path="/", call=check))]:
        for fn in (call, *_dependency_calls(dependant)):
            assert _is_async(fn), f"{name}: {getattr(fn, '__name__', fn)} is not async"
