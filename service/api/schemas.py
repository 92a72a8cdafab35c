"""Request and response bodies of the HTTP API (the JSON encoding of docs/wire.md)."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field

B64_PNG = "base64 (standard alphabet, padded) of an 8-bit RGB PNG"


class Pin(BaseModel):
    model_config = ConfigDict(extra="forbid", protected_namespaces=())

    model: str | None = Field(default=None, description="model name (default: the server's first model)")
    version: int | None = Field(
        default=None,
        ge=1,
        description="pin a version present in the repository (loaded on demand; default: the active one)",
    )


class EmbedRequest(Pin):
    images: list[str] = Field(min_length=1, description=f"images, each {B64_PNG}")


class RewardRequest(Pin):
    images: list[str] = Field(min_length=1, description=f"observations, each {B64_PNG}")
    goal_id: str | None = Field(default=None, description="a registered goal")
    goal_image: str | None = Field(default=None, description=f"a goal image, {B64_PNG}")


class GoalRequest(BaseModel):
    """A goal is embedded by every loaded version, so it takes no model or version."""

    model_config = ConfigDict(extra="forbid")

    image: str = Field(description=f"the goal image, {B64_PNG}")


class ActivateRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    version: int = Field(ge=1, description="version to make active (loaded first if needed)")


class Computed(BaseModel):
    model_config = ConfigDict(protected_namespaces=())

    model: str = Field(description="model name that computed this reply")
    version: int = Field(description="model version that computed this reply")


class EmbedResponse(Computed):
    embeddings: list[list[float]]


class RewardResponse(Computed):
    rewards: list[float] = Field(description="-exp(Huber_delta(f(o) - f(g))) per image")
    distances: list[float] = Field(description="Huber_delta(f(o) - f(g)) per image")


class GoalInfo(BaseModel):
    goal_id: str
    height: int
    width: int
    revision: int
    updated_at: str
    image: str | None = Field(default=None, description=f"{B64_PNG} (GET of one goal only)")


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
