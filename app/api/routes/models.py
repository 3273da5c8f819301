"""Loaded models, which one is active, and rescanning the models folder."""

from __future__ import annotations

import asyncio

from fastapi import APIRouter

from app.api.deps import AdminAccess, RegistryDep
from app.schemas import ModelInfo, ModelList
from app.services.registry import ModelSet

router = APIRouter(prefix="/models", tags=["models"])


def model_list(current: ModelSet) -> ModelList:
    return ModelList(
        active_model=current.active_id,
        models=[
            ModelInfo(
                id=model_id,
                algorithm=checkpoint.algorithm,
                n_cutters=checkpoint.n_cutters,
                active=model_id == current.active_id,
                manifest=checkpoint.manifest.model_dump(mode="json"),
            )
            for model_id, checkpoint in sorted(current.models.items())
        ],
        errors=dict(current.errors),
    )


@router.get("", response_model=ModelList, summary="Loaded models with their manifests")
def list_models(registry: RegistryDep) -> ModelList:
    return model_list(registry.current)


@router.post(
    "/reload",
    response_model=ModelList,
    summary="Rescan the models folder; broken checkpoints are reported, never served",
    dependencies=[AdminAccess],
)
async def reload_models(registry: RegistryDep) -> ModelList:
    # Loading checkpoints reads and hashes files: off the event loop.
    return model_list(await asyncio.to_thread(registry.reload))
