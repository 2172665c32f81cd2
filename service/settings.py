"""Service settings, read from ``REACHCAST_*`` environment variables.

A frozen dataclass rather than pydantic-settings: one dependency fewer, and tests build it directly.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace


@dataclass(frozen=True)
class Settings:
    checkpoint: str | None = None  # path of the checkpoint; None serves the shipped one
    api_key: str | None = None  # when set, every /v1/* call needs `Authorization: Bearer <key>`
    max_batch_agents: int = 256  # a batch is flushed once it holds this many agents
    max_wait_ms: float = 5.0  # ... or once its first request has waited this long
    max_queue: int = 64  # requests that may wait for the model; one more gets 503
    max_agents: int = 64  # agents (or encode/decode items) per request
    max_samples: int = 64  # num_samples per request
    max_body_bytes: int = 2 * 1024 * 1024  # larger bodies get 413 before any parsing
    max_encode_tokens: int = 64  # tokens per /v1/encode future or /v1/decode item
    request_timeout_s: float = 30.0  # deadline of a request, queue and compute together
    retry_after_s: int = 1  # the Retry-After header sent with a 503
    warmup: bool = True  # run one forecast at startup before /readyz turns ready

    def __post_init__(self) -> None:
        positive = ("max_batch_agents", "max_queue", "max_agents", "max_samples", "max_body_bytes",
                    "max_encode_tokens", "request_timeout_s", "retry_after_s")
        for name in positive:
            if getattr(self, name) <= 0:
                raise ValueError(f"setting {name} must be > 0, got {getattr(self, name)}")
        if self.max_wait_ms < 0:
            raise ValueError(f"setting max_wait_ms must be >= 0, got {self.max_wait_ms}")

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None, **overrides: object) -> Settings:
        """Read ``REACHCAST_<FIELD>`` for every field; explicit ``overrides`` win over the environment."""
        env = os.environ if environ is None else environ
        values: dict[str, object] = {}
        for f in fields(cls):
            raw = env.get(f"REACHCAST_{f.name.upper()}")
            if raw is None or raw == "":
                continue
            values[f.name] = _parse(f.name, f.type, raw)
        settings = cls(**values)
        given = {k: v for k, v in overrides.items() if v is not None}
        return replace(settings, **given) if given else settings


def _parse(name: str, type_name: object, raw: str) -> object:
    # The annotations are strings (``from __future__ import annotations``), so dispatch on their text.
    kind = str(type_name)
    try:
        if kind == "int":
            return int(raw)
        if kind == "float":
            return float(raw)
        if kind == "bool":
            return _parse_bool(raw)
    except ValueError as exc:
        # Never echo the raw value: it could be the API key set under the wrong name.
        raise ValueError(f"environment variable REACHCAST_{name.upper()} must be a {kind}") from exc
    return raw


def _parse_bool(raw: str) -> bool:
    low = raw.strip().lower()
    if low in ("1", "true", "yes", "on"):
        return True
    if low in ("0", "false", "no", "off"):
        return False
    raise ValueError(raw)
