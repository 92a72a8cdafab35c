"""Request and response bodies of the HTTP API (the JSON encoding of docs/wire.md)."""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, WithJsonSchema

from metric.reward import RewardTransform
from service.goals import GOAL_ID_MAX, GOAL_ID_PATTERN, GOAL_ID_RULE

B64_PNG = "base64 (standard alphabet, padded) of an 8-bit RGB PNG"
# Schema only: the PNG and the goal-id rule are checked by the routes, whose 400 names the image or
# the id (docs/wire.md); pydantic would answer a 422 about a pattern.
B64Png = Annotated[str, WithJsonSchema({"type": "string", "format": "byte", "description": B64_PNG})]
GOAL_ID_SCHEMA = {
    "type": "string",
    "pattern": GOAL_ID_PATTERN,
    "maxLength": GOAL_ID_MAX,
    "description": GOAL_ID_RULE,
}
GoalIdStr = Annotated[str, WithJsonSchema(GOAL_ID_SCHEMA)]


def json_number(value: object) -> object:
    """A version is a JSON number: "2" and true are 422s (over Zenoh too), not version 2.

    2.0 is version 2: JSON has one number type, JSON Schema's "integer" is any number without a
    fraction, and a JavaScript client cannot send 2 and 2.0 apart. 2.5 is a 422 (pydantic)."""
    if isinstance(value, str | bool):
        raise ValueError(
            f"must be an integer >= 1, not a {'string' if isinstance(value, str) else 'boolean'}"
        )
    return value


Version = Annotated[int, Field(ge=1), BeforeValidator(json_number)]


class Pin(BaseModel):
    model_config = ConfigDict(extra="forbid", protected_namespaces=())

    model: str | None = Field(default=None, description="model name (default: the server's first model)")
    version: Version | None = Field(
        default=None,
        description="pin a version present in the repository (loaded on demand; default: the active one)",
    )


class EmbedRequest(Pin):
    images: list[B64Png] = Field(min_length=1, description=f"images, each {B64_PNG}")


class RewardRequest(Pin):
    images: list[B64Png] = Field(min_length=1, description=f"observations, each {B64_PNG}")
    goal_id: GoalIdStr | None = Field(default=None, description="a registered goal")
    goal_image: B64Png | None = Field(default=None, description=f"a goal image, {B64_PNG}")
    reward_transform: RewardTransform | None = Field(
        default=None,
        description="neg-distance (-d) or paper (-exp(d)); default: the model's manifest's reward_transform",
    )


class GoalRequest(BaseModel):
    """A goal is embedded by every loaded version, so it takes no model or version."""

    model_config = ConfigDict(extra="forbid")

    image: B64Png = Field(description=f"the goal image, {B64_PNG}")


class ActivateRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    version: Version = Field(description="version to make active (loaded first if needed)")


class Computed(BaseModel):
    model_config = ConfigDict(protected_namespaces=())

    model: str = Field(description="model name that computed this reply")
    version: int = Field(description="model version that computed this reply")


class EmbedResponse(Computed):
    embeddings: list[list[float]]


class RewardResponse(Computed):
    rewards: list[float] = Field(
        description="per image: -distance (neg-distance) or -exp(distance) (paper), as reward_transform says"
    )
    distances: list[float] = Field(
        description="Huber_delta(f(o) - f(g)) per image, summed or averaged over dims"
    )
    reward_transform: RewardTransform = Field(description="the transform that made rewards from distances")


class GoalInfo(BaseModel):
    goal_id: GoalIdStr
    height: int
    width: int
    revision: int
    updated_at: str
    image: B64Png | None = Field(default=None, description=f"{B64_PNG} (GET of one goal only)")


class GoalList(BaseModel):
    goals: list[GoalInfo]


class VersionInfo(BaseModel):
    version: int
    present: bool = Field(description="its folder is in the repository")
    loaded: bool
    active: bool
    refused: str | None = Field(description="why it was refused at its last load, if it was")
    precision: str | None = Field(default=None, description="fp32 or bf16 (autocast), when loaded")
    bf16_error: float | None = Field(
        default=None, description="max |bf16 - fp32| on the probe images, if checked"
    )
    bf16_speedup: float | None = Field(
        default=None, description="fp32 time / bf16 time on the probe images, if timed"
    )
    runtime: str | None = Field(default=None, description="torch or onnx (ONNX Runtime), when loaded")
    runtime_reason: str | None = Field(
        default=None, description="why that runtime: the check or timing that decided it (docs/service.md)"
    )
    onnx_error: float | None = Field(
        default=None, description="max |onnx - torch| on the probe images, if compared"
    )
    onnx_speedup: float | None = Field(
        default=None,
        description="torch time / ONNX Runtime time (the smaller of probe batch and one image), if timed",
    )
    probe_ms: dict[str, float] | None = Field(
        default=None, description="the probe batch's time per runtime (ms, best of the rounds), if timed"
    )
    onnx_source: str | None = Field(
        default=None, description="where the ONNX model came from: cache or exported"
    )
    manifest: dict[str, Any] | None = Field(
        description="its manifest.json: verified when loaded, else as read from the repository (null if refused)"
    )


class ModelInfo(BaseModel):
    name: str
    active: int | None
    versions: list[VersionInfo]


class ModelList(BaseModel):
    default: str | None
    models: list[ModelInfo]
    max_batch: int = Field(description="the most images one embed or reward request may carry")


class Health(BaseModel):
    status: str


class Readiness(BaseModel):
    ready: bool
    active: dict[str, int | None] = Field(description="active version per served model")


class ErrorBody(BaseModel):
    detail: str
    max_batch: int | None = Field(
        default=None, description="on a 413 for too many images: the most one request may carry"
    )
