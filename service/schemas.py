"""Request and response models of API version 1 (docs/API.md).

Only the checks that do not depend on the loaded model live here (types, finiteness, coordinate bounds,
list shapes); the model-dependent ones (min_history, context_dim, codebook_size, limits) are in
``service.convert``. Request models forbid unknown fields so that a typo is a 422, not a silent default.
"""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, StrictBool, StrictFloat, model_validator
from pydantic_core import PydanticCustomError

from model.info import ModelInfo
from service.dataclass_models import response_model_of

COORD_LIMIT = 1e6  # meters; API.md rejects coordinates whose absolute value is above this
TIME_LIMIT = 1e10  # seconds; covers Unix times and keeps time spans finite
GUIDANCE_LIMIT = 1e3  # far above useful scales, and far below what overflows the model's float32 tensors
MAX_UNKNOWN_KEYS = 50  # unknown keys named per object; the rest are dropped before validation



def _json_number(value: Any) -> Any:
    # JSON Schema counts 3.0 as an integer, so integral floats pass on to int validation;
    # strings and booleans, which pydantic's lax mode would convert, are refused.
    if isinstance(value, bool | str | bytes):
        raise ValueError("must be a JSON number")
    return value


def json_int(**bounds: int) -> Any:
    """An integer that must be a JSON number, within ``bounds`` (``ge``, ``le``)."""
    # The bounds come before the validator: after it, pydantic checks them but leaves them out of the JSON
    # Schema ("ge" instead of "minimum"), and clients and fuzzers would not know them.
    return Annotated[int, Field(**bounds), BeforeValidator(_json_number)]


def _refused(value: Any) -> None:
    if value is not None:
        raise PydanticCustomError("unused_by_encode", UNUSED_BY_ENCODE)


# The encoding is a search over the codebook for the tokens whose decoded chain is nearest to the future
# (the same encoding the policy's training targets came from); no context enters it, so rather than
# validate context or neighbors and then drop them, the service refuses them, and the schema says so.
UNUSED_BY_ENCODE = ("is not used: encoding searches the codebook for the tokens whose decoding is nearest "
                    "to the future, and no context enters that search; leave it out")
Refused = Annotated[None, BeforeValidator(_refused)]

# Every request list stops at its first bad element (fail_fast): otherwise a body full of bad numbers makes
# one pydantic error per number, seconds of work and gigabytes of memory before the first 50 are kept.
# Numbers must be JSON numbers (not strings or booleans); ints are accepted as floats.
JsonInt = json_int()
Coord = Annotated[StrictFloat, Field(allow_inf_nan=False, ge=-COORD_LIMIT, le=COORD_LIMIT)]
Point = Annotated[list[Coord], Field(min_length=2, max_length=2, fail_fast=True, description="[x, y] in meters")]
Track = Annotated[list[Point], Field(min_length=1, fail_fast=True, description="points oldest first, dt apart")]
Feature = Annotated[StrictFloat, Field(allow_inf_nan=False, ge=-COORD_LIMIT, le=COORD_LIMIT)]
Time = Annotated[StrictFloat, Field(allow_inf_nan=False, ge=-TIME_LIMIT, le=TIME_LIMIT)]
Token = Annotated[json_int(ge=0), Field(description="in [0, codebook_size)")]
Row = Annotated[list[Feature], Field(fail_fast=True)]
Rows = Annotated[list[Row], Field(fail_fast=True)]
Times = Annotated[list[Time], Field(fail_fast=True)]


class _Request(BaseModel):
    model_config = ConfigDict(extra="forbid")

    @model_validator(mode="before")
    @classmethod
    def _few_unknown_keys(cls, data: Any) -> Any:
        # Each unknown key is an error, and reporting a body's worth of them costs seconds and much memory.
        # The first MAX_UNKNOWN_KEYS still get their 422, so a typo is named as before.
        if not isinstance(data, dict) or len(data) <= len(cls.model_fields) + MAX_UNKNOWN_KEYS:
            return data
        unknown = [k for k in data if k not in cls.model_fields][:MAX_UNKNOWN_KEYS]
        return {k: v for k, v in data.items() if k in cls.model_fields} | {k: data[k] for k in unknown}


class AgentIn(_Request):
    id: Annotated[str, Field(min_length=1, max_length=128, description="unique within the request")]
    history: Annotated[Track, Field(description=">= min_history points; only the last obs_steps are used")]
    timestamps: Annotated[Times | None, Field(
        description="one per history point, strictly increasing; the history is resampled to dt")] = None
    context: Annotated[Rows | None, Field(
        description='only with context_source "caller": one context_dim vector per history point')] = None


class ForecastRequest(_Request):
    agents: Annotated[list[AgentIn], Field(min_length=1, fail_fast=True, description="1 .. limits.max_agents")]
    num_samples: Annotated[json_int(ge=1), Field(description="1 .. limits.max_samples")] = 20
    num_tokens: Annotated[json_int(ge=1) | None, Field(description="1 .. max_tokens; null: default_tokens")] = None
    guidance_scale: Annotated[StrictFloat | None, Field(
        ge=0, le=GUIDANCE_LIMIT, allow_inf_nan=False,
        description="0 turns guidance off; null: default_guidance_scale")] = None
    draw: Annotated[json_int(ge=1) | None, Field(
        description="num_samples .. limits.max_draw: draw this many samples and return num_samples "
        "representatives of them; null: num_samples")] = None
    engine: Annotated[str | None, Field(
        max_length=64,  # an engine's name is short; a longer one is refused without echoing it whole
        description='one of GET /v1/model\'s "engines": it alone then draws the samples, and guidance_scale > 0 '
        "with an engine that cannot be guided is a 422; null: default_engine, except that a request with "
        "guidance_scale > 0 goes to a guidable engine when the default cannot be guided")] = None
    seed: Annotated[JsonInt | None, Field(
        description="same seed, same response (any integer, taken modulo 2**63); null: a random seed")] = None
    return_tokens: StrictBool = True


class EncodeItemIn(_Request):
    history: Annotated[Track, Field(description=">= min_history points: the starting state")]
    future: Annotated[Track, Field(description="k * chunk_steps points after the history, dt apart")]
    context: Annotated[Refused, Field(
        description="null only (422 otherwise): the encoding is a codebook search that no context enters")] = None
    neighbors: Annotated[Refused, Field(
        description="null only (422 otherwise): the encoding is a codebook search that no context enters")] = None


class EncodeRequest(_Request):
    items: Annotated[list[EncodeItemIn], Field(min_length=1, fail_fast=True, description="1 .. limits.max_agents")]


class DecodeItemIn(_Request):
    history: Track
    tokens: Annotated[list[Token], Field(min_length=1, fail_fast=True)]


class DecodeRequest(_Request):
    items: Annotated[list[DecodeItemIn], Field(min_length=1, fail_fast=True, description="1 .. limits.max_agents")]


# ---------------------------------------------------------------- responses


class StatusOut(BaseModel):
    status: str


class TimingOut(BaseModel):
    queue: float
    compute: float


class AgentForecastOut(BaseModel):
    id: str
    trajectories: list[list[list[float]]] = Field(
        description="num_samples x horizon x [x, y]: future points only, the first dt after the last history point")
    tokens: list[list[int]] | None = Field(None, description="num_samples x num_tokens (when return_tokens)")
    feasibility: list[float] | None = Field(description=(
        "num_samples values in [0, 1]: the share of token transitions that pass the reachability check; "
        "null when the model has no reachable sets"))
    weights: list[float] = Field(description="share of the drawn samples each stands for; sums to 1, decreasing")


class ForecastResponse(BaseModel):
    model_config = ConfigDict(protected_namespaces=())

    model_version: str
    dt: float
    seed: int = Field(description="the seed used (drawn by the service when the request had none)")
    forecasts: list[AgentForecastOut]
    timing_ms: TimingOut


class ErrorM(BaseModel):
    ade: float
    fde: float


class EncodeItemOut(BaseModel):
    tokens: list[int]
    reconstruction: list[list[float]]
    error_m: ErrorM


class EncodeResponse(BaseModel):
    items: list[EncodeItemOut]


class DecodeItemOut(BaseModel):
    trajectory: list[list[float]]


class DecodeResponse(BaseModel):
    items: list[DecodeItemOut]


class LimitsOut(BaseModel):
    """The service's limits; each field is filled from the setting of the same name (``service.settings``)."""

    max_agents: int = Field(description="agents per forecast, items per encode or decode")
    max_samples: int = Field(description="num_samples per forecast")
    max_draw: int = Field(description="draw per forecast: samples drawn to choose num_samples representatives")
    max_body_bytes: int = Field(description="larger request bodies get 413")
    max_encode_tokens: int = Field(description="tokens per encode future or decode item")
    max_streams: int = Field(description="open /v1/stream sessions (WebSocket and gRPC together)")


# GET /v1/model: the fields of ``model.info.ModelInfo`` (names, types, descriptions), then the limits.
ModelInfoOut = response_model_of(ModelInfo, "ModelInfoOut",
                                 limits=(LimitsOut, Field(description="the service's limits")))


class ProblemItem(BaseModel):
    loc: list[str | int]
    msg: str


class Problem(BaseModel):
    """RFC 9457 problem document; every error response has this shape."""

    type: str
    title: str
    status: int
    detail: str
    errors: list[ProblemItem] | None = None
