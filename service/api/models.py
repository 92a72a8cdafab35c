"""/v1/models: versions present, loaded and active per model; activation (and rollback)."""

from __future__ import annotations

from anyio import to_thread
from fastapi import APIRouter, Request

from service.api.deps import ADMIN_ERRORS, BODY_ERRORS, ERRORS, AdminDep, ServiceDep, body_kind, parse_json
from service.api.schemas import ActivateRequest, ModelInfo, ModelList
from service.errors import ServiceError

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


ACTIVATE_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "application/json": {
                "schema": ActivateRequest.model_json_schema(ref_template="#/components/schemas/{model}")
            }
        },
    }
}


@router.post(
    "/{name}/activate",
    response_model=ModelInfo,
    responses={**ADMIN_ERRORS, **BODY_ERRORS},
    dependencies=[AdminDep],
    openapi_extra=ACTIVATE_BODY,
)
async def activate(name: str, request: Request, service: ServiceDep) -> ModelInfo:
    """Make a version active, loading and verifying it first if needed (admin; also rolls back)."""
    # Parsed here rather than by FastAPI, which takes a body without Content-Type for JSON: wire.md
    # promises a 415 for it, and the token is checked (AdminDep) before the body is looked at.
    if body_kind(request) != "json":
        raise ServiceError(415, 'activate takes an application/json body {"version": <int>}')
    body = parse_json(await request.body(), ActivateRequest)
    # Loading reads and hashes files and runs a warm-up pass: keep it off the event loop.
    await to_thread.run_sync(service.registry.activate, name, body.version)
    return ModelInfo.model_validate(service.registry.describe(name))
