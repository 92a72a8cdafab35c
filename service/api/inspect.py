"""What a model looks at: POST /v1/points (an image's feature points and their weights) and
GET /v1/frames (held-out frames of the `--inspect-data` dataset). The console's Inspect page is built
on these, but they are API routes like any other: validated, in the OpenAPI, usable with curl."""

from __future__ import annotations

import asyncio

import numpy as np
from anyio import to_thread
from fastapi import APIRouter, Path, Query, Request
from pydantic import BaseModel, Field

from metric.wire import encode_png
from service.api.deps import (
    BODY_ERRORS,
    ERRORS,
    QueryVersion,
    ServiceDep,
    body_kind,
    decode_pngs,
    parse_json,
    resolve,
)
from service.api.schemas import B64_PNG, B64Png, Computed, EmbedRequest
from service.errors import ServiceError
from service.frames import FrameSource, HeldOut, split_of
from service.registry import ServedVersion
from service.settings import Settings

router = APIRouter(tags=["inspect"])
# The frame routes exist, and are in the OpenAPI, only on a server started with --inspect-data
# (`frames_router`); elsewhere both paths answer a 404 that says why, outside the schema.
frames = APIRouter(tags=["inspect"])
NO_DATA = "no dataset to inspect: the service was started without --inspect-data"

POINT_AXES = "x, y in [-1, 1] over the image: (-1, -1) is the top-left corner, (1, 1) the bottom-right"


class PointsResponse(Computed):
    feature_points: bool = Field(description="the latent is feature points (conv_softargmax, no head)")
    points: list[list[list[float] | None]] | None = Field(
        description=f"per image, per point: [x, y], {POINT_AXES}; null for a point of weight 0 (it "
        "does not move the distance, and its position cannot be read back); null without feature points"
    )
    weights: list[float] | None = Field(
        description="per point: the fixed weight its coordinates are scaled by in the latent (null: "
        "every point weighs 1, or there are no points)"
    )
    shown: str = Field(description="what the latent is, in words")


def describe(served: ServedVersion) -> str:
    config = served.manifest.encoder_config()
    if config.kind == "pixel":
        return (
            f"a pixel encoder: its latent is the {config.image_size}x{config.image_size}x3 pixels in [0, 1], "
            "so the distance compares the images pixel by pixel and there are no feature points"
        )
    if config.head_dim:
        return (
            f"feature points mixed by a linear head into {config.head_dim} numbers: no latent coordinate "
            "is a position in the image, so no points are drawn"
        )
    weighted = "weighted " if config.point_weights else ""
    return f"{config.channels[-1]} {weighted}feature points (spatial soft-argmax of the last conv layer)"


def point_weights(served: ServedVersion) -> np.ndarray | None:
    buffer = getattr(served.encoder, "point_weights", None)
    return None if buffer is None else buffer.detach().float().cpu().numpy()


@router.post(
    "/points",
    response_model=PointsResponse,
    responses=BODY_ERRORS,
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {
                "application/json": {
                    "schema": EmbedRequest.model_json_schema(ref_template="#/components/schemas/{model}")
                }
            },
        }
    },
)
async def points(request: Request, service: ServiceDep) -> PointsResponse:
    """Feature points of images (the body of /v1/embed, JSON only): where the encoder looks."""
    if body_kind(request) != "json":
        raise ServiceError(415, 'points takes an application/json body {"images": [<base64 PNG>, ...]}')
    body = parse_json(await request.body(), EmbedRequest)
    images = await decode_pngs(body.images, "images", service.settings.max_batch)
    served = await resolve(service, body.model, body.version)
    name, version, shown = served.name, served.version, describe(served)
    if not served.manifest.encoder_config().feature_points:
        service.inference.check_images(images, served)  # the same 400s, and no pass to run
        return PointsResponse(
            model=name, version=version, shown=shown, feature_points=False, points=None, weights=None
        )
    # Through the batcher like any embedding: bounded queue, the model thread, the version's precision.
    job = service.inference.start_embed(images, served)
    latent = job.finish(await asyncio.wrap_future(job.future))
    weights = point_weights(served)
    xy = latent.reshape(len(latent), -1, 2).astype(np.float64)
    if weights is not None:
        # The latent holds w * (x, y); a point of weight 0 is all zeros, wherever it was.
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = xy / weights[None, :, None]
    listed = [[None if not np.isfinite(p).all() else [float(p[0]), float(p[1])] for p in row] for row in xy]
    return PointsResponse(
        model=name,
        version=version,
        shown=shown,
        feature_points=True,
        points=listed,
        weights=None if weights is None else [float(w) for w in weights],
    )


class FrameSplit(BaseModel):
    val_fraction: float
    split_seed: int
    from_manifest: bool = Field(
        description="the version's training_config names the split (else the trainer's defaults, 0.1 and 0)"
    )


class FrameList(Computed):
    dataset: str = Field(description="the --inspect-data folder's name")
    fingerprint: str = Field(description="sha256 of its dataset.json")
    trained_on: bool | None = Field(
        description="the version's manifest names this dataset as its training data (null: it names none)"
    )
    image_size: int
    split: FrameSplit
    held_out_episodes: int = Field(description="episodes the split holds out")
    episodes: list[int] = Field(description="the held-out episodes served, in frame order")
    frames_per_episode: int
    count: int = Field(description="frames served: GET /v1/frames/{index} for index in [0, count)")


class Frame(BaseModel):
    index: int
    episode: int
    step: int
    image: B64Png = Field(description=B64_PNG)


async def held_out(
    request: Request, service: ServiceDep, model: str | None, version: int | None
) -> tuple[FrameSource, HeldOut, ServedVersion]:
    path = service.settings.inspect_data
    if path is None:
        raise ServiceError(404, NO_DATA)
    source = getattr(request.app.state, "frame_source", None)
    if source is None:
        source = request.app.state.frame_source = FrameSource(path)
    served = await resolve(service, model, version)
    return source, await to_thread.run_sync(source.held_out, split_of(served.manifest)), served


ModelQuery = Query(default=None, description="whose held-out split (default: the server's first model)")


@frames.get("/frames", response_model=FrameList, responses=ERRORS)
async def list_frames(
    request: Request, service: ServiceDep, model: str | None = ModelQuery, version: QueryVersion = None
) -> FrameList:
    """The held-out frames of --inspect-data under a version's validation split (at most 2048)."""
    source, held, served = await held_out(request, service, model, version)
    named = served.manifest.dataset_fingerprint
    split = held.split
    return FrameList(
        model=served.name,
        version=served.version,
        dataset=source.path.name,
        fingerprint=source.fingerprint,
        trained_on=None if named is None else named == source.fingerprint,
        image_size=int(held.images.shape[1]),
        split=FrameSplit(
            val_fraction=split.val_fraction, split_seed=split.split_seed, from_manifest=split.from_manifest
        ),
        held_out_episodes=held.held_out_episodes,
        episodes=held.episodes,
        frames_per_episode=held.frames_per_episode,
        count=len(held.images),
    )


@frames.get("/frames/{index}", response_model=Frame, responses=ERRORS)
async def get_frame(
    request: Request,
    service: ServiceDep,
    index: int = Path(ge=0, description="frame index, from 0 to count - 1 of GET /v1/frames"),
    model: str | None = ModelQuery,
    version: QueryVersion = None,
) -> Frame:
    """One held-out frame as a base64 PNG."""
    _, held, _ = await held_out(request, service, model, version)
    if index >= len(held.images):
        raise ServiceError(404, f"frame index {index} is out of range: {len(held.images)} frames are served")
    per = held.frames_per_episode
    return Frame(
        index=index,
        episode=held.episodes[index // per],
        step=index % per,
        image=encode_png(held.images[index]),
    )


no_frames = APIRouter(include_in_schema=False)


@no_frames.get("/frames")
@no_frames.get("/frames/{index}")
async def frames_off() -> None:
    raise ServiceError(404, NO_DATA)


def frames_router(settings: Settings) -> APIRouter:
    """GET /v1/frames and /v1/frames/{index}: served where --inspect-data names a folder."""
    return frames if settings.inspect_data is not None else no_frames
