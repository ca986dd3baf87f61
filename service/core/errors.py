"""Domain errors of the query service.

The core raises these; the HTTP layer maps each ``code`` to a status in one
place (``lipsdf.service.api.errors``). Messages are meant for the client: they say
what was wrong with the request, never dump internals.
"""

from __future__ import annotations

import contextlib
import errno


class LipsdfError(Exception):
    """Base class: ``code`` is a stable machine-readable identifier."""

    code = "error"

    def __init__(self, message: str):
        super().__init__(message)
        self.message = message


class ModelNotFound(LipsdfError):
    code = "model_not_found"


class InvalidModelId(LipsdfError):
    code = "invalid_model_id"


class InvalidBundle(LipsdfError):
    """An uploaded bundle is malformed, tampered with or unsafe."""

    code = "invalid_bundle"


class ModelUnavailable(LipsdfError):
    """A stored bundle exists but cannot be loaded (corrupted on disk)."""

    code = "model_unavailable"


class InvalidInput(LipsdfError):
    """Wrong shape, non-finite values, zero-length direction, negative radius, bad option."""

    code = "invalid_input"


class PayloadTooLarge(LipsdfError):
    code = "payload_too_large"


class UnsupportedMediaType(LipsdfError):
    code = "unsupported_media_type"


class JobNotFound(LipsdfError):
    code = "job_not_found"


class JobConflict(LipsdfError):
    """The job's state forbids the request (cancel a finished job, Idempotency-Key reused)."""

    code = "job_conflict"


class QueueFull(LipsdfError):
    """Too many jobs are waiting; ``retry_after_s`` says when to try again."""

    code = "queue_full"

    def __init__(self, message: str, retry_after_s: int):
        super().__init__(message)
        self.retry_after_s = int(retry_after_s)


class FeatureUnavailable(LipsdfError):
    """This installation lacks what the request needs (e.g. trimesh for fit jobs)."""

    code = "unavailable"


class SceneNotFound(LipsdfError):
    code = "scene_not_found"


class SceneConflict(LipsdfError):
    """The scene cannot answer as stored (one of its models is gone), or its id is taken."""

    code = "scene_conflict"


class StorageFull(LipsdfError):
    """The store's disk or quota is full: the write was undone and nothing stored changed."""

    code = "insufficient_storage"


@contextlib.contextmanager
def storage_guard(what: str):
    """Turn a full disk or quota (ENOSPC, EDQUOT) while writing ``what`` into :class:`StorageFull`.

    Callers clean up their partial files before the error leaves this block.
    """
    try:
        yield
    except OSError as exc:
        if exc.errno in (errno.ENOSPC, errno.EDQUOT):
            raise StorageFull(f"no space left on the store's disk to write {what}: free space and retry "
                              "(nothing stored was changed)") from None
        raise
