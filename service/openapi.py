"""The OpenAPI document, with the problem-document error responses of every operation.

FastAPI documents only the 200 and its own 422 shape; the service answers errors as
``application/problem+json``, so every operation gets those responses added here, pointing at one
``Problem`` schema.
"""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi

from service.convert import Spec
from service.errors import PROBLEM_JSON
from service.schemas import Problem

_DESCRIPTIONS = {
    "400": "Bad request (for example an invalid Content-Length)",
    "401": "Missing or wrong bearer token (only when the service has an API key)",
    "408": "The request (head and body) did not arrive within client_timeout_s; the connection is closed",
    "413": "Body larger than limits.max_body_bytes",
    "415": "Content-Type is not JSON",
    "422": "Invalid input; `errors` names each offending field",
    "500": "Internal error (no details are disclosed)",
    "503": "Overloaded (a full queue or max_connections open), past the request deadline, or not ready; "
           "see Retry-After",
}


MIN_TIMED_HISTORY = 2  # points of a history with timestamps: one alone spans no time


def _errors_for(path: str, method: str) -> list[str]:
    codes = ["500"]
    if path.startswith("/v1/"):
        codes += ["401", "503"]
    if method in ("post", "put", "patch"):
        codes += ["400", "408", "413", "415", "422"]
    if path == "/readyz":
        codes.append("503")
    return codes


def _problem_response(code: str) -> dict[str, Any]:
    content = {PROBLEM_JSON: {"schema": {"$ref": "#/components/schemas/Problem"}}}
    out: dict[str, Any] = {"description": _DESCRIPTIONS[code], "content": content}
    if code == "503":
        out["headers"] = {"Retry-After": {"description": "seconds to wait before retrying",
                                          "schema": {"type": "integer"}}}
    return out


def _constrain(schemas: dict[str, Any], spec: Spec) -> None:
    """Write the loaded model's and the settings' limits into the request schemas, so that generated
    clients and fuzzers know them (pydantic cannot: they are known only once the checkpoint is loaded)."""
    props = {name: schemas[name]["properties"] for name in
             ("ForecastRequest", "AgentIn", "EncodeRequest", "EncodeItemIn", "DecodeRequest", "DecodeItemIn")}
    props["ForecastRequest"]["agents"]["maxItems"] = spec.max_agents
    props["ForecastRequest"]["num_samples"]["maximum"] = spec.max_samples
    props["ForecastRequest"]["draw"]["anyOf"][0]["maximum"] = spec.max_draw
    props["ForecastRequest"]["num_tokens"]["anyOf"][0]["maximum"] = spec.max_tokens
    props["ForecastRequest"]["engine"]["anyOf"][0]["enum"] = list(spec.engines)
    for name in ("EncodeItemIn", "DecodeItemIn"):
        props[name]["history"]["minItems"] = spec.min_history
    _constrain_history(schemas["AgentIn"], spec)
    for name in ("EncodeRequest", "DecodeRequest"):
        props[name]["items"]["maxItems"] = spec.max_agents
    tokens = props["DecodeItemIn"]["tokens"]
    tokens["maxItems"] = spec.max_encode_tokens
    tokens["items"]["maximum"] = spec.codebook_size - 1
    future = props["EncodeItemIn"]["future"]
    future["minItems"], future["maxItems"] = spec.chunk_steps, spec.chunk_steps * spec.max_encode_tokens
    _constrain_context(schemas["AgentIn"], spec)


def _constrain_history(agent: dict[str, Any], spec: Spec) -> None:
    """An agent's history: min_history points, or with timestamps two or more that span min_history on the dt
    grid (the span is a rule JSON Schema cannot state)."""
    fewest = min(MIN_TIMED_HISTORY, spec.min_history)
    agent["properties"]["history"]["minItems"] = fewest
    if spec.min_history > fewest:
        agent["if"] = {"properties": {"timestamps": {"type": "array"}}, "required": ["timestamps"]}
        agent["else"] = {"properties": {"history": {"minItems": spec.min_history}}}


def _constrain_context(agent: dict[str, Any], spec: Spec) -> None:
    """An agent's ``context`` as the loaded model takes it: required, with context_dim values per row, when
    its context_source is "caller"; null only otherwise."""
    context = agent["properties"]["context"]
    labels = {key: context[key] for key in ("title", "description") if key in context}
    if spec.context_source != "caller":
        agent["properties"]["context"] = {"type": "null", **labels}
        return
    rows = next(variant for variant in context["anyOf"] if variant.get("type") == "array")
    rows["items"]["minItems"] = rows["items"]["maxItems"] = spec.context_dim
    agent["properties"]["context"] = {**rows, **labels}
    agent["required"] = [*agent.get("required", []), "context"]


def build_openapi(app: FastAPI) -> dict[str, Any]:
    if app.openapi_schema is not None:
        return app.openapi_schema
    doc = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
    schemas = doc.setdefault("components", {}).setdefault("schemas", {})
    problem = Problem.model_json_schema(ref_template="#/components/schemas/{model}")
    schemas.update(problem.pop("$defs", {}))
    schemas["Problem"] = problem
    # FastAPI's default 422 models are replaced by the problem document.
    schemas.pop("HTTPValidationError", None)
    schemas.pop("ValidationError", None)
    for path, ops in doc.get("paths", {}).items():
        for method, op in ops.items():
            responses = op.setdefault("responses", {})
            for code in _errors_for(path, method):
                responses[code] = _problem_response(code)
    spec = app.state.service.spec
    if spec is not None:
        _constrain(schemas, spec)
        app.openapi_schema = doc  # cached only once complete: before the model loads, limits are unknown
    return doc
