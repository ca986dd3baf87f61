"""An in-memory stand-in for the lipsdf HTTP API, for client tests without a server.

:class:`FakeService` is an ``httpx.MockTransport`` handler that answers the
query endpoints of issue 3 for an analytic sphere SDF ``F(x) = |x| - radius``
(JSON and binary, like the real service), the model and bundle endpoints and
the jobs endpoints of issue 4 from a scripted sequence of job states. It
records every request, and ``fail_next`` queues failures (responses or
exceptions) served before normal handling, to exercise retries.
"""

from __future__ import annotations

import email.parser
import email.policy
import io
import json
import threading
import zipfile
from collections import deque
from dataclasses import dataclass, field
from urllib.parse import unquote

import httpx
import numpy as np

NPY = "application/x-npy"
NPZ = "application/x-npz"
SPHERE_RADIUS = 0.5
MODEL_ID = "sphere"
MANIFEST = {
    "format_version": 1,
    "name": MODEL_ID,
    "normalisation": {"center": [0.0, 0.0, 0.0], "scale": 1.0},
    "lipschitz_bound": 1.0,
    "detail": {"kernel": "wendland_c2", "sigma_normalised": 0.05, "count": 0},
}


def sphere_outputs(query: str, rows: np.ndarray, options: dict) -> dict[str, np.ndarray]:
    """Exact answers of every query for the sphere of radius SPHERE_RADIUS at the origin."""
    rows = rows.astype(np.float64)
    if query == "raycast":
        origins, directions = rows[:, :3], rows[:, 3:]
        directions = directions / np.linalg.norm(directions, axis=1, keepdims=True)
        b = np.einsum("ij,ij->i", origins, directions)
        c = np.einsum("ij,ij->i", origins, origins) - SPHERE_RADIUS**2
        disc = b * b - c
        root = np.sqrt(np.maximum(disc, 0.0))
        t = np.where(c > 0, -b - root, -b + root)
        hit = (disc >= 0) & (t >= 0)
        if options.get("max_distance") is not None:
            hit &= t <= float(options["max_distance"])
        t = np.where(hit, t, np.nan)
        points = origins + t[:, None] * directions
        normals = points / SPHERE_RADIUS
        return {"hit": hit, "t": t, "points": points, "normals": normals}
    centers = rows[:, :3]
    norm = np.linalg.norm(centers, axis=1)
    distance = norm - SPHERE_RADIUS
    gradient = centers / norm[:, None]
    if query == "value":
        return {"distance": distance}
    if query == "gradient":
        return {"distance": distance, "gradient": gradient}
    if query == "closest-point":
        return {
            "points": SPHERE_RADIUS * gradient,
            "distance": distance,
            "converged": np.ones(len(rows), dtype=bool),
        }
    clearance = distance - rows[:, 3]
    return {"clearance": clearance, "certified_free": clearance > 0}


def _json_value(array: np.ndarray) -> list:
    if array.dtype == bool:
        return array.tolist()
    if array.ndim == 2:
        return [None if np.isnan(row).any() else row.tolist() for row in array]
    return [None if np.isnan(v) else float(v) for v in array]


def parse_multipart(request: httpx.Request) -> tuple[dict[str, str], dict[str, tuple[str, bytes]]]:
    """(form fields, {name: (file name, bytes)}) of a multipart request."""
    head = f"Content-Type: {request.headers['content-type']}\r\n\r\n".encode()
    message = email.parser.BytesParser(policy=email.policy.HTTP).parsebytes(head + request.content)
    fields, files = {}, {}
    for part in message.iter_parts():
        name = part.get_param("name", header="content-disposition")
        filename = part.get_filename()
        payload = part.get_payload(decode=True)
        if filename is None:
            fields[name] = payload.decode()
        else:
            files[name] = (filename, payload)
    return fields, files


def error(status: int, code: str, message: str, headers: dict | None = None) -> httpx.Response:
    return httpx.Response(status, json={"error": {"code": code, "message": message}}, headers=headers)


def job_json(job_id: str, state: str, progress: float, stage: str | None = None, **extra) -> dict:
    body = {
        "id": job_id,
        "state": state,
        "stage": stage,
        "progress": progress,
        "message": None,
        "model_id": None,
        "error": None,
        "created": "2026-01-01T00:00:00Z",
        "started": None,
        "finished": None,
    }
    body.update(extra)
    return body


@dataclass
class FakeService:
    """httpx.MockTransport handler; see the module docstring."""

    job_states: list[dict] = field(default_factory=list)
    requests: list[httpx.Request] = field(default_factory=list)
    failures: deque = field(default_factory=deque)
    bundles: dict[str, bytes] = field(default_factory=dict)
    job_created: dict | None = None

    def __post_init__(self) -> None:
        self._lock = threading.Lock()

    def fail_next(self, *outcomes) -> None:
        """Serve these (httpx.Response or exception instances) before answering normally."""
        self.failures.extend(outcomes)

    def transport(self) -> httpx.MockTransport:
        return httpx.MockTransport(self)

    def paths(self) -> list[str]:
        return [f"{r.method} {r.url.path}" for r in self.requests]

    def __call__(self, request: httpx.Request) -> httpx.Response:
        request.read()
        with self._lock:
            self.requests.append(request)
            outcome = self.failures.popleft() if self.failures else None
        if isinstance(outcome, Exception):
            raise outcome
        if outcome is not None:
            return outcome
        return self._answer(request)

    def _answer(self, request: httpx.Request) -> httpx.Response:
        parts = [unquote(p) for p in request.url.path.strip("/").split("/")]
        method = request.method
        if parts[:2] == ["v1", "models"]:
            if len(parts) == 2 and method == "GET":
                return httpx.Response(200, json=[{"id": MODEL_ID, "name": MODEL_ID, "created": "2026-01-01"}])
            if len(parts) == 2 and method == "POST":
                fields, files = parse_multipart(request)
                model_id = fields.get("model_id", MODEL_ID)
                self.bundles[model_id] = files["bundle"][1]
                return httpx.Response(201, json={"id": model_id, "name": model_id})
            if parts[2] not in (MODEL_ID, *self.bundles):
                return error(404, "not_found", f"no model {parts[2]!r}")
            if len(parts) == 3 and method == "GET":
                return httpx.Response(200, json=MANIFEST)
            if len(parts) == 3 and method == "DELETE":
                return httpx.Response(204)
            if parts[3] == "bundle":
                return httpx.Response(200, content=self._bundle_zip(), headers={"Content-Type": "application/zip"})
            return self._query(parts[3], request)
        if parts[:2] == ["v1", "jobs"]:
            return self._jobs(parts, request)
        return error(404, "not_found", "no such route")

    def _bundle_zip(self) -> bytes:
        buffer = io.BytesIO()
        with zipfile.ZipFile(buffer, "w") as archive:
            archive.writestr("manifest.json", json.dumps(MANIFEST))
            archive.writestr("network.onnx", b"onnx")
            archive.writestr("detail.npz", b"npz")
        return buffer.getvalue()

    def _query(self, query: str, request: httpx.Request) -> httpx.Response:
        binary = request.headers.get("content-type") == NPY
        if binary:
            rows = np.load(io.BytesIO(request.content), allow_pickle=False)
            options = {k: float(v) for k, v in request.url.params.items()}
        else:
            body = json.loads(request.content)
            if query == "raycast":
                rows = np.hstack([np.asarray(body["origins"], float).reshape(-1, 3),
                                  np.asarray(body["directions"], float).reshape(-1, 3)])
            else:
                key = "spheres" if query == "clearance" else "points"
                rows = np.asarray(body[key], float).reshape(-1, 4 if query == "clearance" else 3)
            options = {k: v for k, v in body.items() if k in {"max_distance", "max_iterations", "tolerance"}}
        outputs = sphere_outputs(query, rows, options)
        if request.headers.get("accept") == NPZ:
            buffer = io.BytesIO()
            np.savez(buffer, **outputs)
            return httpx.Response(200, content=buffer.getvalue(), headers={"Content-Type": NPZ})
        return httpx.Response(200, json={name: _json_value(value) for name, value in outputs.items()})

    def _jobs(self, parts: list[str], request: httpx.Request) -> httpx.Response:
        if len(parts) == 2 and request.method == "POST":
            fields, files = parse_multipart(request)
            self.job_created = {"fields": fields, "files": files, "headers": dict(request.headers)}
            return httpx.Response(202, json=job_json("job-1", "queued", 0.0), headers={"Location": "/v1/jobs/job-1"})
        if len(parts) == 2:
            return httpx.Response(200, json={"jobs": [job_json("job-1", "queued", 0.0)]})
        if request.method == "DELETE":
            return httpx.Response(200, json=job_json(parts[2], "cancelled", 0.1))
        with self._lock:
            state = self.job_states.pop(0) if len(self.job_states) > 1 else self.job_states[0]
        return httpx.Response(200, json=state)
