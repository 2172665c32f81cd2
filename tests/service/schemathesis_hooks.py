"""schemathesis hooks of test_schemathesis: a schema-valid request may get a 422 only for a rule that JSON Schema
cannot state. Each such rule is listed in docs/API.md ("Rules the schema cannot state"); any other 422 for a
schema-valid request, and every other failure, still fails the run."""

from __future__ import annotations

import json
import re

import schemathesis

# The messages of the 422s those rules give (service.convert, service.resample), each with its rule.
UNSTATABLE = {
    "a future of whole chunks": re.compile(r"not a multiple of chunk_steps"),
    "draw >= num_samples": re.compile(r"must be in \[num_samples="),
    "unique agent ids": re.compile(r"duplicates the id of agents\["),
    "one timestamp per history point": re.compile(r"timestamps \(one per history point\)"),
    "increasing timestamps": re.compile(r"timestamps must be strictly increasing"),
    "timestamps spanning min_history points": re.compile(r"point\(s\) at dt=.* at least min_history="),
    "one context vector per history point": re.compile(r"vectors; expected one per history point"),
    "no guidance on an engine that cannot be guided": re.compile(r"cannot be guided"),
}


def unstatable(errors: list[dict]) -> bool:
    """True when every error of a problem document is one of the rules the schema cannot state."""
    return bool(errors) and all(any(p.search(e.get("msg", "")) for p in UNSTATABLE.values()) for e in errors)


@schemathesis.hook
def filter_failure(context, failure, case, response) -> bool:  # noqa: ANN001
    """Keep every failure but a schema-valid request's 422 for a rule of ``UNSTATABLE``."""
    if failure.code != "ST202" or response.status_code != 422:
        return True
    try:
        errors = json.loads(response.content).get("errors") or []
    except ValueError:
        return True
    return not unstatable(errors)
