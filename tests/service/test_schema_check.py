"""tests.live_server.SchemaCheck, which checks every live test server's JSON responses, catches mismatches."""

from fastapi import FastAPI
from fastapi.responses import JSONResponse
from fastapi.testclient import TestClient
from pydantic import BaseModel

from tests.live_server import SchemaCheck


class Out(BaseModel):
    n: int
    tags: list[str] | None


def checked_client() -> tuple[TestClient, SchemaCheck]:
    app = FastAPI()

    @app.get("/good", response_model=Out)
    async def good() -> JSONResponse:
        return JSONResponse({"n": 1, "tags": None})

    @app.get("/wrong-type", response_model=Out)
    async def wrong_type() -> JSONResponse:
        return JSONResponse({"n": "one", "tags": None})

    @app.get("/missing-field", response_model=Out)
    async def missing_field() -> JSONResponse:
        return JSONResponse({"n": 1})

    @app.get("/undocumented-status", response_model=Out)
    async def undocumented_status() -> JSONResponse:
        return JSONResponse({"n": 1, "tags": []}, status_code=201)

    check = SchemaCheck(app)
    return TestClient(check, raise_server_exceptions=False), check


def test_matching_responses_pass_unchanged():
    client, check = checked_client()
    r = client.get("/good")
    assert r.status_code == 200 and r.json() == {"n": 1, "tags": None}
    assert client.get("/openapi.json").status_code == 200  # not described by itself: not checked
    assert check.violations == []


def test_mismatches_become_500s_that_say_what_is_wrong():
    client, check = checked_client()
    for path, words in (("/wrong-type", "'one' is not of type 'integer'"),
                        ("/missing-field", "'tags' is a required property"),
                        ("/undocumented-status", "status 201 is not documented")):
        r = client.get(path)
        assert r.status_code == 500 and words in r.json()["detail"], r.text
    assert len(check.violations) == 3
