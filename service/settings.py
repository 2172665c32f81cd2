"""Service settings: pydantic-settings reads every field from ``REACHCAST_<FIELD>``.

``Settings(**values)`` takes the values given and reads the others from the environment (an empty variable
counts as unset, so the default applies). ``Settings.from_env(**overrides)`` is what the CLI calls: overrides
that are ``None`` (a flag not given) are dropped, and bad values become one ``SettingsError`` naming every bad
variable. Neither echoes a bad value: it could be the API key set under the wrong name.

To add a setting, add a field here with its default, its bounds and a description; the variable
``REACHCAST_<NAME>`` then exists.
"""

from __future__ import annotations

from pydantic import Field, ValidationError
from pydantic_settings import BaseSettings, SettingsConfigDict

ENV_PREFIX = "REACHCAST_"


class SettingsError(ValueError):
    """One or more ``REACHCAST_*`` variables (or overrides) have values the service cannot use."""


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, env_ignore_empty=True, frozen=True,
                                      extra="forbid", hide_input_in_errors=True, validate_default=True)

    checkpoint: str | None = Field(None, description="path of the checkpoint; unset serves the shipped one")
    api_key: str | None = Field(None, repr=False,  # never in a log line or a traceback
                                description="when set, every /v1/* call needs `Authorization: Bearer <key>`")
    max_batch_agents: int = Field(256, gt=0, description="a batch is flushed once it holds this many agents")
    max_wait_ms: float = Field(5.0, ge=0, description="... or once its first request has waited this long "
                               "(only with other requests queued: a lone one runs at once)")
    max_queue: int = Field(64, gt=0, description="requests that may wait for the model; one more gets 503")
    max_agents: int = Field(64, gt=0, description="agents (or encode/decode items) per request")
    max_samples: int = Field(64, gt=0, description="num_samples per request")
    max_draw: int = Field(256, gt=0, description="samples drawn per agent before choosing num_samples "
                          "representatives of them (`draw`)")
    max_body_bytes: int = Field(2 * 1024 * 1024, gt=0, description="larger bodies get 413 before any parsing")
    max_encode_tokens: int = Field(64, gt=0, description="tokens per /v1/encode future or /v1/decode item")
    request_timeout_s: float = Field(30.0, gt=0, description="deadline of a request, queue and compute together")
    retry_after_s: int = Field(1, gt=0, description="the Retry-After header (seconds) sent with every 503")
    client_timeout_s: float = Field(10.0, gt=0, description="a request's head and body must arrive within this "
                                    "(from its first byte); else 408 and the connection is closed; on the gRPC "
                                    "port it bounds the HTTP/2 handshake, a connection's idle time and a ping's answer")
    max_connections: int = Field(512, gt=0, description="open HTTP connections; a request on a connection "
                                 "accepted past this gets 503; the gRPC port closes one past as many at once")
    warmup: bool = Field(True, description="run one forecast at startup before /readyz turns ready")
    max_streams: int = Field(32, gt=0, description="open /v1/stream sessions (WebSocket and gRPC together); "
                             "one more is closed with 1013")

    @classmethod
    def from_env(cls, **overrides: object) -> Settings:
        """The environment's settings with the non-None ``overrides`` on top; ``SettingsError`` if one is bad."""
        given = {name: value for name, value in overrides.items() if value is not None}
        try:
            return cls(**given)
        except ValidationError as exc:
            raise SettingsError(describe(exc)) from None


def env_name(field: str) -> str:
    return f"{ENV_PREFIX}{field.upper()}"


def describe(exc: ValidationError) -> str:
    """``REACHCAST_MAX_QUEUE: Input should be greater than 0; ...``: every bad field, never its value."""
    problems = []
    for err in exc.errors(include_input=False, include_url=False):
        field = str(err["loc"][0]) if err["loc"] else "?"
        problems.append(f"{env_name(field)}: {err['msg']}")
    return "bad settings: " + "; ".join(problems)
