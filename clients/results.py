"""What the reward-service clients return and raise, shared by the HTTP and the Zenoh transport."""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float32]


class EmbedResult(NamedTuple):
    embeddings: FloatArray  # float32 [N, D]
    model: str
    version: int


class RewardResult(NamedTuple):
    rewards: FloatArray  # float32 [N]: the served reward of each distance, under `transform`
    distances: FloatArray  # float32 [N]: Huber distance to the goal in latent space
    model: str
    version: int
    transform: str  # "neg-distance" (-d) or "paper" (-exp(d)), as the reply names it


# A reply that names no transform came from a server older than the field, which served -exp(d).
UNNAMED_TRANSFORM = "paper"


class VersionInfo(NamedTuple):
    version: int
    present: bool
    loaded: bool
    active: bool
    refused: str | None
    manifest: dict[str, Any] | None


class ModelInfo(NamedTuple):
    name: str
    active: int | None
    versions: tuple[VersionInfo, ...]

    def version(self, version: int) -> VersionInfo | None:
        return next((v for v in self.versions if v.version == version), None)


class GoalInfo(NamedTuple):
    goal_id: str
    height: int
    width: int
    revision: int
    updated_at: str


def model_info(body: dict[str, Any]) -> ModelInfo:
    """A `ModelInfo` from the JSON object of GET /v1/models/{name} (also one row of GET /v1/models)."""
    versions = tuple(
        VersionInfo(
            version=int(v["version"]),
            present=bool(v.get("present", True)),
            loaded=bool(v.get("loaded", False)),
            active=bool(v.get("active", False)),
            refused=v.get("refused"),
            manifest=v.get("manifest"),
        )
        for v in body.get("versions", [])
    )
    active = body.get("active")
    return ModelInfo(
        name=str(body["name"]), active=None if active is None else int(active), versions=versions
    )


def goal_info(body: dict[str, Any]) -> GoalInfo:
    return GoalInfo(
        goal_id=str(body["goal_id"]),
        height=int(body["height"]),
        width=int(body["width"]),
        revision=int(body["revision"]),
        updated_at=str(body["updated_at"]),
    )


# ---------------------------------------------------------------- errors


class ClientError(Exception):
    """A request the service refused or could not answer; `message` is the service's own words."""

    def __init__(self, message: str, status: int | None = None, max_batch: int | None = None) -> None:
        super().__init__(message if status is None else f"{status}: {message}")
        self.message = message
        self.status = status
        self.max_batch = max_batch  # on a 413 for too many images: the most the service takes


class BadRequest(ClientError):
    """400/413/415/422: the request itself is wrong (image size, dtype, a missing field, too big)."""


class Unauthorized(ClientError):
    """401: an admin call without the right bearer token."""


class NotFound(ClientError):
    """404: unknown model, version or goal."""


class Conflict(ClientError):
    """409: a pinned version that is not loaded, or was refused."""


class Unavailable(ClientError):
    """The service cannot be reached, or answered 503, and retrying did not help."""


class ServerError(ClientError):
    """Any other failure reply (a 5xx); the service should never send one for bad input."""


def error_for_status(status: int, message: str, body: Any = None) -> ClientError:
    """The typed exception for an HTTP status and error body (Zenoh reply_errs carry the same)."""
    kinds: dict[int, type[ClientError]] = {401: Unauthorized, 403: Unauthorized, 404: NotFound, 409: Conflict}
    limit = body.get("max_batch") if isinstance(body, dict) else None
    max_batch = limit if isinstance(limit, int) and not isinstance(limit, bool) and limit >= 1 else None
    if status in kinds:
        return kinds[status](message, status)
    if status == 503:
        return Unavailable(message, status)
    if 400 <= status < 500:
        return BadRequest(message, status, max_batch)
    return ServerError(message, status)
