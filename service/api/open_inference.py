"""The Open Inference Protocol (KServe v2 / Triton HTTP/REST) over the same store and engine as /v1.

Every model of the store is a v2 model with one input and two outputs::

    input   points     FP32 or FP64, shape [-1, 3], world coordinates
    output  distance   FP64, shape [-1]      F(x), negative inside (as /v1/models/{id}/value)
    output  gradient   FP64, shape [-1, 3]   grad F(x)             (as /v1/models/{id}/gradient)

Tensors travel as JSON (``data``: the values flattened in row-major order, or
nested) or with the binary tensor data extension: the request body is the JSON
header, ``Inference-Header-Content-Length`` bytes long, followed by the raw
little-endian tensors of the inputs whose ``parameters.binary_data_size`` is
set, in input order; outputs requested with ``parameters.binary_data`` (or all
of them, with the request parameter ``binary_data_output``) come back the same
way. Only the requested outputs are computed: ``distance`` alone costs what
/value costs. Errors are the protocol's ``{"error": "message"}`` (shaped by
:mod:`lipsdf.service.api.errors` for every /v2 path).
"""

from __future__ import annotations

import json

import numpy as np
from fastapi import APIRouter, Request, Response
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool

from lipsdf.service.core.errors import InvalidInput, ModelUnavailable, PayloadTooLarge

from .metrics import record_points
from .routes import run_query
from .transport import read_body

router = APIRouter(prefix="/v2", tags=["Open Inference Protocol (KServe v2)"])

SERVER_NAME = "lipsdf"
SERVER_VERSION = "0.1.0"
EXTENSIONS = ["binary_tensor_data"]
HEADER_LENGTH = "Inference-Header-Content-Length"
INPUT = "points"
DATATYPES = {"FP32": np.dtype("<f4"), "FP64": np.dtype("<f8")}
OUTPUT_SHAPES = {"distance": [-1], "gradient": [-1, 3]}
OUTPUT_DATATYPE = "FP64"


def model_metadata(model_id: str) -> dict:
    """The protocol's model metadata of a lipsdf model (the same for every model)."""
    return {
        "name": model_id,
        "versions": ["1"],
        "platform": "lipsdf",
        "inputs": [{"name": INPUT, "datatype": "FP32", "shape": [-1, 3],
                    "parameters": {"datatypes": list(DATATYPES), "units": "world"}}],
        "outputs": [{"name": name, "datatype": OUTPUT_DATATYPE, "shape": shape}
                    for name, shape in OUTPUT_SHAPES.items()],
    }


def _split_body(body: bytes | bytearray, header_length: str | None) -> tuple[dict, memoryview]:
    """The JSON header and the binary section of an inference request."""
    if header_length is None:
        size = len(body)
    else:
        try:
            size = int(header_length)
        except ValueError:
            raise InvalidInput(f"{HEADER_LENGTH} must be an integer") from None
        if not 0 <= size <= len(body):
            raise InvalidInput(f"{HEADER_LENGTH} {size} does not fit the {len(body)}-byte body")
    try:
        header = json.loads(body[:size])
    except (ValueError, UnicodeDecodeError) as exc:
        raise InvalidInput(f"inference header is not valid JSON ({exc})") from None
    if not isinstance(header, dict):
        raise InvalidInput("inference header must be a JSON object")
    return header, memoryview(body)[size:]


def parse_points(header: dict, binary: memoryview, max_points: int) -> np.ndarray:
    """The ``points`` input as an (n, 3) float64 array, from JSON data or the binary section."""
    inputs = header.get("inputs")
    if not isinstance(inputs, list) or len(inputs) != 1 or not isinstance(inputs[0], dict):
        raise InvalidInput(f"inputs must hold exactly one tensor, {INPUT!r}")
    tensor = inputs[0]
    if tensor.get("name") != INPUT:
        raise InvalidInput(f"unknown input {tensor.get('name')!r}; this model takes {INPUT!r}")
    datatype = tensor.get("datatype")
    if datatype not in DATATYPES:
        raise InvalidInput(f"input {INPUT!r} must be one of {', '.join(DATATYPES)}, got {datatype!r}")
    shape = tensor.get("shape")
    if (not isinstance(shape, list) or len(shape) != 2 or shape[1] != 3
            or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape)):
        raise InvalidInput(f"input {INPUT!r} must have shape [n, 3], got {shape!r}")
    rows = shape[0]
    if rows > max_points:
        raise PayloadTooLarge(f"{rows} points exceed the limit of {max_points} per request")
    dtype = DATATYPES[datatype]
    parameters = tensor.get("parameters") or {}
    if "binary_data_size" in parameters:
        size = parameters["binary_data_size"]
        if size != rows * 3 * dtype.itemsize or size != len(binary):
            raise InvalidInput(f"binary_data_size {size!r} does not match shape {shape} of {datatype} "
                               f"and the {len(binary)} bytes after the header")
        points = np.frombuffer(binary, dtype=dtype).reshape(rows, 3)
    else:
        if len(binary):
            raise InvalidInput("binary data follows the header but no input declares binary_data_size")
        try:
            points = np.asarray(tensor.get("data"), dtype=np.float64).reshape(rows, 3)
        except (TypeError, ValueError):
            raise InvalidInput(f"input {INPUT!r}: data must hold {rows * 3} numbers for shape {shape}") from None
    return np.asarray(points, dtype=np.float64)


def requested_outputs(header: dict) -> dict[str, bool]:
    """Output name -> sent as binary data, in the order asked (all outputs when none is named)."""
    parameters = header.get("parameters") or {}
    binary_default = bool(parameters.get("binary_data_output", False))
    outputs = header.get("outputs")
    if outputs is None:
        return {name: binary_default for name in OUTPUT_SHAPES}
    if not isinstance(outputs, list) or not outputs:
        raise InvalidInput("outputs must be a non-empty list when given")
    wanted = {}
    for output in outputs:
        name = output.get("name") if isinstance(output, dict) else None
        if name not in OUTPUT_SHAPES:
            raise InvalidInput(f"unknown output {name!r}; this model has {', '.join(OUTPUT_SHAPES)}")
        wanted[name] = bool((output.get("parameters") or {}).get("binary_data", binary_default))
    return wanted


def infer(model, points: np.ndarray, wanted: dict[str, bool]) -> dict[str, np.ndarray]:
    """The requested outputs: the value-only path for distance alone, value and gradient otherwise."""
    if "gradient" in wanted:
        distance, gradient = model.gradient(points)
        return {name: array for name, array in (("distance", distance), ("gradient", gradient)) if name in wanted}
    return {"distance": model.value(points)}


def encode_response(model_id: str, request_id, outputs: dict[str, np.ndarray], wanted: dict[str, bool]
                    ) -> Response:
    """The protocol's response: JSON, or the JSON header followed by the binary outputs."""
    entries, binary = [], []
    for name, as_binary in wanted.items():
        array = np.ascontiguousarray(outputs[name], dtype=DATATYPES[OUTPUT_DATATYPE])
        entry = {"name": name, "datatype": OUTPUT_DATATYPE, "shape": list(array.shape)}
        if as_binary:
            data = array.tobytes()
            entry["parameters"] = {"binary_data_size": len(data)}
            binary.append(data)
        else:
            entry["data"] = array.reshape(-1).tolist()
        entries.append(entry)
    body = {"model_name": model_id, "model_version": "1", "outputs": entries}
    if request_id is not None:
        body["id"] = request_id
    if not binary:
        return JSONResponse(body)
    header = json.dumps(body).encode()
    return Response(header + b"".join(binary), media_type="application/octet-stream",
                    headers={HEADER_LENGTH: str(len(header))})


@router.get("/health/live", summary="The server is live (200)")
async def live() -> Response:
    return Response(status_code=200)


@router.get("/health/ready", summary="Every stored model can be loaded (200), or not (400)")
async def ready(request: Request) -> Response:
    ok, _ = await run_in_threadpool(request.app.state.store.check_ready)
    return Response(status_code=200 if ok else 400)


@router.get("", summary="Server metadata")
async def server_metadata() -> dict:
    return {"name": SERVER_NAME, "version": SERVER_VERSION, "extensions": EXTENSIONS}


@router.get("/models/{model_id}", summary="Model metadata")
async def get_model_metadata(model_id: str, request: Request) -> dict:
    await run_in_threadpool(request.app.state.store.manifest, model_id)
    return model_metadata(model_id)


@router.get("/models/{model_id}/ready", summary="The model can be loaded (200), or not (400); unknown: 404")
async def model_ready(model_id: str, request: Request) -> Response:
    try:
        await run_in_threadpool(request.app.state.store.get_model, model_id)
    except ModelUnavailable:
        return Response(status_code=400)
    return Response(status_code=200)


@router.post("/models/{model_id}/infer", summary="Inference: distance and gradient of the field at points")
async def model_infer(model_id: str, request: Request) -> Response:
    store, settings = request.app.state.store, request.app.state.settings
    model = await run_in_threadpool(store.get_model, model_id)  # loaded (or 404) before the body is read
    body = await read_body(request, settings.max_request_bytes)
    header, binary = _split_body(body, request.headers.get(HEADER_LENGTH))
    points = parse_points(header, binary, settings.max_points)
    wanted = requested_outputs(header)
    outputs = await run_query(request, len(points), infer, model, points, wanted)
    record_points("v2-infer", len(points))
    return await run_in_threadpool(encode_response, model_id, header.get("id"), outputs, wanted)
