"""Request bodies in, responses out: JSON and the binary .npy/.npz transport.

Sizes are enforced while the body streams in: a declared ``Content-Length``
over the limit, or an .npy header announcing more rows than allowed, is
refused before the rest of the body is read. Binary arrays are never turned
into Python lists.
"""

from __future__ import annotations

import io
import struct
from collections.abc import AsyncIterator

import numpy as np
import orjson
from fastapi import Request
from fastapi.responses import Response
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import UploadFile
from starlette.formparsers import MultiPartException, MultiPartParser

from lipsdf.service.core.errors import InvalidInput, PayloadTooLarge, UnsupportedMediaType

JSON_TYPE = "application/json"
NPY_TYPE = "application/x-npy"
NPZ_TYPE = "application/x-npz"
MULTIPART_TYPE = "multipart/form-data"

NPY_MAGIC = b"\x93NUMPY"
MAX_NPY_HEADER_BYTES = 64 * 1024
# JSON bodies up to this size are parsed on the event loop: orjson takes about 0.2 ms for 1,000 points (64 KB),
# a round trip through the thread pool 1 ms idle and 4 ms at the median under issue 17's mix (session 17)
INLINE_JSON_BYTES = 128 * 1024


def media_type(request: Request) -> str:
    """The request's content type without parameters, lower case ('' when absent)."""
    return request.headers.get("content-type", "").split(";", 1)[0].strip().lower()


def wants_npz(request: Request) -> bool:
    return NPZ_TYPE in request.headers.get("accept", "").lower()


def _declared_length(request: Request, limit: int) -> int | None:
    declared = request.headers.get("content-length")
    if declared is None:
        return None
    try:
        length = int(declared)
    except ValueError:
        raise InvalidInput("Content-Length must be an integer") from None
    if length > limit:
        raise PayloadTooLarge(f"request body of {length} bytes exceeds the limit of {limit} bytes")
    return length


async def limited_stream(request: Request, limit: int) -> AsyncIterator[bytes]:
    """The body's chunks, refusing (413) as soon as more than ``limit`` bytes arrive."""
    _declared_length(request, limit)
    received = 0
    async for chunk in request.stream():
        received += len(chunk)
        if received > limit:
            raise PayloadTooLarge(f"request body exceeds the limit of {limit} bytes")
        yield chunk


async def read_body(request: Request, limit: int) -> bytearray:
    """The whole body, refusing (413) more than ``limit`` bytes."""
    body = bytearray()
    async for chunk in limited_stream(request, limit):
        body += chunk
    return body


async def read_json(request: Request, limit: int) -> dict:
    """Parse a JSON object body of at most ``limit`` bytes (off the event loop when over ``INLINE_JSON_BYTES``).

    orjson, not the standard library: it parses a 1000-point body about 3x
    faster (bench/results/load.md, session 12) and refuses what is not JSON
    (NaN, Infinity, numbers beyond float64) as invalid JSON.
    """
    body = await read_body(request, limit)
    try:
        # a small body parses faster than a trip to the thread pool and back takes under load
        payload = orjson.loads(body) if len(body) <= INLINE_JSON_BYTES else await run_in_threadpool(orjson.loads, body)
    except (ValueError, UnicodeDecodeError) as exc:
        raise InvalidInput(f"body is not valid JSON ({exc})") from None
    if not isinstance(payload, dict):
        raise InvalidInput("body must be a JSON object")
    return payload


def _parse_npy_header(data: bytes | bytearray):
    """(shape, dtype, fortran_order, header_bytes) of an .npy prefix, or None if it is incomplete."""
    if len(data) < 10:
        return None
    if bytes(data[:6]) != NPY_MAGIC:
        raise InvalidInput("body is not an .npy file (bad magic)")
    major = data[6]
    if major == 1:
        start, length = 10, struct.unpack("<H", bytes(data[8:10]))[0]
    elif major == 2:
        if len(data) < 12:
            return None
        start, length = 12, struct.unpack("<I", bytes(data[8:12]))[0]
    else:
        raise InvalidInput(f"unsupported .npy format version {major}")
    if length > MAX_NPY_HEADER_BYTES:
        raise InvalidInput(".npy header too large")
    if len(data) < start + length:
        return None
    reader = np.lib.format.read_array_header_1_0 if major == 1 else np.lib.format.read_array_header_2_0
    try:
        shape, fortran_order, dtype = reader(io.BytesIO(bytes(data[8:start + length])),
                                             max_header_size=MAX_NPY_HEADER_BYTES)
    except ValueError as exc:
        raise InvalidInput(f"bad .npy header ({exc})") from None
    return shape, dtype, fortran_order, start + length


async def read_npy(request: Request, limit: int, max_rows: int, columns: int) -> np.ndarray:
    """Read an .npy body holding a float32/float64 ``(n, columns)`` array.

    The header is checked first: a wrong dtype or shape is refused (422) and
    more than ``max_rows`` rows (413) before the payload is read.
    """
    chunks = limited_stream(request, limit).__aiter__()
    head = bytearray()
    parsed = None
    while parsed is None:
        try:
            head += await chunks.__anext__()
        except StopAsyncIteration:
            raise InvalidInput("truncated .npy body") from None
        parsed = _parse_npy_header(head)
    shape, dtype, fortran_order, header_bytes = parsed
    if dtype.kind != "f" or dtype.itemsize not in (4, 8):
        raise InvalidInput(f".npy array must be float32 or float64, got {dtype}")
    if len(shape) != 2 or shape[1] != columns:
        raise InvalidInput(f".npy array must have shape (n, {columns}), got {shape}")
    if shape[0] > max_rows:
        raise PayloadTooLarge(f"{shape[0]} rows exceed the limit of {max_rows} per request")
    payload = bytearray(shape[0] * columns * dtype.itemsize)
    view = memoryview(payload)
    filled = min(len(head) - header_bytes, len(payload))
    view[:filled] = head[header_bytes:header_bytes + filled]
    extra = len(head) - header_bytes - filled
    async for chunk in chunks:
        if extra or filled + len(chunk) > len(payload):
            extra += len(chunk)
            continue
        view[filled:filled + len(chunk)] = chunk
        filled += len(chunk)
    if extra:
        raise InvalidInput(".npy body has trailing bytes after the array")
    if filled != len(payload):
        raise InvalidInput(f"truncated .npy body ({filled} of {len(payload)} payload bytes)")
    return np.frombuffer(payload, dtype=dtype).reshape(shape, order="F" if fortran_order else "C")


async def read_upload(request: Request, limit: int) -> tuple[bytes, dict[str, str]]:
    """The ``bundle`` file and the text fields of a multipart upload of at most ``limit`` bytes."""
    _, data, fields = await read_file_upload(request, limit, "bundle", "the zipped bundle file")
    return data, fields


async def read_file_upload(request: Request, limit: int, file_field: str,
                           what: str) -> tuple[str, bytes, dict[str, str]]:
    """(file name, bytes, text fields) of a multipart upload of one file of at most ``limit`` bytes."""
    if media_type(request) != MULTIPART_TYPE:
        raise UnsupportedMediaType(f"uploads must be {MULTIPART_TYPE} with a {file_field!r} file")
    parser = MultiPartParser(request.headers, limited_stream(request, limit), max_files=1, max_fields=8)
    try:
        form = await parser.parse()
    except MultiPartException as exc:
        raise InvalidInput(f"bad multipart body: {exc.message}") from None
    try:
        upload = form.get(file_field)
        if not isinstance(upload, UploadFile):
            raise InvalidInput(f"multipart field {file_field!r} ({what}) is required")
        data = await upload.read()
        fields = {key: value for key, value in form.multi_items() if isinstance(value, str)}
    finally:
        await form.close()
    return upload.filename or "", data, fields


def encode_npz(arrays: dict[str, np.ndarray]) -> bytes:
    """Uncompressed .npz of the named arrays."""
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


def _json_ready(array: np.ndarray, present: np.ndarray | None):
    """Array ready for orjson, with rows where ``present`` is false as null.

    orjson writes float arrays itself (NaN as null); only an array with absent
    rows becomes nested lists. Flags and indices (a scene's ``object``, -1 for
    a miss) are never null.
    """
    if array.dtype == bool or array.dtype.kind in "iu" or present is None or present.all():
        return np.ascontiguousarray(array)
    values = array.tolist()
    for index in np.flatnonzero(~present):
        values[index] = None
    return values


class _OrjsonResponse(Response):
    media_type = JSON_TYPE

    def render(self, content) -> bytes:
        # a float array becomes JSON numbers without a Python float per element: for a 1000-point answer
        # 28x faster than lists through the standard library (bench/results/load.md, session 12)
        return orjson.dumps(content, option=orjson.OPT_SERIALIZE_NUMPY)


def render_response(outputs: dict[str, np.ndarray], as_npz: bool, present: np.ndarray | None = None) -> Response:
    """Query outputs as a .npz or JSON response (rows where ``present`` is false as null); blocking."""
    if as_npz:
        return Response(encode_npz(outputs), media_type=NPZ_TYPE)
    return _OrjsonResponse({name: _json_ready(array, present) for name, array in outputs.items()})
