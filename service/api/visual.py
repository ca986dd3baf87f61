"""HTTP routes to see a model: its zero-level-set mesh and a preview picture.

``GET /v1/models/{id}/mesh`` streams a marching cubes mesh (PLY, OBJ, STL or
GLB) in world units; ``GET /v1/models/{id}/preview.png`` returns the picture
of a cutting plane (see ``lipsdf.service.core.preview``). Both are CPU-heavy: they
run off the event loop, at most ``visual_concurrency`` at a time per app so
that large extractions cannot pile up in memory (about 5 bytes a grid node:
0.7 GB at 512^3).

Limits come from the service settings when they define them
(``max_mesh_resolution``, ``visual_concurrency``), else from the environment
(``LIPSDF_MAX_MESH_RESOLUTION``, ``LIPSDF_VISUAL_CONCURRENCY``) with the
defaults below.
"""

from __future__ import annotations

import asyncio

from fastapi import APIRouter, Query, Request, Response
from fastapi.responses import StreamingResponse
from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict
from starlette.concurrency import run_in_threadpool

from lipsdf.service.core.bundle import PREVIEW_FILE
from lipsdf.service.core.errors import InvalidInput
from lipsdf.service.core.extract import MEDIA_TYPES, MESH_FORMATS, check_format, extract_mesh, mesh_bytes, stream_chunks
from lipsdf.service.core.preview import DEFAULT_HEIGHT, DEFAULT_WIDTH, render_preview_png

router = APIRouter()

DEFAULT_MESH_RESOLUTION = 256
PNG_TYPE = "image/png"
BINARY_BODY = {"schema": {"type": "string", "format": "binary"}}


class VisualSettings(BaseSettings):
    """Limits of the visual routes (``LIPSDF_`` + upper-case name in the environment)."""

    model_config = SettingsConfigDict(env_prefix="LIPSDF_", extra="ignore")

    max_mesh_resolution: int = Field(512, ge=2, description="Largest marching cubes resolution a request may ask.")
    visual_concurrency: int = Field(1, ge=1, description="Mesh extractions and previews computed at once.")


def _setting(request: Request, name: str):
    """A limit from the app's Settings if it defines it, else from VisualSettings (read once per app)."""
    value = getattr(request.app.state.settings, name, None)
    if value is not None:
        return value
    state = request.app.state
    if getattr(state, "visual_settings", None) is None:
        state.visual_settings = VisualSettings()
    return getattr(state.visual_settings, name)


def _slots(request: Request) -> asyncio.Semaphore:
    state = request.app.state
    if getattr(state, "visual_slots", None) is None:
        state.visual_slots = asyncio.Semaphore(int(_setting(request, "visual_concurrency")))
    return state.visual_slots


def _check_resolution(request: Request, resolution: int) -> int:
    limit = int(_setting(request, "max_mesh_resolution"))
    if resolution > limit:
        raise InvalidInput(f"resolution {resolution} exceeds the maximum of {limit} (max_mesh_resolution)")
    return resolution


@router.get(
    "/v1/models/{model_id}/mesh",
    summary="Mesh of a level set of F (marching cubes, world units), streamed",
    response_class=StreamingResponse,
    responses={200: {"content": {MEDIA_TYPES[name]: BINARY_BODY for name in MESH_FORMATS},
                     "description": "The mesh file; X-Lipsdf-Vertices, X-Lipsdf-Faces and X-Lipsdf-Voxel-World "
                                    "headers describe it."}},
)
async def get_mesh(
    model_id: str,
    request: Request,
    resolution: int = Query(DEFAULT_MESH_RESOLUTION, ge=2,
                            description="Voxels along the longest side of the padded bounding box."),
    mesh_format: str = Query("ply", alias="format", description=f"One of {', '.join(MESH_FORMATS)}."),
    level: float = Query(0.0, description="Iso-value of F, world units (0: the surface)."),
    detail: bool = Query(True, description="false: the network f alone, without the detail field."),
) -> StreamingResponse:
    store = request.app.state.store
    await run_in_threadpool(store.manifest, model_id)  # 404 for an unknown id before option errors
    mesh_format = check_format(mesh_format)
    _check_resolution(request, resolution)
    model = await run_in_threadpool(store.get_model, model_id)
    async with _slots(request):
        mesh = await run_in_threadpool(extract_mesh, model, resolution, level=level, include_detail=detail)
        data = await run_in_threadpool(mesh_bytes, mesh, mesh_format)
    headers = {
        "Content-Disposition": f'attachment; filename="{model_id}.{mesh_format}"',
        "X-Lipsdf-Vertices": str(len(mesh.vertices)),
        "X-Lipsdf-Faces": str(len(mesh.faces)),
        "X-Lipsdf-Voxel-World": repr(mesh.grid.voxel_world),
    }
    return StreamingResponse(stream_chunks(data), media_type=MEDIA_TYPES[mesh_format], headers=headers)


@router.get(
    "/v1/models/{model_id}/preview.png",
    summary="Picture of F on a cutting plane, |grad F| and the shaded zero set",
    response_class=Response,
    responses={200: {"content": {PNG_TYPE: BINARY_BODY},
                     "description": "Without parameters, the bundle's stored preview.png when it has one."}},
)
async def get_preview(
    model_id: str,
    request: Request,
    axis: str | None = Query(None, description="Normal of the cutting plane: x, y or z (default z)."),
    offset: float | None = Query(None, description="World distance of the plane from the middle of the model's "
                                                   "box along the axis (default 0)."),
    width: int | None = Query(None, description=f"Pixels (default {DEFAULT_WIDTH})."),
    height: int | None = Query(None, description=f"Pixels (default {DEFAULT_HEIGHT})."),
) -> Response:
    store = request.app.state.store
    await run_in_threadpool(store.manifest, model_id)  # 404 for an unknown id
    if axis is None and offset is None and width is None and height is None:
        stored = store.root / model_id / PREVIEW_FILE
        if stored.is_file():
            data = await run_in_threadpool(stored.read_bytes)
            return Response(data, media_type=PNG_TYPE, headers={"X-Lipsdf-Preview": "stored"})
    options = {
        "axis": "z" if axis is None else axis,
        "offset": 0.0 if offset is None else offset,
        "width": DEFAULT_WIDTH if width is None else width,
        "height": DEFAULT_HEIGHT if height is None else height,
    }
    model = await run_in_threadpool(store.get_model, model_id)
    async with _slots(request):
        data = await run_in_threadpool(lambda: render_preview_png(model, model_id=model_id, **options))
    return Response(data, media_type=PNG_TYPE, headers={"X-Lipsdf-Preview": "rendered"})
