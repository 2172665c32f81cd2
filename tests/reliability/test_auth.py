"""Auth: 401 for every missing or wrong key, compared with hmac.compare_digest, and the key never shows in
a response or in the server's own output (stdout and stderr of a `reachcast serve` subprocess at debug level).

tests/service/test_e2e_ops.py::test_auth_on and tests/service/test_http_basics.py::test_auth_when_a_key_is_set
cover the basic 401/200 split; this file adds the variants, the leak checks and the constant-time check.
"""

from __future__ import annotations

import ast
import hmac
import inspect
import secrets
import textwrap

import httpx
import pytest

import service.deps
from service.settings import Settings
from tests.live_server import LiveServer
from tests.reliability.procs import ServeProcess

KEY = "rk-" + secrets.token_hex(16)  # random per run, so a hit in the logs cannot be a coincidence
BODY = {"agents": [{"id": "a", "history": [[0.4 * t, 0.0] for t in range(8)]}], "num_samples": 2, "seed": 0}

WRONG = {
    "missing": {},
    "empty bearer": {"Authorization": "Bearer"},
    "wrong key": {"Authorization": "Bearer wrong"},
    "same length, last char off": {"Authorization": "Bearer " + KEY[:-1] + ("0" if KEY[-1] != "0" else "1")},
    "prefix of the key": {"Authorization": "Bearer " + KEY[:-4]},
    "key plus a suffix": {"Authorization": "Bearer " + KEY + "x"},
    "other case": {"Authorization": "Bearer " + KEY.upper()},
    "Basic scheme": {"Authorization": "Basic " + KEY},
    "no scheme": {"Authorization": KEY},
    "key in another header": {"X-Api-Key": KEY},
    "non-ASCII key": {"Authorization": "Bearer \xe9\xff".encode("latin-1")},
}


@pytest.fixture(scope="module")
def server(tiny_checkpoint, tmp_path_factory):
    env = {"REACHCAST_API_KEY": KEY}
    with ServeProcess(tiny_checkpoint, tmp_path_factory.mktemp("auth"), env=env, log_level="debug") as proc:
        proc.wait_ready()
        yield proc


@pytest.mark.parametrize("case", list(WRONG))
@pytest.mark.parametrize("method,path", [("GET", "/v1/model"), ("POST", "/v1/forecast"), ("POST", "/v1/decode")])
def test_missing_or_wrong_key_is_401(server, case, method, path):
    r = httpx.request(method, server.url + path, json=BODY, headers=WRONG[case], timeout=30)
    assert r.status_code == 401, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    assert r.headers["www-authenticate"] == "Bearer"
    assert r.json()["status"] == 401
    assert KEY not in r.text and KEY[:-4] not in r.text  # not even the part the caller got right


def test_right_key_works_and_no_answer_carries_it(server):
    good = {"Authorization": "Bearer " + KEY}
    with httpx.Client(base_url=server.url, headers=good, timeout=60) as c:
        assert c.post("/v1/forecast", json=BODY).status_code == 200
        # bad requests with the right key: their error documents must not echo the header either
        answers = [c.post("/v1/forecast", json={"agents": []}), c.get("/v1/nope"), c.put("/v1/model"),
                   c.post("/v1/forecast", content=b"{", headers={"content-type": "application/json"}),
                   c.get("/metrics"), c.get("/openapi.json"), c.get("/v1/model")]
        assert [r.status_code for r in answers] == [422, 404, 405, 422, 200, 200, 200]
        assert all(KEY not in r.text for r in answers)
        assert all(KEY not in str(r.headers) for r in answers)
    # the open endpoints stay open
    assert httpx.get(server.url + "/readyz").status_code == 200


def test_key_never_reaches_the_server_log(server):
    # Runs after the requests above (module order); the key went over the wire in many of them.
    assert server.terminate() == 0
    logs = server.logs()
    assert "Uvicorn running" in logs  # the capture works: the server did write its log here
    assert KEY not in logs and KEY[:-4] not in logs


def test_bearer_check_uses_hmac_compare_digest_on_bytes():
    source = textwrap.dedent(inspect.getsource(service.deps.bearer_auth))
    calls = [n for n in ast.walk(ast.parse(source)) if isinstance(n, ast.Call)]
    assert any(ast.unparse(c.func) == "hmac.compare_digest" for c in calls), source
    # No ordinary comparison may touch the key: `==` and `!=` return at the first differing byte.
    compares = [ast.unparse(n) for n in ast.walk(ast.parse(source)) if isinstance(n, ast.Compare)]
    assert not [c for c in compares if "expected" in c or "given" in c or "api_key" in c], compares


def test_every_authenticated_call_goes_through_compare_digest(tiny_checkpoint, monkeypatch):
    seen: list[tuple[bytes, bytes]] = []
    real = hmac.compare_digest

    def spy(a, b):  # records, then defers to the real function: the behaviour under test is unchanged
        seen.append((a, b))
        return real(a, b)

    monkeypatch.setattr(service.deps.hmac, "compare_digest", spy)
    with LiveServer(Settings(checkpoint=str(tiny_checkpoint), api_key=KEY, warmup=False)) as live:
        wrong = httpx.get(live.url + "/v1/model", headers={"Authorization": "Bearer " + "x" * len(KEY)})
        right = httpx.get(live.url + "/v1/model", headers={"Authorization": "Bearer " + KEY})
    assert (wrong.status_code, right.status_code) == (401, 200)
    assert seen == [(b"x" * len(KEY), KEY.encode()), (KEY.encode(), KEY.encode())]
