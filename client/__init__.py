"""lipsdf client: query and fit signed distance fields over HTTP, numpy in, numpy out.

>>> from lipsdf import Client
>>> with Client("http://127.0.0.1:8000") as lipsdf:
...     bunny = lipsdf.model("bunny")
...     distance = bunny.value(points)            # (n,) float64
...     distance, gradient = bunny.gradient(points)

Needs only numpy and httpx (``pip install 'lipsdf[client]'``). See
docs/client.md for the guide and :mod:`lipsdf.errors` for the exceptions.

The installed package is one namespace: this folder (``client/`` in the
repository) is ``lipsdf`` itself, the query service is ``lipsdf.service`` and
the fit worker ``lipsdf.worker``. The client's names load on first use, so
``import lipsdf.service`` in the server image needs neither httpx nor the client.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

if __name__ != "lipsdf":
    raise ImportError(f"the folder client/ installs as the package 'lipsdf': use `import lipsdf`, not `import {__name__}`")

_SOURCES = {
    "_async": ("AsyncClient", "AsyncJob", "AsyncModel", "AsyncScene"),
    "_base": ("DEFAULT_CHUNK_SIZE", "DEFAULT_MAX_RETRIES", "DEFAULT_TIMEOUT", "RetryPolicy", "__version__"),
    "_sync": ("Client", "Job", "Model", "Scene"),
    "errors": (
        "APIError",
        "AuthenticationError",
        "BadRequestError",
        "ConflictError",
        "ConnectionError",
        "InvalidInputError",
        "JobCancelledError",
        "JobError",
        "JobFailedError",
        "LipsdfError",
        "NotFoundError",
        "PayloadTooLargeError",
        "RateLimitedError",
        "ServerError",
        "ServiceUnavailableError",
        "TimeoutError",
        "UnexpectedResponseError",
    ),
    "models": (
        "Clearance",
        "ClosestPoints",
        "Collision",
        "Gradient",
        "JobStatus",
        "ModelSummary",
        "RayHits",
        "SceneClearance",
        "SceneClosestPoints",
        "SceneCollision",
        "SceneDistance",
        "SceneGradient",
        "SceneRayHits",
        "SceneSweep",
        "Sweep",
    ),
}
_MODULE_OF = {name: module for module, names in _SOURCES.items() for name in names}

__all__ = sorted(_MODULE_OF)


def __getattr__(name: str):
    if name in ("service", "worker"):
        return importlib.import_module(f".{name}", __name__)
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module 'lipsdf' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__) | {"service", "worker"})


if TYPE_CHECKING:
    from ._async import AsyncClient, AsyncJob, AsyncModel, AsyncScene
    from ._base import DEFAULT_CHUNK_SIZE, DEFAULT_MAX_RETRIES, DEFAULT_TIMEOUT, RetryPolicy, __version__
    from ._sync import Client, Job, Model, Scene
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
    from .models import (
        Clearance,
        ClosestPoints,
        Collision,
        Gradient,
        JobStatus,
        ModelSummary,
        RayHits,
        SceneClearance,
        SceneClosestPoints,
        SceneCollision,
        SceneDistance,
        SceneGradient,
        SceneRayHits,
        SceneSweep,
        Sweep,
    )
