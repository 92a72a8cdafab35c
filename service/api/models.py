"""/v1/models: versions present, loaded and active per model; activation (and rollback)."""

from __future__ import annotations

from anyio import to_thread
from fastapi import APIRouter

from service.api.deps import ERRORS, AdminDep, ServiceDep
from service.api.schemas import ActivateRequest, ModelInfo, ModelList

router = APIRouter(prefix="/models", tags=["models"])


@router.get("", response_model=ModelList)
async def list_models(service: ServiceDep) -> ModelList:
    """Every served model with its versions and their manifests."""
    registry = service.registry
    return ModelList(
        default=registry.default_name(),
        max_batch=service.settings.max_batch,
        models=[
            ModelInfo.model_validate(registry.describe(n)) for n in registry.names() if registry.state(n)
        ],
    )


@router.get("/{name}", response_model=ModelInfo, responses=ERRORS)
async def get_model(name: str, service: ServiceDep) -> ModelInfo:
    """One model's versions: present, loaded, active, refused, with manifests."""
    return ModelInfo.model_validate(service.registry.describe(name))


@router.post(
    "/{name}/activate",
    response_model=ModelInfo,
    responses={401: {"description": "no or wrong token"}, **ERRORS},
    dependencies=[AdminDep],
)
async def activate(name: str, body: ActivateRequest, service: ServiceDep) -> ModelInfo:
    """Make a version active, loading and verifying it first if needed (admin; also rolls back)."""
    # Loading reads and hashes files and runs a warm-up pass: keep it off the event loop.
    await to_thread.run_sync(service.registry.activate, name, body.version)
    return ModelInfo.model_validate(service.registry.describe(name))
