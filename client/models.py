"""Result and status types shared by the sync and async clients.

Every array is a numpy array: float64 for lengths and coordinates (world
units of the model's mesh), bool for flags. ``n`` is the number of query
points, rays or spheres.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

TERMINAL_JOB_STATES = frozenset({"succeeded", "failed", "cancelled"})


class Gradient(NamedTuple):
    """Result of ``Model.gradient``; unpacks as ``distance, gradient = ...``.

    Attributes
    ----------
    distance : (n,) float64
      F at each point (negative inside).
    gradient : (n, 3) float64
      grad F at each point (unit-free, near unit length away from the detail field).
    """

    distance: np.ndarray
    gradient: np.ndarray


class ClosestPoints(NamedTuple):
    """Result of ``Model.closest_point``; unpacks as ``points, distance, converged = ...``.

    Attributes
    ----------
    points : (n, 3) float64
      Closest point on the zero set of F for each query point.
    distance : (n,) float64
      F at the query point.
    converged : (n,) bool
      False where the projection did not reach the tolerance.
    """

    points: np.ndarray
    distance: np.ndarray
    converged: np.ndarray


class Clearance(NamedTuple):
    """Result of ``Model.clearance``; unpacks as ``clearance, certified_free = ...``.

    Attributes
    ----------
    clearance : (n,) float64
      F(centre) - radius: negative means the sphere reaches into the model.
    certified_free : (n,) bool
      True only where the server proved the sphere does not touch the model.
    """

    clearance: np.ndarray
    certified_free: np.ndarray


class Collision(NamedTuple):
    """Result of ``Model.collision``; unpacks as ``certified_free, margin = ...``.

    Attributes
    ----------
    certified_free : (n,) bool
      True only where the server proved the sphere does not touch the model.
    margin : (n,) float64
      World units, >= 0: where ``certified_free``, a certified lower bound on
      the gap between the sphere and the surface (a planner may move the
      sphere that far without a new check); 0 elsewhere.
    """

    certified_free: np.ndarray
    margin: np.ndarray


class Sweep(NamedTuple):
    """Result of ``Model.sweep``; unpacks as ``certified_free, t_contact, clearance = ...``.

    Attributes
    ----------
    certified_free : (n,) bool
      True only where the server proved that no sphere along the whole segment touches the model.
    t_contact : (n,) float64
      Where not free, the first parameter in [0, 1] (0 at the start) from which the sphere may touch;
      NaN where free.
    clearance : (n,) float64
      Where free, a certified lower bound on the smallest gap between the moving sphere and the
      surface (world units); NaN elsewhere.
    """

    certified_free: np.ndarray
    t_contact: np.ndarray
    clearance: np.ndarray


@dataclass(frozen=True)
class RayHits:
    """First hits of a batch of rays (``Model.raycast``).

    Attributes
    ----------
    hit : (n,) bool
    t : (n,) float64
      Distance along the normalised direction to the hit; NaN for a miss.
    points : (n, 3) float64
      Hit points; NaN rows for misses.
    normals : (n, 3) float64
      Unit surface normals at the hits; NaN rows for misses.
    """

    hit: np.ndarray
    t: np.ndarray
    points: np.ndarray
    normals: np.ndarray

    def __len__(self) -> int:
        return int(self.hit.shape[0])


class SceneDistance(NamedTuple):
    """Result of ``Scene.value``; unpacks as ``distance, object = ...``.

    Attributes
    ----------
    distance : (n,) float64
      F of the scene (the least over its objects), negative inside.
    object : (n,) int64
      Index of the object that gives it.
    """

    distance: np.ndarray
    object: np.ndarray


class SceneGradient(NamedTuple):
    """Result of ``Scene.gradient``: :class:`Gradient` plus ``object`` (the object whose gradient it is)."""

    distance: np.ndarray
    gradient: np.ndarray
    object: np.ndarray


class SceneClosestPoints(NamedTuple):
    """Result of ``Scene.closest_point``: :class:`ClosestPoints` plus ``object`` (the object projected onto)."""

    points: np.ndarray
    distance: np.ndarray
    converged: np.ndarray
    object: np.ndarray


class SceneClearance(NamedTuple):
    """Result of ``Scene.clearance``: :class:`Clearance` (free of every object) plus ``object`` (the nearest)."""

    clearance: np.ndarray
    certified_free: np.ndarray
    object: np.ndarray


class SceneCollision(NamedTuple):
    """Result of ``Scene.collision``: :class:`Collision` plus ``object`` (-1 where free, else an object it may
    touch)."""

    certified_free: np.ndarray
    margin: np.ndarray
    object: np.ndarray


class SceneSweep(NamedTuple):
    """Result of ``Scene.sweep``: :class:`Sweep` plus ``object`` (of the first contact; -1 where free)."""

    certified_free: np.ndarray
    t_contact: np.ndarray
    clearance: np.ndarray
    object: np.ndarray


@dataclass(frozen=True)
class SceneRayHits(RayHits):
    """Result of ``Scene.raycast``: :class:`RayHits` plus ``object`` (-1 for a miss)."""

    object: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))


@dataclass(frozen=True)
class ModelSummary:
    """One entry of ``client.models()``; pass ``.id`` to ``client.model`` to query it.

    Attributes
    ----------
    id : str
    name : str
    created : str or None
      As the server sent it.
    raw : dict
      The full listing entry (bounds, sigma, K, sizes, quality summary).
    """

    id: str
    name: str
    created: Any
    raw: dict = field(repr=False)

    @classmethod
    def from_json(cls, entry: dict) -> ModelSummary:
        model_id = str(entry.get("id", entry.get("name", "")))
        return cls(id=model_id, name=str(entry.get("name", model_id)), created=entry.get("created"), raw=entry)


def _error_text(error: Any) -> str | None:
    if error is None or error == "":
        return None
    if isinstance(error, dict):
        return str(error.get("message") or error.get("code") or error)
    return str(error)


@dataclass(frozen=True)
class JobStatus:
    """A fit job as last reported by the server.

    Attributes
    ----------
    id : str
    state : str
      "queued", "running", "succeeded", "failed" or "cancelled".
    stage : str or None
      Pipeline stage ("sampling", "training", ...).
    progress : float
      Overall fraction done, 0..1.
    message : str or None
    model_id : str or None
      The model the job writes (queryable once ``state == "succeeded"``).
    error : str or None
      Why the job failed.
    created, started, finished
      Timestamps as the server sent them (None until reached).
    raw : dict
      The server's full job object.
    """

    id: str
    state: str
    stage: str | None
    progress: float
    message: str | None
    model_id: str | None
    error: str | None
    created: Any
    started: Any
    finished: Any
    raw: dict = field(repr=False)

    @classmethod
    def from_json(cls, body: dict) -> JobStatus:
        progress = body.get("progress")
        return cls(
            id=str(body["id"]),
            state=str(body.get("state", "")),
            stage=body.get("stage"),
            progress=float(progress) if isinstance(progress, (int, float)) else 0.0,
            message=body.get("message"),
            model_id=body.get("model_id"),
            error=_error_text(body.get("error")),
            created=body.get("created"),
            started=body.get("started"),
            finished=body.get("finished"),
            raw=body,
        )

    @property
    def done(self) -> bool:
        """True once the job succeeded, failed or was cancelled."""
        return self.state in TERMINAL_JOB_STATES


class _ModelBase:
    """What sync and async models share: identity and manifest."""

    def __init__(self, client: Any, model_id: str, info: dict) -> None:
        self._client = client
        self.id = model_id
        self.info = info

    @property
    def name(self) -> str:
        return str(self.info.get("name", self.id))

    @property
    def lipschitz_bound(self) -> float | None:
        """The certified bound K on |grad F|, from the manifest."""
        bound = self.info.get("lipschitz_bound")
        return float(bound) if bound is not None else None

    def __repr__(self) -> str:
        return f"{type(self).__name__}(id={self.id!r})"


class _SceneBase:
    """What sync and async scenes share: identity and the last seen description."""

    def __init__(self, client: Any, info: dict) -> None:
        self._client = client
        self.info = info

    @property
    def id(self) -> str:
        return str(self.info["id"])

    @property
    def models(self) -> list[str]:
        """The model id of each object, in the scene's order."""
        return [entry["model"] for entry in self.info.get("objects", [])]

    @property
    def poses(self) -> np.ndarray:
        """(k, 4, 4) float64: each object's model-to-world transform, as last seen."""
        return np.array([entry["pose"]["matrix"] for entry in self.info.get("objects", [])], dtype=np.float64)

    @property
    def version(self) -> int:
        return int(self.info.get("version", 0))

    def __repr__(self) -> str:
        return f"{type(self).__name__}(id={self.id!r}, objects={len(self.models)})"


class _JobBase:
    """What sync and async jobs share: the last seen status and its fields."""

    def __init__(self, client: Any, status: JobStatus) -> None:
        self._client = client
        self.status = status

    id = property(lambda self: self.status.id)
    state = property(lambda self: self.status.state)
    stage = property(lambda self: self.status.stage)
    progress = property(lambda self: self.status.progress)
    message = property(lambda self: self.status.message)
    model_id = property(lambda self: self.status.model_id)
    error = property(lambda self: self.status.error)
    done = property(lambda self: self.status.done)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(id={self.id!r}, state={self.state!r}, progress={self.progress:.2f})"
