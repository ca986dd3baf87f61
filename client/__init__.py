"""lipsdf client: query and fit signed distance fields over HTTP, numpy in, numpy out.

>>> from client import Client
>>> with Client("http://127.0.0.1:8000") as lipsdf:
...     bunny = lipsdf.model("bunny")
...     distance = bunny.value(points)            # (n,) float64
...     distance, gradient = bunny.gradient(points)

Needs only numpy and httpx (``pip install 'lipsdf[client]'``). See
docs/client.md for the guide and :mod:`client.errors` for the exceptions.
"""

from ._async import AsyncClient, AsyncJob, AsyncModel
from ._base import DEFAULT_CHUNK_SIZE, DEFAULT_MAX_RETRIES, DEFAULT_TIMEOUT, RetryPolicy, __version__
from ._sync import Client, Job, Model
from .errors import (
    APIError,
    AuthenticationError,
    BadRequestError,
    ConflictError,
    ConnectionError,
    InvalidInputError,
    JobCancelledError,
    JobError,
    JobFailedError,
    LipsdfError,
    NotFoundError,
    PayloadTooLargeError,
    RateLimitedError,
    ServerError,
    ServiceUnavailableError,
    TimeoutError,
    UnexpectedResponseError,
)
from .models import Clearance, ClosestPoints, Gradient, JobStatus, ModelSummary, RayHits

__all__ = [
    "APIError",
    "AsyncClient",
    "AsyncJob",
    "AsyncModel",
    "AuthenticationError",
    "BadRequestError",
    "Clearance",
    "Client",
    "ClosestPoints",
    "ConflictError",
    "ConnectionError",
    "DEFAULT_CHUNK_SIZE",
    "DEFAULT_MAX_RETRIES",
    "DEFAULT_TIMEOUT",
    "Gradient",
    "InvalidInputError",
    "Job",
    "JobCancelledError",
    "JobError",
    "JobFailedError",
    "JobStatus",
    "LipsdfError",
    "Model",
    "ModelSummary",
    "NotFoundError",
    "PayloadTooLargeError",
    "RateLimitedError",
    "RayHits",
    "RetryPolicy",
    "ServerError",
    "ServiceUnavailableError",
    "TimeoutError",
    "UnexpectedResponseError",
    "__version__",
]
