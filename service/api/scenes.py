"""HTTP routes of scenes: CRUD, pose updates and the union queries (thin adapters over the core)."""

from __future__ import annotations

from fastapi import APIRouter, Request, Response
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool

from lipsdf.service.core.errors import ModelNotFound, SceneConflict
from lipsdf.service.core.scene_field import SceneField
from lipsdf.service.core.scenes import MAX_SCENE_OBJECTS

from .queries import SCENE_QUERIES, QuerySpec
from .routes import add_query_routes, answer_query, read_query
from .transport import JSON_TYPE, read_json

router = APIRouter()

POSE_SCHEMA = {"description": "Model-to-world rigid transform: a 4x4 row-major matrix or "
                              '{"translation": [x, y, z], "rotation": [w, x, y, z]} (unit quaternion).',
               "oneOf": [{"type": "array", "minItems": 4, "maxItems": 4,
                          "items": {"type": "array", "minItems": 4, "maxItems": 4, "items": {"type": "number"}}},
                         {"type": "object", "additionalProperties": False, "properties": {
                             "translation": {"type": "array", "items": {"type": "number"}, "minItems": 3,
                                             "maxItems": 3},
                             "rotation": {"type": "array", "items": {"type": "number"}, "minItems": 4,
                                          "maxItems": 4}}}]}
OBJECTS_SCHEMA = {"type": "array", "minItems": 1, "maxItems": MAX_SCENE_OBJECTS, "items": {
    "type": "object", "required": ["model"], "additionalProperties": False,
    "properties": {"model": {"type": "string"}, "pose": POSE_SCHEMA}}}


def _json_body(schema: dict) -> dict:
    return {"requestBody": {"required": True, "content": {JSON_TYPE: {"schema": schema}}}}


async def _body(request: Request) -> dict:
    return await read_json(request, request.app.state.settings.max_request_bytes)


@router.get("/v1/scenes", summary="List the scenes")
async def list_scenes(request: Request) -> dict:
    return {"scenes": await run_in_threadpool(request.app.state.scenes.list_scenes)}


@router.post("/v1/scenes", status_code=201, summary="Create a scene of stored models at poses",
             openapi_extra=_json_body({"type": "object", "required": ["objects"], "additionalProperties": False,
                                       "properties": {"id": {"type": "string"}, "objects": OBJECTS_SCHEMA}}))
async def create_scene(request: Request) -> JSONResponse:
    scenes = request.app.state.scenes
    body = await _body(request)
    scene = await run_in_threadpool(scenes.create, body)
    return JSONResponse(await run_in_threadpool(scenes.describe, scene), status_code=201)


@router.get("/v1/scenes/{scene_id}", summary="A scene: its objects, poses and whether every model is stored")
async def get_scene(scene_id: str, request: Request) -> dict:
    scenes = request.app.state.scenes
    return await run_in_threadpool(lambda: scenes.describe(scenes.get(scene_id)))


@router.put("/v1/scenes/{scene_id}", summary="Create or replace a scene", status_code=201,
            responses={200: {"description": "An existing scene was replaced"}},
            openapi_extra=_json_body({"type": "object", "required": ["objects"], "additionalProperties": False,
                                      "properties": {"id": {"type": "string"}, "objects": OBJECTS_SCHEMA}}))
async def put_scene(scene_id: str, request: Request) -> JSONResponse:
    scenes = request.app.state.scenes
    body = await _body(request)
    scene, created = await run_in_threadpool(scenes.put, scene_id, body)
    return JSONResponse(await run_in_threadpool(scenes.describe, scene), status_code=201 if created else 200)


@router.put("/v1/scenes/{scene_id}/poses", summary="Replace every object's pose (nothing is reloaded)",
            openapi_extra=_json_body({"type": "object", "required": ["poses"], "additionalProperties": False,
                                      "properties": {"poses": {"type": "array", "items": POSE_SCHEMA}}}))
async def set_poses(scene_id: str, request: Request) -> dict:
    body = await _body(request)
    scene = await run_in_threadpool(request.app.state.scenes.set_poses, scene_id, body)
    return {"id": scene.id, "version": scene.version, "updated": scene.updated}


@router.delete("/v1/scenes/{scene_id}", status_code=204, summary="Delete a scene (its models stay)")
async def delete_scene(scene_id: str, request: Request) -> Response:
    await run_in_threadpool(request.app.state.scenes.delete, scene_id)
    return Response(status_code=204)


def scene_field(request: Request, scene_id: str) -> SceneField:
    """The scene's field over its loaded models; SceneConflict (409) while one of its models is missing."""
    scene = request.app.state.scenes.get(scene_id)
    store = request.app.state.store
    models = {}
    for index, model_id in enumerate(scene.models):
        if model_id not in models:
            try:
                models[model_id] = store.get_model(model_id)
            except ModelNotFound:
                raise SceneConflict(f"scene {scene_id!r}: objects[{index}].model {model_id!r} is not in the store; "
                                    f"upload it again or replace the scene (PUT /v1/scenes/{scene_id})") from None
    return SceneField([models[model_id] for model_id in scene.models], scene.poses)


def _scene_query_route(spec: QuerySpec):
    async def query(scene_id: str, request: Request) -> Response:
        # the scene and its models loaded (or found missing: 404, 409) before the body is read
        field = await run_in_threadpool(scene_field, request, scene_id)
        arrays, options = await read_query(request, spec)
        return await answer_query(request, spec, field, arrays, options, f"scene-{spec.path}")

    query.__name__ = "scene_" + spec.path.replace("-", "_")
    return query


add_query_routes(router, SCENE_QUERIES, "/v1/scenes/{{scene_id}}/{path}", _scene_query_route,
                 ", on the union of the scene's objects")
