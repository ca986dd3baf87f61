"""The client's exceptions: one hierarchy, never a raw httpx exception.

::

    LipsdfError
    ├── ConnectionError          the server could not be reached (also a builtin ConnectionError)
    ├── TimeoutError             no answer in time, or job.wait() ran out (also a builtin TimeoutError)
    ├── InvalidInputError        an argument was refused before any request (also a ValueError)
    ├── UnexpectedResponseError  the server's answer could not be understood
    ├── JobError                 a fit job did not produce a model
    │   ├── JobFailedError       the job failed; .job holds its error
    │   └── JobCancelledError    the job was cancelled
    └── APIError                 the server answered with an error status
        ├── BadRequestError      400, 415, 422 and other 4xx: the server's message says why
        ├── AuthenticationError  401, 403
        ├── NotFoundError        404: unknown model, job or scene
        ├── ConflictError        409: a scene id taken, a scene whose model is gone, a job state
        ├── PayloadTooLargeError 413: lower chunk_size, or the upload is too big
        ├── RateLimitedError     429: .retry_after in seconds when the server gave one
        └── ServerError          5xx
            └── ServiceUnavailableError 503

Every :class:`APIError` carries ``status_code``, the server's ``code`` and
``message`` (from its ``{"error": {"code", "message"}}`` body), the request's
``method`` and ``url`` and ``retry_after`` (seconds or None).
"""

from __future__ import annotations

import builtins
from typing import Any


class LipsdfError(Exception):
    """Base class of every error the client raises."""


class ConnectionError(LipsdfError, builtins.ConnectionError):  # noqa: A001 - deliberate, like requests
    """The server could not be reached or dropped the connection (after retries)."""


class TimeoutError(LipsdfError, builtins.TimeoutError):  # noqa: A001
    """The server did not answer within the client's timeout, or a wait ran out."""


class InvalidInputError(LipsdfError, ValueError):
    """An argument has the wrong shape or type; nothing was sent."""


class UnexpectedResponseError(LipsdfError):
    """The server answered with a success status but a body the client cannot read."""


class JobError(LipsdfError):
    """A fit job ended without a model. ``job`` is the job as last seen."""

    def __init__(self, message: str, job: Any = None) -> None:
        super().__init__(message)
        self.job = job


class JobFailedError(JobError):
    """The fit job failed on the server; the message is the job's error."""


class JobCancelledError(JobError):
    """The fit job was cancelled."""


class APIError(LipsdfError):
    """The server answered with an error status.

    Attributes
    ----------
    status_code : int
    code : str
      The server's machine-readable error code ("not_found", ...), or "" when
      the body held none.
    message : str
      The server's explanation.
    method, url : str
      The request that failed.
    retry_after : float or None
      Seconds the server asked to wait (Retry-After), if any.
    """

    def __init__(
        self,
        message: str,
        *,
        status_code: int,
        code: str = "",
        method: str = "",
        url: str = "",
        retry_after: float | None = None,
    ) -> None:
        super().__init__(message)
        self.message = message
        self.status_code = status_code
        self.code = code
        self.method = method
        self.url = url
        self.retry_after = retry_after

    def __str__(self) -> str:
        code = f" {self.code}" if self.code else ""
        return f"{self.status_code}{code}: {self.message} ({self.method} {self.url})"


class BadRequestError(APIError):
    """The server refused the request (wrong shape, NaN, bad option, ...)."""


class AuthenticationError(APIError):
    """The server refused the API key (401 or 403)."""


class NotFoundError(APIError):
    """No such model or job (404)."""


class ConflictError(APIError):
    """The request conflicts with the resource's state (409)."""


class PayloadTooLargeError(APIError):
    """Too many points in one request or an upload over the server's limit (413)."""


class RateLimitedError(APIError):
    """The server is busy or a queue is full (429), after retries."""


class ServerError(APIError):
    """The server failed (5xx)."""


class ServiceUnavailableError(ServerError):
    """The server is temporarily unable to answer (503), after retries."""


def error_class_for_status(status_code: int) -> type[APIError]:
    """The :class:`APIError` subclass raised for an HTTP error status."""
    exact = {
        401: AuthenticationError,
        403: AuthenticationError,
        404: NotFoundError,
        409: ConflictError,
        413: PayloadTooLargeError,
        429: RateLimitedError,
        503: ServiceUnavailableError,
    }
    if status_code in exact:
        return exact[status_code]
    if status_code >= 500:
        return ServerError
    if status_code >= 400:
        return BadRequestError
    return APIError
