"""HTTP routes: thin adapters from requests to the store and the engine.

Everything CPU-bound (loading, validating, querying, encoding) runs off the
event loop.
"""

from __future__ import annotations

import math

import numpy as np
from fastapi import APIRouter, Request, Response
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool

from lipsdf.service.core.errors import InvalidInput, PayloadTooLarge, UnsupportedMediaType
from lipsdf.service.core.load_limits import deadline
from lipsdf.service.core.query_scheduling import request_priority

from .metrics import record_points
from .queries import QUERIES, QuerySpec
from .transport import (JSON_TYPE, NPY_TYPE, NPZ_TYPE, media_type, read_json, read_npy, read_upload,
                        render_response, wants_npz)

router = APIRouter()

BINARY_BODY = {"schema": {"type": "string", "format": "binary"}}
MAX_WARM_WAIT_S = 600.0


def certificates_body(model_id: str, model, states: dict | None) -> dict:
    """``{"model", "loaded", "ready", "certificates"}``: ready once every certificate is built (or disabled)."""
    settled = ("ready", "disabled")
    return {"model": model_id, "loaded": model is not None, "certificates": states,
            "ready": states is not None and all(state["state"] in settled for state in states.values())}


@router.get("/healthz", summary="The process is alive")
async def healthz() -> dict:
    return {"status": "ok"}


@router.get("/readyz", summary="Every stored model validates and can be loaded")
async def readyz(request: Request) -> JSONResponse:
    ready, problems = await run_in_threadpool(request.app.state.store.check_ready)
    return JSONResponse({"status": "ready" if ready else "not ready", "problems": problems},
                        status_code=200 if ready else 503)


@router.get("/v1/models", summary="List the models in the store")
async def list_models(request: Request) -> dict:
    return {"models": await run_in_threadpool(request.app.state.store.list_models)}


@router.post("/v1/models", status_code=201, summary="Upload a zipped bundle (replaces a model of the same id)",
             responses={200: {"description": "An existing model was replaced"}},
             openapi_extra={"requestBody": {"required": True, "content": {"multipart/form-data": {"schema": {
                 "type": "object", "required": ["bundle"], "properties": {
                     "bundle": {"type": "string", "format": "binary", "description": "The bundle as a zip"},
                     "model_id": {"type": "string", "description": "Id to store it under (default: its name)"}}}}}}})
async def upload_model(request: Request) -> JSONResponse:
    data, fields = await read_upload(request, request.app.state.settings.max_upload_bytes)
    summary, created = await run_in_threadpool(request.app.state.store.install_zip, data,
                                               fields.get("model_id") or None)
    return JSONResponse(summary, status_code=201 if created else 200)


@router.get("/v1/models/{model_id}", summary="The model's manifest")
async def get_manifest(model_id: str, request: Request) -> dict:
    return await run_in_threadpool(request.app.state.store.manifest, model_id)


@router.get("/v1/models/{model_id}/certificates",
            summary="Whether this replica holds the model loaded, with its zero-set cover and far-field bound built")
async def get_certificates(model_id: str, request: Request) -> dict:
    model = await run_in_threadpool(request.app.state.store.loaded_model, model_id)
    return certificates_body(model_id, model, model.certificates() if model is not None else None)


@router.post("/v1/models/{model_id}/warm",
             summary="Load the model and build its certificates, waiting up to wait_s seconds for them")
async def warm_model(model_id: str, request: Request, wait_s: float = 0.0) -> dict:
    if not (math.isfinite(wait_s) and 0.0 <= wait_s <= MAX_WARM_WAIT_S):
        raise InvalidInput(f"wait_s must be a number of seconds in [0, {MAX_WARM_WAIT_S:g}], got {wait_s!r}")
    model = await run_in_threadpool(request.app.state.store.get_model, model_id)
    return certificates_body(model_id, model, await run_in_threadpool(model.warm, wait_s))


@router.delete("/v1/models/{model_id}", status_code=204, summary="Delete a model")
async def delete_model(model_id: str, request: Request) -> Response:
    await run_in_threadpool(request.app.state.store.delete, model_id)
    return Response(status_code=204)


@router.get("/v1/models/{model_id}/bundle", summary="Download the bundle as a zip",
            response_class=Response, responses={200: {"content": {"application/zip": BINARY_BODY}}})
async def download_bundle(model_id: str, request: Request) -> Response:
    data = await run_in_threadpool(request.app.state.store.bundle_zip, model_id)
    return Response(data, media_type="application/zip",
                    headers={"Content-Disposition": f'attachment; filename="{model_id}.zip"'})


async def read_query(request: Request, spec: QuerySpec) -> tuple[dict, dict]:
    """The query's input arrays and options, from JSON or the binary transport."""
    settings = request.app.state.settings
    kind = media_type(request)
    if kind == NPY_TYPE:
        array = await read_npy(request, settings.max_request_bytes, settings.max_points, spec.columns)
        return spec.split_binary(array), spec.parse_query_options(request.query_params)
    if kind != JSON_TYPE:
        raise UnsupportedMediaType(f"Content-Type must be {JSON_TYPE} or {NPY_TYPE}, got {kind or 'none'!r}")
    if request.query_params:
        raise InvalidInput("options of a JSON request go in its body, not in the query string")
    arrays, options = spec.split_json(await read_json(request, settings.max_request_bytes))
    for name, rows in arrays.items():
        if isinstance(rows, list) and len(rows) > settings.max_points:
            raise PayloadTooLarge(f"{len(rows)} {name} exceed the limit of {settings.max_points} per request")
    return arrays, options


async def run_query(request: Request, points: int, function, *args):
    """``function(*args)`` in the thread pool, admitted against the server's load bound, under its deadline, and
    scheduled by its size: a large request waits its turn, then its chunks share the threads with small ones'
    (:mod:`lipsdf.service.core.query_scheduling`); fits on this host wait while it runs
    (:mod:`lipsdf.service.core.query_activity`)."""
    state = request.app.state
    with state.admission.admit(points), state.query_activity.active(), deadline(state.settings.request_deadline_s):
        async with state.large_requests.enter(points):
            with request_priority(points):
                return await run_in_threadpool(function, *args)


async def answer_query(request: Request, spec: QuerySpec, target, arrays: dict, options: dict, label: str) -> Response:
    """Run ``spec`` on ``target`` and encode its answer, in one trip to the thread pool (each trip waits for the
    event loop twice: under load that is what a small request spends most of its time on)."""
    first = next(iter(arrays.values()))
    points = len(first) if isinstance(first, (list, np.ndarray)) else 0  # malformed input fails in the engine
    as_npz = wants_npz(request)

    def run():
        outputs, present = spec.run(target, arrays, options)
        return render_response(outputs, as_npz, present)

    response = await run_query(request, points, run)
    record_points(label, points)
    return response


def _query_route(spec: QuerySpec):
    async def query(model_id: str, request: Request) -> Response:
        # loaded (or found missing: 404) before the body is read
        model = await run_in_threadpool(request.app.state.store.get_model, model_id)
        arrays, options = await read_query(request, spec)
        return await answer_query(request, spec, model, arrays, options, spec.path)

    query.__name__ = spec.path.replace("-", "_")
    return query


def add_query_routes(router: APIRouter, specs, path_template: str, make_route, summary_suffix: str = "") -> None:
    """One ``POST`` route per query spec at ``path_template.format(path=spec.path)``, documented for both transports."""
    for spec in specs:
        router.add_api_route(
            path_template.format(path=spec.path),
            make_route(spec),
            methods=["POST"],
            summary=spec.summary + summary_suffix,
            response_model=None,
            responses={200: {"content": {JSON_TYPE: {"schema": spec.response_model.model_json_schema()},
                                         NPZ_TYPE: BINARY_BODY}}},
            openapi_extra={"requestBody": {"required": True, "content": {
                JSON_TYPE: {"schema": spec.request_model.model_json_schema()},
                NPY_TYPE: BINARY_BODY}}},
        )


add_query_routes(router, QUERIES, "/v1/models/{{model_id}}/{path}", _query_route)
