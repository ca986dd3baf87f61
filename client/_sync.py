"""The blocking client: :class:`Client`, :class:`Model` and :class:`Job`."""

from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from . import _base, errors
from ._base import (
    DEFAULT_CHUNK_SIZE,
    DEFAULT_MAX_RETRIES,
    NOT_GIVEN,
    BaseClient,
    QueryPlan,
    RequestSpec,
    Transport,
)
from .models import (Clearance, ClosestPoints, Collision, Gradient, ModelSummary, RayHits, Sweep, _JobBase,
                     _ModelBase, _SceneBase)

# Indirection so that tests can observe backoff without waiting.
_sleep = time.sleep


class Client(BaseClient):
    """Blocking client of a lipsdf service. Safe to share between threads.

    Parameters
    ----------
    base_url : str
      The service, e.g. ``"http://127.0.0.1:8000"``.
    api_key : str, optional
      Sent as ``Authorization: Bearer <api_key>``.
    timeout : float or httpx.Timeout or None
      Per request; None disables it. Default 60 s (10 s to connect), or the
      injected ``http_client``'s own.
    max_retries : int
      Retries after a connection error, 429 or 503 (idempotent requests only).
    chunk_size : int
      Most rows (points, rays, spheres) per query request; bigger batches are
      split and reassembled in order.
    concurrency : int
      Chunk requests of one query in flight at once.
    transport : "binary" or "json"
      Wire format of queries: .npy/.npz (default) or JSON.
    retry_backoff : float
      First backoff in seconds; doubles per retry (with jitter).
    max_retry_after : float
      Longest Retry-After (seconds) the client waits for before giving up.
    headers : dict, optional
      Extra headers for every request.
    http_client : httpx.Client, optional
      Send through this client (its transport, proxies, TLS settings). It is
      not closed by :meth:`close`.
    """

    def __init__(
        self,
        base_url: str,
        *,
        api_key: str | None = None,
        timeout: Any = NOT_GIVEN,
        max_retries: int = DEFAULT_MAX_RETRIES,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        concurrency: int = 1,
        transport: Transport = "binary",
        retry_backoff: float = 0.5,
        max_retry_after: float = 60.0,
        headers: dict | None = None,
        http_client: httpx.Client | None = None,
    ) -> None:
        super().__init__(
            base_url,
            api_key=api_key,
            timeout=timeout,
            max_retries=max_retries,
            chunk_size=chunk_size,
            concurrency=concurrency,
            transport=transport,
            retry_backoff=retry_backoff,
            max_retry_after=max_retry_after,
            headers=headers,
            own_client=http_client is None,
        )
        self._owns_http = http_client is None
        self._http = http_client or httpx.Client(limits=httpx.Limits(max_connections=max(10, self.concurrency)))

    def close(self) -> None:
        """Close the connection pool (not an injected ``http_client``)."""
        if self._owns_http:
            self._http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc_info: Any) -> None:
        self.close()

    # -- transport

    def _send(self, spec: RequestSpec) -> httpx.Response:
        url = self._url(spec.path)
        kwargs = self._request_kwargs(spec)
        attempt = 0
        while True:
            try:
                response = self._http.request(spec.method, url, **kwargs)
            except _base.HTTPX_ERRORS as exc:
                error, retriable = _base.error_from_exception(exc, spec, url)
                delay = self.retry.delay(attempt) if retriable else None
                if delay is None:
                    raise error from None
            else:
                if response.is_success:
                    return response
                error = _base.error_from_response(response)
                delay = _base.retry_delay_for_status(self.retry, spec, attempt, error)
                if delay is None:
                    raise error
            _sleep(delay)
            attempt += 1

    def _json(self, spec: RequestSpec) -> Any:
        return _base.decode_json(self._send(spec))

    def _run_query(self, plan: QueryPlan) -> Any:
        def run(index: int) -> dict[str, np.ndarray]:
            return plan.decode(index, self._send(plan.requests[index]))

        indices = range(len(plan.requests))
        if self.concurrency == 1 or len(plan.requests) == 1:
            return plan.combine([run(i) for i in indices])
        with ThreadPoolExecutor(max_workers=min(self.concurrency, len(plan.requests))) as pool:
            futures = [pool.submit(run, i) for i in indices]
            try:
                parts = [future.result() for future in futures]
            except BaseException:
                for future in futures:
                    future.cancel()
                raise
        return plan.combine(parts)

    # -- models

    def models(self) -> list[ModelSummary]:
        """Every model in the store, as listed by the server."""
        return self._parse_model_list(self._json(self._list_models_request()))

    def model(self, model_id: str) -> Model:
        """The model ``model_id`` with its manifest; raises NotFoundError if there is none."""
        return Model(self, model_id, self._json(self._get_model_request(model_id)))

    def upload_bundle(self, bundle: str | os.PathLike | bytes, *, model_id: str | None = None) -> Model:
        """Upload a bundle (a directory, a .zip file or zip bytes) and return its model.

        ``model_id`` defaults, on the server, to the bundle's name. An existing
        model of that id is replaced as a whole.
        """
        body = self._json(self._upload_bundle_request(bundle, model_id))
        return self.model(self._uploaded_model_id(body, model_id))

    # -- scenes

    def scenes(self) -> list[Scene]:
        """Every scene in the store, with its objects and poses."""
        body = self._json(self._list_scenes_request())
        return [Scene(self, entry) for entry in self._parse_scene_list(body)]

    def scene(self, scene_id: str) -> Scene:
        """The scene ``scene_id``; raises NotFoundError if there is none."""
        return Scene(self, self._json(self._get_scene_request(scene_id)))

    def create_scene(self, objects: Any, *, scene_id: str | None = None, replace: bool = False) -> Scene:
        """Create a scene of stored models at poses.

        Parameters
        ----------
        objects : sequence
          One entry per object: a model (its id or a model object), a
          ``(model, pose)`` pair or ``{"model": ..., "pose": ...}``. A pose is a
          (4, 4) model-to-world rigid transform, a ``(translation,
          quaternion [w, x, y, z])`` pair, or None (identity).
        scene_id : str, optional
          The server generates one when not given.
        replace : bool
          Replace a scene of that id (``PUT``) instead of failing with
          ConflictError (409).

        Raises
        ------
        NotFoundError
          An object names no stored model.
        InvalidInputError
          A pose is not rigid, a quaternion not a unit one.
        """
        return Scene(self, self._json(self._create_scene_request(objects, scene_id, replace)))


    # -- jobs

    def fit(
        self,
        mesh: Any,
        *,
        model_id: str | None = None,
        file_type: str | None = None,
        idempotency_key: str | None = None,
        **options: Any,
    ) -> Job:
        """Submit a fit job for ``mesh`` and return it (queued; see :meth:`Job.wait`).

        Parameters
        ----------
        mesh : path, bytes or trimesh.Trimesh
          The mesh file, its bytes (``file_type`` required) or a trimesh object
          (sent as PLY).
        model_id : str, optional
          Id of the model to create (the server picks one otherwise).
        file_type : str, optional
          Mesh format when ``mesh`` is bytes ("obj", "stl", "ply", ...).
        idempotency_key : str, optional
          Dedupes resubmissions; a fresh random key is used per call by default,
          so a retried upload never queues a second job.
        **options
          ``lipsdf fit`` options: preset, centers, epochs, kernel,
          support_scale, prune, refine_rounds, refine_target, refine_cap, zero_set_rounds, coarse_levels, coarse_level_ratio,
          fine_neighbours, neighbour_budget, solver_regularisation,
          detail_encoding,
          region_box, seed (validated by the server).
        """
        spec = self._fit_request(
            mesh, file_type=file_type, model_id=model_id, idempotency_key=idempotency_key, options=options
        )
        return Job(self, self._parse_job(self._json(spec)))

    def job(self, job_id: str) -> Job:
        """The job ``job_id``."""
        return Job(self, self._parse_job(self._json(self._get_job_request(job_id))))

    def jobs(self, state: str | None = None) -> list[Job]:
        """Jobs, newest first, optionally only those in ``state``."""
        body = self._json(self._list_jobs_request(state))
        return [Job(self, status) for status in self._parse_job_list(body)]


class _Queries:
    """The queries models and scenes share. Array-likes in, world units.

    On a scene each answer is the union's (the least F over its objects,
    the nearest hit, free of every object) and its result type is the
    model's plus ``object``, the index of the object that gives the answer
    (:class:`~lipsdf.SceneDistance`, :class:`~lipsdf.SceneGradient`, ...).
    """

    def _query(self, query: str, rows: np.ndarray, **options: Any) -> Any:
        raise NotImplementedError

    def value(self, points: Any) -> np.ndarray:
        """Signed distance F.

        Parameters
        ----------
        points : (n, 3) float

        Returns
        -------
        distance : (n,) float64
          Negative inside.
        """
        return self._query("value", _base.as_rows(points, 3, "points"))

    def gradient(self, points: Any) -> Gradient:
        """F and its gradient.

        Parameters
        ----------
        points : (n, 3) float

        Returns
        -------
        Gradient
          ``distance`` (n,) float64 and ``gradient`` (n, 3) float64.
        """
        return self._query("gradient", _base.as_rows(points, 3, "points"))

    def closest_point(
        self, points: Any, *, max_iterations: int | None = None, tolerance: float | None = None
    ) -> ClosestPoints:
        """Closest points on the surface (F = 0).

        Parameters
        ----------
        points : (n, 3) float
        max_iterations : int, optional
        tolerance : float, optional
          World units; server defaults when not given.

        Returns
        -------
        ClosestPoints
          ``points`` (n, 3) float64, ``distance`` (n,) float64 (F at the query
          point) and ``converged`` (n,) bool.
        """
        return self._query(
            "closest_point",
            _base.as_rows(points, 3, "points"),
            max_iterations=max_iterations,
            tolerance=tolerance,
        )

    def raycast(self, origins: Any, directions: Any, *, max_distance: float | None = None) -> RayHits:
        """First hit of each ray with the surface.

        Parameters
        ----------
        origins : (n, 3) float
        directions : (n, 3) float
          Any non-zero length (the server normalises them).
        max_distance : float, optional
          Rays longer than this miss.

        Returns
        -------
        RayHits
          ``hit`` (n,) bool, ``t`` (n,) float64, ``points`` and ``normals``
          (n, 3) float64; NaN for misses.
        """
        return self._query("raycast", _base.ray_rows(origins, directions), max_distance=max_distance)

    def clearance(self, centers: Any, radii: Any) -> Clearance:
        """Clearance of spheres, for collision checks.

        Parameters
        ----------
        centers : (n, 3) float
        radii : (n,) float or float
          One radius per sphere, or one for all (>= 0).

        Returns
        -------
        Clearance
          ``clearance`` (n,) float64 = F(centre) - radius and
          ``certified_free`` (n,) bool, true only where the sphere provably
          does not touch the model.
        """
        return self._query("clearance", _base.sphere_rows(centers, radii))

    def collision(self, centers: Any, radii: Any) -> Collision:
        """Certified collision flags of spheres, without the exact clearance (faster for planners).

        The flags are those of :meth:`clearance`; spheres in space the model's
        zero-set cover proves empty are settled without evaluating the network.

        Parameters
        ----------
        centers : (n, 3) float
        radii : (n,) float or float

        Returns
        -------
        Collision
          ``certified_free`` (n,) bool and ``margin`` (n,) float64 >= 0, a
          certified lower bound on the gap to the surface where free.
        """
        return self._query("collision", _base.sphere_rows(centers, radii))

    def sweep(self, starts: Any, ends: Any, radii: Any) -> Sweep:
        """Spheres moving in straight lines: proven free over the whole motion, or where they may touch.

        Checking only the configurations at both ends misses an obstacle the
        motion passes through; a sweep proves the motion itself.

        Parameters
        ----------
        starts, ends : (n, 3) float
        radii : (n,) float or float

        Returns
        -------
        Sweep
          ``certified_free`` (n,) bool, ``t_contact`` (n,) float64 (NaN where
          free) and ``clearance`` (n,) float64 (a certified lower bound where
          free, NaN elsewhere).
        """
        return self._query("sweep", _base.segment_rows(starts, ends, radii))


class Model(_ModelBase, _Queries):
    """A fitted model on the server. Queries take array-likes in world units.

    Attributes
    ----------
    id : str
    info : dict
      The bundle's manifest (normalisation, sigma, Lipschitz bound K, quality, ...).
    """

    _client: Client

    def _query(self, query: str, rows: np.ndarray, **options: Any) -> Any:
        return self._client._run_query(self._client._query_plan(self.id, query, rows, options))

    def download_bundle(self, path: str | os.PathLike) -> Path:
        """Save the model's bundle: a ``.zip`` path gets the archive, any other path the bundle directory."""
        response = self._client._send(self._client._download_bundle_request(self.id))
        return _base.save_bundle(response.content, path)

    def certificates(self) -> dict:
        """Whether the server (the replica that answers) holds the model loaded, with its certificates built.

        Returns ``{"model", "loaded", "ready", "certificates": {"zero_set_cover": {"state", ...},
        "far_field_bound": {...}, "far_field": {...}, "far_field_shortcut": {...},
        "contact_witnesses": {...}}}``; states are ``not started``, ``building``, ``ready``, ``failed``
        (``disabled`` for a cover the server does not use). Loads and builds nothing.
        """
        return self._client._json(self._client._certificates_request(self.id))

    def warm(self, wait_s: float = 0.0) -> dict:
        """Load the model on the server and start building its certificates; wait up to ``wait_s`` seconds.

        Queries never wait for a build (they run the slower reference path until it is ready): warm a
        model after uploading it so the first queries are fast. Keep ``wait_s`` below the client's
        timeout. Returns what :meth:`certificates` returns.
        """
        return self._client._json(self._client._warm_request(self.id, wait_s))

    def delete(self) -> None:
        """Delete the model from the store."""
        self._client._send(self._client._delete_model_request(self.id))

    def refresh(self) -> Model:
        """Fetch the manifest again (after the model was replaced); returns self."""
        self.info = self._client._json(self._client._get_model_request(self.id))
        return self


class Scene(_SceneBase, _Queries):
    """Stored models at poses, queried as one field: ``F_scene(x) = min_k F_k(T_k^-1 x)``.

    Attributes
    ----------
    id : str
    info : dict
      The server's description: objects (model and pose), version, ``available``
      (false while one of its models is missing: queries then raise
      ConflictError) and ``missing_models``.
    models : list of str
    poses : (k, 4, 4) float64
    """

    _client: Client

    def _query(self, query: str, rows: np.ndarray, **options: Any) -> Any:
        return self._client._run_query(self._client._query_plan(self.id, query, rows, options, scene=True))

    def set_poses(self, poses: Any) -> Scene:
        """Move the objects: one pose per object, in the scene's order (nothing is reloaded); returns self.

        Parameters
        ----------
        poses : sequence or (k, 4, 4) array
          Each a (4, 4) rigid transform or a ``(translation, quaternion)`` pair.
        """
        self._client._send(self._client._set_poses_request(self.id, poses))
        return self.refresh()

    def refresh(self) -> Scene:
        """Fetch the scene's description again; returns self."""
        self.info = self._client._json(self._client._get_scene_request(self.id))
        return self

    def delete(self) -> None:
        """Delete the scene (its models stay)."""
        self._client._send(self._client._delete_scene_request(self.id))


class Job(_JobBase):
    """A fit job. Fields mirror the last :class:`~lipsdf.models.JobStatus` seen (``job.status``)."""

    _client: Client

    def refresh(self) -> Job:
        """Fetch the job's current state; returns self."""
        self.status = self._client._parse_job(self._client._json(self._client._get_job_request(self.id)))
        return self

    def cancel(self) -> Job:
        """Cancel the job (a queued job never starts, a running one stops); returns self."""
        body = self._client._json(self._client._cancel_job_request(self.id))
        if isinstance(body, dict) and "id" in body:
            self.status = self._client._parse_job(body)
        else:
            self.refresh()
        return self

    def wait(self, timeout: float | None = None, progress: bool = True, poll_interval: float = 1.0) -> Model:
        """Block until the job ends and return its model.

        Parameters
        ----------
        timeout : float, optional
          Seconds; raises :class:`~lipsdf.errors.TimeoutError` when reached
          (the job keeps running on the server).
        progress : bool
          Show a progress bar with the stage and the fraction done on stderr.
        poll_interval : float
          Seconds between polls.

        Raises
        ------
        JobFailedError
          With the job's error.
        JobCancelledError
        """
        deadline = None if timeout is None else time.monotonic() + timeout
        display = _base.ProgressDisplay(progress, f"job {self.id}")
        try:
            display.update(self.status)
            while not self.done:
                if deadline is not None and time.monotonic() >= deadline:
                    raise errors.TimeoutError(f"job {self.id} still {self.state} after {timeout} s")
                pause = poll_interval if deadline is None else max(0.0, min(poll_interval, deadline - time.monotonic()))
                _sleep(pause)
                self.refresh()
                display.update(self.status)
        finally:
            display.close()
        return self._client.model(_base.finished_job_model_id(self.status))


__all__ = ["Client", "Model", "Job", "Scene"]
