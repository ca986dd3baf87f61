"""The one mapping from errors to HTTP responses.

/v1 answers ``{"error": {"code", "message"}}``; the Open Inference Protocol's
paths (/v2) answer its own shape, ``{"error": "message"}``, and a bad request
there is 400, as its clients expect.
"""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from lipsdf.service.core.load_limits import DeadlineExceeded, Overloaded
from lipsdf.service.core.errors import (FeatureUnavailable, InvalidBundle, InvalidInput, InvalidModelId, JobConflict,
                                 JobNotFound, LipsdfError, ModelNotFound, ModelUnavailable, PayloadTooLarge,
                                 QueueFull, SceneConflict, SceneNotFound, StorageFull, UnsupportedMediaType)

logger = logging.getLogger("lipsdf.service")

STATUS_BY_ERROR: dict[type[LipsdfError], int] = {
    ModelNotFound: 404,
    JobNotFound: 404,
    JobConflict: 409,
    SceneNotFound: 404,
    SceneConflict: 409,
    PayloadTooLarge: 413,
    UnsupportedMediaType: 415,
    InvalidInput: 422,
    InvalidModelId: 422,
    InvalidBundle: 422,
    QueueFull: 429,
    ModelUnavailable: 500,
    StorageFull: 507,
    FeatureUnavailable: 503,
    Overloaded: 503,
    DeadlineExceeded: 503,
}

HTTP_CODES = {404: "not_found", 405: "method_not_allowed"}

OPEN_INFERENCE_PREFIX = "/v2"
# the protocol's clients read any 4xx as "bad request"; 422 is /v1's
OPEN_INFERENCE_STATUS = {422: 400}


def error_response(status: int, code: str, message: str, headers: dict | None = None,
                   request: Request | None = None) -> JSONResponse:
    if request is not None and (request.url.path == OPEN_INFERENCE_PREFIX
                                or request.url.path.startswith(OPEN_INFERENCE_PREFIX + "/")):
        return JSONResponse({"error": message}, status_code=OPEN_INFERENCE_STATUS.get(status, status),
                            headers=headers)
    return JSONResponse({"error": {"code": code, "message": message}}, status_code=status, headers=headers)


async def _domain_error(request: Request, exc: LipsdfError) -> JSONResponse:
    status = STATUS_BY_ERROR.get(type(exc), 500)
    # The rest of a refused body is not read: the connection cannot be reused.
    headers = {"Connection": "close"} if status == 413 else None
    if isinstance(exc, (QueueFull, Overloaded, DeadlineExceeded)):
        headers = {"Retry-After": str(exc.retry_after_s)}
    return error_response(status, exc.code, exc.message, headers, request)


async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
    return error_response(exc.status_code, HTTP_CODES.get(exc.status_code, "http_error"), str(exc.detail),
                          getattr(exc, "headers", None), request)


async def _validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
    first = exc.errors()[0] if exc.errors() else {}
    where = ".".join(str(part) for part in first.get("loc", ()))
    return error_response(422, InvalidInput.code, f"{where}: {first.get('msg', 'invalid request')}",
                          request=request)


async def _unexpected_error(request: Request, exc: Exception) -> JSONResponse:
    logger.exception("unhandled error on %s %s", request.method, request.url.path)
    return error_response(500, "internal_error", "internal server error", request=request)


def install_error_handlers(app: FastAPI) -> None:
    app.add_exception_handler(LipsdfError, _domain_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(Exception, _unexpected_error)
