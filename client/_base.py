"""What the sync and async clients share: configuration, the request builder,
response decoding, error mapping and the retry policy.

Nothing here performs I/O on the network; :mod:`lipsdf._sync` and
:mod:`lipsdf._async` only send the :class:`RequestSpec` objects built here and
hand the responses back, so both clients build byte-identical requests and
decode answers the same way.
"""

from __future__ import annotations

import email.utils
import io
import json
import math
import os
import random
import sys
import time
import uuid
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Literal, Sequence
from urllib.parse import quote

import httpx
import numpy as np

from . import errors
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

__version__ = "0.1.0"

NPY = "application/x-npy"
NPZ = "application/x-npz"

DEFAULT_TIMEOUT = httpx.Timeout(60.0, connect=10.0)
DEFAULT_MAX_RETRIES = 3
# Rows per request. Bounds the memory and time of one request; the server's
# default cap is 2,000,000 points per request.
DEFAULT_CHUNK_SIZE = 250_000
RETRY_STATUSES = frozenset({429, 503})

Transport = Literal["binary", "json"]


class _NotGiven:
    def __repr__(self) -> str:
        return "NOT_GIVEN"


# Default of ``timeout``: None already means "no timeout" in httpx.
NOT_GIVEN: Any = _NotGiven()


# ---------------------------------------------------------------- requests


@dataclass(frozen=True)
class RequestSpec:
    """One HTTP request, independent of the client that sends it.

    ``idempotent`` says whether resending it after a dropped connection, a 429
    or a 503 is safe.
    """

    method: str
    path: str
    params: dict | None = None
    headers: dict | None = None
    content: bytes | None = None
    json: Any = None
    data: dict | None = None
    files: dict | None = None
    idempotent: bool = True

    def send_kwargs(self) -> dict:
        kwargs: dict[str, Any] = {}
        for name in ("params", "headers", "content", "data", "files"):
            value = getattr(self, name)
            if value is not None:
                kwargs[name] = value
        if self.json is not None:
            kwargs["json"] = self.json
        return kwargs


def _quote(identifier: str) -> str:
    if not isinstance(identifier, str) or not identifier:
        raise errors.InvalidInputError(f"identifier must be a non-empty string, got {identifier!r}")
    return quote(identifier, safe="")


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    raise TypeError(f"{type(value).__name__} is not JSON serializable")


# ---------------------------------------------------------------- queries


@dataclass(frozen=True)
class QuerySpec:
    """One query endpoint: its path, the width of its input rows and its outputs.

    ``outputs`` maps each output name to its kind: "scalar" (n,) float64,
    "vector" (n, 3) float64 or "flag" (n,) bool.
    """

    endpoint: str
    width: int
    outputs: dict[str, str]
    json_body: Callable[[np.ndarray], dict]


QUERIES: dict[str, QuerySpec] = {
    "value": QuerySpec("value", 3, {"distance": "scalar"}, lambda rows: {"points": rows.tolist()}),
    "gradient": QuerySpec(
        "gradient", 3, {"distance": "scalar", "gradient": "vector"}, lambda rows: {"points": rows.tolist()}
    ),
    "closest_point": QuerySpec(
        "closest-point",
        3,
        {"points": "vector", "distance": "scalar", "converged": "flag"},
        lambda rows: {"points": rows.tolist()},
    ),
    "raycast": QuerySpec(
        "raycast",
        6,
        {"hit": "flag", "t": "scalar", "points": "vector", "normals": "vector"},
        lambda rows: {"origins": rows[:, :3].tolist(), "directions": rows[:, 3:].tolist()},
    ),
    "clearance": QuerySpec(
        "clearance", 4, {"clearance": "scalar", "certified_free": "flag"}, lambda rows: {"spheres": rows.tolist()}
    ),
    "collision": QuerySpec(
        "collision", 4, {"certified_free": "flag", "margin": "scalar"}, lambda rows: {"spheres": rows.tolist()}
    ),
    "sweep": QuerySpec(
        "sweep",
        7,
        {"certified_free": "flag", "t_contact": "scalar", "clearance": "scalar"},
        lambda rows: {"segments": rows.tolist()},
    ),
}


def as_rows(values: Any, width: int, name: str) -> np.ndarray:
    """``values`` as a C-contiguous (n, width) float array.

    float32 input stays float32 (half the bytes on the wire); anything else
    becomes float64. An empty sequence is an empty batch.
    """
    if isinstance(values, np.ndarray) and values.dtype in (np.float32, np.float64):
        array = values
    else:
        try:
            array = np.asarray(values, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise errors.InvalidInputError(f"{name} must be numbers of shape (n, {width}): {exc}") from None
    if array.size == 0 and array.ndim == 1:
        array = array.reshape(0, width)
    if array.ndim != 2 or array.shape[1] != width:
        raise errors.InvalidInputError(f"{name} must have shape (n, {width}), got {array.shape}")
    return np.ascontiguousarray(array)


def ray_rows(origins: Any, directions: Any) -> np.ndarray:
    """Origins (n, 3) and directions (n, 3) as one (n, 6) array (the binary format)."""
    origins = as_rows(origins, 3, "origins")
    directions = as_rows(directions, 3, "directions")
    if origins.shape != directions.shape:
        raise errors.InvalidInputError(
            f"origins and directions must have the same shape, got {origins.shape} and {directions.shape}"
        )
    return np.hstack([origins, directions])


def sphere_rows(centers: Any, radii: Any) -> np.ndarray:
    """Centres (n, 3) and radii (n,) (or one radius for all) as one (n, 4) array."""
    centers = as_rows(centers, 3, "centers")
    try:
        radii = np.asarray(radii, dtype=centers.dtype)
    except (TypeError, ValueError) as exc:
        raise errors.InvalidInputError(f"radii must be numbers: {exc}") from None
    if radii.ndim == 0:
        radii = np.full(centers.shape[0], radii, dtype=centers.dtype)
    if radii.shape != (centers.shape[0],):
        raise errors.InvalidInputError(f"radii must have shape ({centers.shape[0]},), got {radii.shape}")
    return np.hstack([centers, radii[:, None]])


def segment_rows(starts: Any, ends: Any, radii: Any) -> np.ndarray:
    """Segment starts (n, 3), ends (n, 3) and radii (n,) (or one for all) as one (n, 7) array."""
    starts = as_rows(starts, 3, "starts")
    ends = as_rows(ends, 3, "ends")
    if ends.shape != starts.shape:
        raise errors.InvalidInputError(f"starts and ends must have the same shape, got {starts.shape} and {ends.shape}")
    spheres = sphere_rows(starts, radii)
    return np.hstack([starts, ends.astype(spheres.dtype), spheres[:, 3:]])


def encode_npy(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.lib.format.write_array(buffer, np.ascontiguousarray(array), allow_pickle=False)
    return buffer.getvalue()


def _shape_output(values: Any, kind: str, rows: int, name: str) -> np.ndarray:
    if kind == "vector":
        if isinstance(values, list):
            # JSON misses are null rows; the binary path already has NaN rows.
            values = [[np.nan] * 3 if row is None else row for row in values]
        array = np.asarray(values, dtype=np.float64)
        shape: tuple[int, ...] = (rows, 3)
    elif kind == "flag":
        array = np.asarray(values).astype(bool)
        shape = (rows,)
    elif kind == "index":
        array = np.asarray(values, dtype=np.int64)
        shape = (rows,)
    else:
        if isinstance(values, list):
            values = [np.nan if v is None else v for v in values]
        array = np.asarray(values, dtype=np.float64)
        shape = (rows,)
    if array.size != int(np.prod(shape)):
        raise errors.UnexpectedResponseError(
            f"server returned {name} with shape {array.shape} for {rows} rows"
        )
    return array.reshape(shape)


@dataclass
class QueryPlan:
    """A query split into chunk requests, and how to put the answers back together."""

    query: str
    requests: list[RequestSpec]
    rows: list[int]
    binary: bool
    parts: list[dict] = field(default_factory=list)
    scene: bool = False

    @property
    def outputs(self) -> dict[str, str]:
        """Output name -> kind; a scene's answers add ``object``."""
        outputs = QUERIES[self.query].outputs
        return {**outputs, "object": "index"} if self.scene else outputs

    def decode(self, index: int, response: httpx.Response) -> dict[str, np.ndarray]:
        outputs = self.outputs
        if self.binary:
            try:
                with np.load(io.BytesIO(response.content), allow_pickle=False) as archive:
                    raw = {name: archive[name] for name in outputs}
            except Exception as exc:  # a truncated or foreign body can raise many types
                raise errors.UnexpectedResponseError(
                    f"could not read the server's .npz answer ({exc.__class__.__name__}: {exc})"
                ) from None
        else:
            body = decode_json(response)
            try:
                raw = {name: body[name] for name in outputs}
            except (KeyError, TypeError):
                raise errors.UnexpectedResponseError(
                    f"server answer lacks one of {list(outputs)}"
                ) from None
        return {name: _shape_output(raw[name], kind, self.rows[index], name) for name, kind in outputs.items()}

    def combine(self, parts: Sequence[dict[str, np.ndarray]]) -> Any:
        """Concatenate the chunks' outputs in order and wrap them in the query's result type."""
        merged = {
            name: parts[0][name] if len(parts) == 1 else np.concatenate([p[name] for p in parts])
            for name in self.outputs
        }
        if self.scene:
            return _scene_result(self.query, merged)
        if self.query == "value":
            return merged["distance"]
        if self.query == "gradient":
            return Gradient(merged["distance"], merged["gradient"])
        if self.query == "closest_point":
            return ClosestPoints(merged["points"], merged["distance"], merged["converged"])
        if self.query == "raycast":
            return RayHits(merged["hit"], merged["t"], merged["points"], merged["normals"])
        if self.query == "collision":
            return Collision(merged["certified_free"], merged["margin"])
        if self.query == "sweep":
            return Sweep(merged["certified_free"], merged["t_contact"], merged["clearance"])
        return Clearance(merged["clearance"], merged["certified_free"])


def _scene_result(query: str, merged: dict[str, np.ndarray]) -> Any:
    """A scene query's outputs in its result type (the model's fields, then ``object``)."""
    if query == "raycast":
        return SceneRayHits(merged["hit"], merged["t"], merged["points"], merged["normals"], merged["object"])
    result_type = {
        "value": SceneDistance,
        "gradient": SceneGradient,
        "closest_point": SceneClosestPoints,
        "clearance": SceneClearance,
        "collision": SceneCollision,
        "sweep": SceneSweep,
    }[query]
    return result_type(*(merged[name] for name in result_type._fields))


def pose_json(pose: Any, where: str = "pose") -> Any:
    """A pose for the server: a (4, 4) array-like, a ``(translation, quaternion)`` pair or None (identity).

    The quaternion is ``[w, x, y, z]`` (scalar first). The server checks that
    the transform is rigid.
    """
    if pose is None:
        return None
    if isinstance(pose, dict):
        try:
            return {key: np.asarray(value, dtype=np.float64).tolist() for key, value in pose.items()}
        except (TypeError, ValueError):
            raise errors.InvalidInputError(f"{where}: translation and rotation must be numbers") from None
    if isinstance(pose, (tuple, list)) and len(pose) == 2:
        translation, rotation = (np.asarray(part, dtype=np.float64) for part in pose)
        if translation.shape != (3,) or rotation.shape != (4,):
            raise errors.InvalidInputError(
                f"{where} as a pair must be (translation (3,), quaternion [w, x, y, z] (4,)), "
                f"got shapes {translation.shape} and {rotation.shape}"
            )
        return {"translation": translation.tolist(), "rotation": rotation.tolist()}
    try:
        matrix = np.asarray(pose, dtype=np.float64)
    except (TypeError, ValueError):
        raise errors.InvalidInputError(f"{where} must be a (4, 4) matrix or a (translation, quaternion) pair") from None
    if matrix.shape != (4, 4):
        raise errors.InvalidInputError(f"{where} must be a (4, 4) matrix, got shape {matrix.shape}")
    return matrix.tolist()


def scene_objects_json(objects: Any) -> list[dict]:
    """``objects`` for the server: each a model (id or model object), a ``(model, pose)`` pair or a dict."""
    if isinstance(objects, (str, bytes)) or not isinstance(objects, Sequence) or not len(objects):
        raise errors.InvalidInputError("objects must be a non-empty sequence of models or (model, pose) pairs")
    entries = []
    for index, entry in enumerate(objects):
        if isinstance(entry, dict):
            model, pose = entry.get("model"), entry.get("pose")
        elif isinstance(entry, (tuple, list)) and len(entry) == 2:
            model, pose = entry
        else:
            model, pose = entry, None
        model_id = getattr(model, "id", model)
        if not isinstance(model_id, str):
            raise errors.InvalidInputError(f"objects[{index}]: the model must be an id or a model, got {model!r}")
        json_pose = pose_json(pose, f"objects[{index}].pose")
        entries.append({"model": model_id} if json_pose is None else {"model": model_id, "pose": json_pose})
    return entries


def decode_json(response: httpx.Response) -> Any:
    try:
        return response.json()
    except ValueError:
        raise errors.UnexpectedResponseError(
            f"server answered {response.status_code} with a body that is not JSON"
        ) from None


# ---------------------------------------------------------------- errors and retries


def parse_retry_after(value: str | None, now: float | None = None) -> float | None:
    """Seconds to wait from a Retry-After header (delta seconds or an HTTP date)."""
    if value is None or not value.strip():
        return None
    value = value.strip()
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    return max(0.0, when.timestamp() - (time.time() if now is None else now))


def error_from_response(response: httpx.Response) -> errors.APIError:
    """The :class:`~lipsdf.errors.APIError` for an error response, with the server's message."""
    code, message = "", ""
    try:
        body = response.json()
    except ValueError:
        body = None
    if isinstance(body, dict):
        detail = body.get("error")
        if isinstance(detail, dict):
            code = str(detail.get("code") or "")
            message = str(detail.get("message") or "")
        elif "detail" in body:
            detail = body["detail"]
            message = detail if isinstance(detail, str) else json.dumps(detail)
    if not message:
        message = response.text.strip()[:500] or response.reason_phrase or "error"
    request = response.request
    cls = errors.error_class_for_status(response.status_code)
    return cls(
        message,
        status_code=response.status_code,
        code=code,
        method=request.method,
        url=str(request.url),
        retry_after=parse_retry_after(response.headers.get("Retry-After")),
    )


def error_from_exception(exc: Exception, spec: RequestSpec, url: str) -> tuple[errors.LipsdfError, bool]:
    """Map an httpx exception to a client error, and say whether a retry is safe.

    A refused or timed-out connection never reached the server, so it is
    always safe to retry. A connection dropped mid-request is retried only for
    idempotent requests. A read or write timeout is not retried: the server
    may still be working on it, and resending would double its load.
    """
    where = f"{spec.method} {url}"
    if isinstance(exc, (httpx.ConnectTimeout, httpx.PoolTimeout)):
        return errors.TimeoutError(f"timed out connecting: {where} ({exc})"), True
    if isinstance(exc, httpx.TimeoutException):
        return errors.TimeoutError(f"timed out waiting for the server: {where} ({exc})"), False
    if isinstance(exc, httpx.ConnectError):
        return errors.ConnectionError(f"could not connect: {where} ({exc})"), True
    if isinstance(exc, (httpx.NetworkError, httpx.RemoteProtocolError)):
        return errors.ConnectionError(f"connection lost: {where} ({exc})"), spec.idempotent
    if isinstance(exc, (httpx.UnsupportedProtocol, httpx.InvalidURL)):
        return errors.InvalidInputError(f"bad URL {url!r}: {exc}"), False
    return errors.ConnectionError(f"request failed: {where} ({exc.__class__.__name__}: {exc})"), False


HTTPX_ERRORS = (httpx.HTTPError, httpx.InvalidURL, httpx.StreamError)


@dataclass(frozen=True)
class RetryPolicy:
    """Exponential backoff with jitter, honouring Retry-After.

    Attempt ``k`` (0-based) waits ``backoff * 2**k`` seconds, capped at
    ``max_backoff``, with "equal jitter" (half fixed, half random) so that
    many clients do not retry in lockstep. A Retry-After from the server is a
    floor on the wait; one longer than ``max_retry_after`` is not waited for
    (the error is raised, with ``retry_after`` set).
    """

    max_retries: int = DEFAULT_MAX_RETRIES
    backoff: float = 0.5
    max_backoff: float = 8.0
    max_retry_after: float = 60.0

    def delay(self, attempt: int, retry_after: float | None = None) -> float | None:
        """Seconds to wait before retry number ``attempt + 1``, or None to give up."""
        if attempt >= self.max_retries:
            return None
        if retry_after is not None and retry_after > self.max_retry_after:
            return None
        capped = min(self.max_backoff, self.backoff * (2.0**attempt))
        wait = capped / 2.0 + random.uniform(0.0, capped / 2.0)
        return max(wait, retry_after or 0.0)


def retry_delay_for_status(
    policy: RetryPolicy, spec: RequestSpec, attempt: int, error: errors.APIError
) -> float | None:
    """Seconds to wait before resending after an error status, or None when it must not be retried."""
    if not spec.idempotent or error.status_code not in RETRY_STATUSES:
        return None
    return policy.delay(attempt, error.retry_after)


# ---------------------------------------------------------------- uploads


def mesh_upload(mesh: Any, file_type: str | None) -> tuple[str, bytes]:
    """(file name, bytes) for a mesh given as a path, bytes or a trimesh object.

    A trimesh object is exported with its own ``export`` method (PLY unless
    ``file_type`` says otherwise), so trimesh is never imported here.
    """
    if isinstance(mesh, (str, os.PathLike)):
        path = Path(mesh)
        try:
            return path.name, path.read_bytes()
        except OSError as exc:
            raise errors.InvalidInputError(f"cannot read mesh {path}: {exc}") from None
    if isinstance(mesh, (bytes, bytearray, memoryview)):
        if not file_type:
            raise errors.InvalidInputError("file_type (e.g. 'obj', 'stl', 'ply') is required when mesh is bytes")
        return f"mesh.{file_type.lstrip('.')}", bytes(mesh)
    export = getattr(mesh, "export", None)
    if callable(export):
        kind = (file_type or "ply").lstrip(".")
        data = export(file_type=kind)
        if isinstance(data, str):
            data = data.encode("utf-8")
        return f"mesh.{kind}", bytes(data)
    raise errors.InvalidInputError(
        f"mesh must be a path, bytes or a trimesh object, got {type(mesh).__name__}"
    )


def bundle_upload(bundle: Any) -> bytes:
    """Zip bytes for a bundle given as a directory, a .zip file or zip bytes."""
    if isinstance(bundle, (bytes, bytearray, memoryview)):
        return bytes(bundle)
    path = Path(bundle)
    if path.is_dir():
        buffer = io.BytesIO()
        with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_DEFLATED) as archive:
            for part in sorted(path.iterdir()):
                if part.is_file() and not part.name.startswith("."):
                    archive.write(part, arcname=part.name)
        return buffer.getvalue()
    try:
        return path.read_bytes()
    except OSError as exc:
        raise errors.InvalidInputError(f"cannot read bundle {path}: {exc}") from None


def save_bundle(data: bytes, path: str | os.PathLike) -> Path:
    """Write a downloaded bundle zip to ``path``.

    A path ending in ``.zip`` receives the archive; any other path becomes
    the bundle directory, unpacked from it. Either is written beside its
    destination first and renamed into place, so a failed download never
    leaves a half-written bundle.
    """
    destination = Path(path)
    destination.parent.mkdir(parents=True, exist_ok=True)
    staged = destination.parent / f".{destination.name}.part-{uuid.uuid4().hex[:8]}"
    if destination.suffix.lower() == ".zip":
        try:
            staged.write_bytes(data)
            os.replace(staged, destination)
        except BaseException:
            staged.unlink(missing_ok=True)
            raise
        return destination
    try:
        archive = zipfile.ZipFile(io.BytesIO(data))
    except zipfile.BadZipFile as exc:
        raise errors.UnexpectedResponseError(f"downloaded bundle is not a zip archive ({exc})") from None
    staged.mkdir()
    try:
        with archive:
            for member in archive.infolist():
                if member.is_dir():
                    continue
                name = member.filename.rsplit("/", 1)[-1]
                # The archive comes from a server we do not fully trust: write
                # only plain file names, never paths.
                if not name or name.startswith(".") or "\\" in name or ".." in member.filename.split("/"):
                    raise errors.UnexpectedResponseError(f"downloaded bundle holds an unsafe name {member.filename!r}")
                (staged / name).write_bytes(archive.read(member))
        if destination.exists():
            retired = destination.parent / f".{destination.name}.old-{uuid.uuid4().hex[:8]}"
            os.rename(destination, retired)
            os.rename(staged, destination)
            _remove_tree(retired)
        else:
            os.rename(staged, destination)
    except BaseException:
        _remove_tree(staged)
        raise
    return destination


def _remove_tree(path: Path) -> None:
    import shutil  # noqa: PLC0415 - only needed on this rare path

    shutil.rmtree(path, ignore_errors=True)


# ---------------------------------------------------------------- progress


class ProgressDisplay:
    """A progress bar for ``job.wait(progress=True)``: tqdm when installed, else one stderr line."""

    def __init__(self, enabled: bool, label: str, stream: Any = None) -> None:
        self._enabled = enabled
        self._label = label
        self._stream = stream or sys.stderr
        self._bar = None
        self._last = ""
        if not enabled:
            return
        try:
            from tqdm.auto import tqdm  # noqa: PLC0415 - optional dependency
        except ImportError:
            return
        self._bar = tqdm(
            total=100,
            desc=label,
            file=self._stream,
            bar_format="{desc}: {percentage:3.0f}%|{bar}| [{elapsed}<{remaining}{postfix}]",
        )

    def update(self, status: JobStatus) -> None:
        if not self._enabled:
            return
        percent = 100.0 * min(max(status.progress, 0.0), 1.0)
        stage = status.stage or status.state
        if self._bar is not None:
            self._bar.set_description_str(f"{self._label} {stage}", refresh=False)
            self._bar.set_postfix_str(status.message or "", refresh=False)
            self._bar.n = round(percent, 1)
            self._bar.refresh()
            return
        line = f"{self._label} {status.state} {stage} {percent:5.1f}%"
        if status.message:
            line += f" {status.message}"
        if line != self._last:
            self._stream.write("\r" + line.ljust(len(self._last)))
            self._stream.flush()
            self._last = line

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
        elif self._enabled and self._last:
            self._stream.write("\n")
            self._stream.flush()


# ---------------------------------------------------------------- client base


class BaseClient:
    """Configuration and request building shared by :class:`Client` and :class:`AsyncClient`."""

    def __init__(
        self,
        base_url: str,
        *,
        api_key: str | None,
        timeout: Any,
        max_retries: int,
        chunk_size: int,
        concurrency: int,
        transport: Transport,
        retry_backoff: float,
        max_retry_after: float,
        headers: dict | None,
        own_client: bool,
    ) -> None:
        if not isinstance(base_url, (str, httpx.URL)) or not str(base_url):
            raise errors.InvalidInputError("base_url must be a URL such as 'http://127.0.0.1:8000'")
        if transport not in ("binary", "json"):
            raise errors.InvalidInputError(f"transport must be 'binary' or 'json', got {transport!r}")
        if int(chunk_size) < 1:
            raise errors.InvalidInputError("chunk_size must be at least 1")
        if int(concurrency) < 1:
            raise errors.InvalidInputError("concurrency must be at least 1")
        if int(max_retries) < 0:
            raise errors.InvalidInputError("max_retries must be >= 0")
        self.base_url = str(base_url).rstrip("/")
        self.transport = transport
        self.chunk_size = int(chunk_size)
        self.concurrency = int(concurrency)
        self.retry = RetryPolicy(
            max_retries=int(max_retries), backoff=float(retry_backoff), max_retry_after=float(max_retry_after)
        )
        if timeout is NOT_GIVEN:
            # An injected http_client keeps its own timeout unless one is given.
            timeout = DEFAULT_TIMEOUT if own_client else httpx.USE_CLIENT_DEFAULT
        elif isinstance(timeout, (int, float)):
            timeout = httpx.Timeout(float(timeout))
        self._timeout = timeout
        self._headers = {"User-Agent": f"lipsdf-client/{__version__}", **(headers or {})}
        if api_key:
            self._headers["Authorization"] = f"Bearer {api_key}"

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.base_url!r}, transport={self.transport!r})"

    def _url(self, path: str) -> str:
        return self.base_url + path

    def _request_kwargs(self, spec: RequestSpec) -> dict:
        kwargs = spec.send_kwargs()
        kwargs["headers"] = {**self._headers, **(spec.headers or {})}
        kwargs["timeout"] = self._timeout
        return kwargs

    # -- model management

    def _list_models_request(self) -> RequestSpec:
        return RequestSpec("GET", "/v1/models")

    def _get_model_request(self, model_id: str) -> RequestSpec:
        return RequestSpec("GET", f"/v1/models/{_quote(model_id)}")

    def _certificates_request(self, model_id: str) -> RequestSpec:
        return RequestSpec("GET", f"/v1/models/{_quote(model_id)}/certificates")

    def _warm_request(self, model_id: str, wait_s: float) -> RequestSpec:
        wait_s = float(wait_s)
        if not (math.isfinite(wait_s) and wait_s >= 0.0):
            raise ValueError(f"wait_s must be a non-negative number of seconds, got {wait_s!r}")
        return RequestSpec("POST", f"/v1/models/{_quote(model_id)}/warm", params={"wait_s": wait_s})

    def _delete_model_request(self, model_id: str) -> RequestSpec:
        return RequestSpec("DELETE", f"/v1/models/{_quote(model_id)}")

    def _download_bundle_request(self, model_id: str) -> RequestSpec:
        return RequestSpec("GET", f"/v1/models/{_quote(model_id)}/bundle")

    def _upload_bundle_request(self, bundle: Any, model_id: str | None) -> RequestSpec:
        data = {"model_id": model_id} if model_id else None
        files = {"bundle": ("bundle.zip", bundle_upload(bundle), "application/zip")}
        # Uploading the same bundle under the same id again leaves the same
        # store, so a retry is harmless.
        return RequestSpec("POST", "/v1/models", data=data, files=files, idempotent=True)

    @staticmethod
    def _parse_model_list(body: Any) -> list[ModelSummary]:
        entries = body.get("models", []) if isinstance(body, dict) else body
        if not isinstance(entries, list):
            raise errors.UnexpectedResponseError("model listing is not a list")
        return [ModelSummary.from_json(entry) for entry in entries]

    @staticmethod
    def _uploaded_model_id(body: Any, model_id: str | None) -> str:
        if isinstance(body, dict):
            for key in ("id", "model_id"):
                if isinstance(body.get(key), str):
                    return body[key]
            if isinstance(body.get("model"), dict) and isinstance(body["model"].get("id"), str):
                return body["model"]["id"]
        if model_id:
            return model_id
        raise errors.UnexpectedResponseError("upload answer does not name the model's id")

    # -- scenes

    def _list_scenes_request(self) -> RequestSpec:
        return RequestSpec("GET", "/v1/scenes")

    def _get_scene_request(self, scene_id: str) -> RequestSpec:
        return RequestSpec("GET", f"/v1/scenes/{_quote(scene_id)}")

    def _delete_scene_request(self, scene_id: str) -> RequestSpec:
        return RequestSpec("DELETE", f"/v1/scenes/{_quote(scene_id)}")

    def _create_scene_request(self, objects: Any, scene_id: str | None, replace: bool) -> RequestSpec:
        body: dict[str, Any] = {"objects": scene_objects_json(objects)}
        if replace:
            if not scene_id:
                raise errors.InvalidInputError("replace=True needs the scene_id to replace")
            # PUT of the same scene again leaves the same store: safe to retry
            return RequestSpec("PUT", f"/v1/scenes/{_quote(scene_id)}", json=body, idempotent=True)
        if scene_id:
            body["id"] = scene_id
        return RequestSpec("POST", "/v1/scenes", json=body, idempotent=False)

    def _set_poses_request(self, scene_id: str, poses: Any) -> RequestSpec:
        if isinstance(poses, np.ndarray) and poses.ndim == 3:
            poses = list(poses)
        if isinstance(poses, (str, bytes)) or not isinstance(poses, Sequence):
            raise errors.InvalidInputError("poses must be a sequence of poses, one per object")
        body = {"poses": [pose_json(pose, f"poses[{index}]") or np.eye(4).tolist() for index, pose in enumerate(poses)]}
        return RequestSpec("PUT", f"/v1/scenes/{_quote(scene_id)}/poses", json=body, idempotent=True)

    @staticmethod
    def _parse_scene_list(body: Any) -> list[dict]:
        entries = body.get("scenes") if isinstance(body, dict) else None
        if not isinstance(entries, list):
            raise errors.UnexpectedResponseError("scene listing is not a list")
        return entries

    # -- queries

    def _query_plan(self, target_id: str, query: str, rows: np.ndarray, options: dict,
                    scene: bool = False) -> QueryPlan:
        """Split ``rows`` into chunk requests for ``query`` on a model (or a scene); always at least one request."""
        spec = QUERIES[query]
        path = f"/v1/{'scenes' if scene else 'models'}/{_quote(target_id)}/{spec.endpoint}"
        options = {key: value for key, value in options.items() if value is not None}
        binary = self.transport == "binary"
        count = rows.shape[0]
        bounds = list(range(0, count, self.chunk_size)) or [0]
        requests, sizes = [], []
        for start in bounds:
            chunk = rows[start : start + self.chunk_size]
            sizes.append(chunk.shape[0])
            if binary:
                requests.append(
                    RequestSpec(
                        "POST",
                        path,
                        params=options or None,
                        headers={"Content-Type": NPY, "Accept": NPZ},
                        content=encode_npy(chunk),
                    )
                )
            else:
                try:
                    body = json.dumps({**spec.json_body(chunk), **options}, allow_nan=False)
                except ValueError:
                    raise errors.InvalidInputError(
                        "NaN or infinity in the input: JSON cannot carry them (and the server refuses them)"
                    ) from None
                requests.append(
                    RequestSpec("POST", path, headers={"Content-Type": "application/json"}, content=body.encode())
                )
        return QueryPlan(query=query, requests=requests, rows=sizes, binary=binary, scene=scene)

    # -- jobs

    def _fit_request(
        self, mesh: Any, *, file_type: str | None, model_id: str | None, idempotency_key: str | None, options: dict
    ) -> RequestSpec:
        filename, content = mesh_upload(mesh, file_type)
        data: dict[str, str] = {}
        options = {key: value for key, value in options.items() if value is not None}
        if options:
            try:
                data["options"] = json.dumps(options, default=_jsonable)
            except TypeError as exc:
                raise errors.InvalidInputError(f"fit options must be JSON-serialisable: {exc}") from None
        if model_id:
            data["model_id"] = model_id
        key = idempotency_key or str(uuid.uuid4())
        return RequestSpec(
            "POST",
            "/v1/jobs",
            data=data or None,
            files={"mesh": (filename, content, "application/octet-stream")},
            headers={"Idempotency-Key": key},
            # The key makes the server answer a resent upload with the job it
            # already created, so retrying cannot queue a second fit.
            idempotent=True,
        )

    def _get_job_request(self, job_id: str) -> RequestSpec:
        return RequestSpec("GET", f"/v1/jobs/{_quote(job_id)}")

    def _list_jobs_request(self, state: str | None) -> RequestSpec:
        return RequestSpec("GET", "/v1/jobs", params={"state": state} if state else None)

    def _cancel_job_request(self, job_id: str) -> RequestSpec:
        return RequestSpec("DELETE", f"/v1/jobs/{_quote(job_id)}")

    @staticmethod
    def _parse_job(body: Any) -> JobStatus:
        if isinstance(body, dict) and isinstance(body.get("job"), dict):
            body = body["job"]
        if not isinstance(body, dict) or "id" not in body:
            raise errors.UnexpectedResponseError("job answer lacks an id")
        return JobStatus.from_json(body)

    @staticmethod
    def _parse_job_list(body: Any) -> list[JobStatus]:
        entries = body.get("jobs", []) if isinstance(body, dict) else body
        if not isinstance(entries, list):
            raise errors.UnexpectedResponseError("job listing is not a list")
        return [JobStatus.from_json(entry) for entry in entries]


def finished_job_model_id(status: JobStatus) -> str:
    """The model id of a finished job, or the error explaining why there is none."""
    if status.state == "succeeded":
        if not status.model_id:
            raise errors.UnexpectedResponseError(f"job {status.id} succeeded without a model_id")
        return status.model_id
    if status.state == "cancelled":
        raise errors.JobCancelledError(f"job {status.id} was cancelled", job=status)
    reason = status.error or status.message or "no reason given"
    raise errors.JobFailedError(f"job {status.id} failed: {reason}", job=status)
