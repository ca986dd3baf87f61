"""Helpers for the service tests: analytic bundles with exact oracles.

The network of these bundles is an exact sphere SDF built with onnx.helper
(``value = |x| - radius``, ``gradient = x / |x|``), so every query has a
closed-form or densely checkable answer. The detail field is optional.
"""

from __future__ import annotations

import contextlib
import io
import threading
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from lipsdf.service.core.analytic_network import sdf_network  # noqa: F401 - the tests' analytic graphs
from lipsdf.service.core.analytic_network import sphere_network as analytic_sphere_network
from lipsdf.service.core.bundle import write_bundle
from lipsdf.service.core.kernels import MAX_ABS_DPHI, phi

SPHERE_RADIUS = 0.5  # normalised units


def sphere_network(radius: float = SPHERE_RADIUS, slope: float = 1.0) -> bytes:
    """The analytic sphere network (:func:`lipsdf.service.core.analytic_network.sphere_network`) of radius 0.5."""
    return analytic_sphere_network(radius, slope)


def bumpy_detail(count: int = 200, sigma: float = 0.15, amplitude: float = 0.03, seed: int = 0):
    """Centres on the sphere with random signed weights: a field whose local bound matters."""
    rng = np.random.default_rng(seed)
    centers = rng.normal(size=(count, 3))
    centers *= SPHERE_RADIUS / np.linalg.norm(centers, axis=1, keepdims=True)
    weights = rng.uniform(-amplitude, amplitude, size=count)
    return centers.astype(np.float32), weights.astype(np.float32), sigma


def oscillating_detail(count: int = 4000, sigma: float = 0.08, amplitude: float = 2e-3, seed: int = 14):
    """Centres on the sphere whose weights alternate in sign (Wendland C2): the slopes add up, the values cancel.

    A fitted field's weights oscillate like this; the slope bounds of its gradient see none of the
    cancellation, the value bounds of each term on a ball do.
    """
    rng = np.random.default_rng(seed)
    centers = rng.normal(size=(count, 3))
    centers *= SPHERE_RADIUS / np.linalg.norm(centers, axis=1, keepdims=True)
    weights = np.where(np.arange(count) % 2 == 0, amplitude, -amplitude) * rng.uniform(0.5, 1.0, size=count)
    return centers.astype(np.float32), weights.astype(np.float32), sigma


def make_sphere_bundle(
    destination: Path,
    *,
    name: str = "sphere",
    center=(0.0, 0.0, 0.0),
    scale: float = 1.0,
    centers=None,
    weights=None,
    sigma: float = 0.1,
    kernel: str = "quadratic",
    with_bounds: bool = True,
    levels=None,
    network_slope: float = 1.0,
):
    """Write a sphere bundle (world = center + scale * x) and return it as read back.

    ``levels``: optional [(sigma, kernel, count), ...] of a detail field in levels (coarse first; the
    counts split ``centers``); otherwise one level of ``sigma`` and ``kernel``. ``network_slope``: see
    :func:`sphere_network`.
    """
    centers = np.zeros((0, 3), np.float32) if centers is None else np.asarray(centers, np.float32)
    weights = np.zeros(0, np.float32) if weights is None else np.asarray(weights, np.float32)
    levels = [(sigma, kernel, len(weights))] if levels is None else list(levels)
    starts = np.cumsum([0] + [count for _, _, count in levels])
    bound = 1.0 + sum(MAX_ABS_DPHI[k] / s * float(np.abs(weights[a:b]).sum())
                      for (s, k, _), a, b in zip(levels, starts[:-1], starts[1:]))
    sigma, kernel = max(s for s, _, _ in levels), levels[-1][1]
    center = [float(c) for c in center]
    manifest = {
        "name": name,
        "created": "2024-01-01T00:00:00Z",
        "source": {"file_name": "sphere.obj"},
        "normalisation": {"center": center, "scale": float(scale)},
        "network": {"input": "points", "outputs": ["value", "gradient"]},
        "detail": {"kernel": kernel, "sigma_normalised": float(sigma), "sigma_world": float(sigma * scale),
                   "levels": [{"sigma_normalised": float(s), "kernel": k, "count": int(c)} for s, k, c in levels]},
        "lipschitz_bound": bound,
        "quality": {"note": "analytic test bundle"},
    }
    if with_bounds:
        extent = SPHERE_RADIUS * scale
        manifest["bounds_world"] = {"min": [c - extent for c in center], "max": [c + extent for c in center]}
    return write_bundle(destination, manifest, sphere_network(slope=network_slope), centers, weights)


def oracle_field(x, centers=None, weights=None, sigma: float = 0.1, kernel: str = "quadratic", levels=None):
    """F at normalised points from every centre within its support (float64); ``levels`` as in make_sphere_bundle.

    Independent of the engine's lookups: scipy's k-d tree lists every (point, centre) pair closer than the
    level's sigma with its exact distance (phi vanishes beyond), and the sum runs over those pairs.
    """
    x = np.asarray(x, dtype=np.float64)
    value = np.linalg.norm(x, axis=1) - SPHERE_RADIUS
    if centers is None or not len(centers):
        return value
    levels = [(sigma, kernel, len(centers))] if levels is None else list(levels)
    points = cKDTree(x)
    start = 0
    for level_sigma, level_kernel, count in levels:
        level_centers = np.asarray(centers[start:start + count], np.float64)
        level_weights = np.asarray(weights[start:start + count], np.float64)
        pairs = points.sparse_distance_matrix(cKDTree(level_centers), level_sigma, output_type="coo_matrix")
        terms = phi(pairs.data / level_sigma, level_kernel) * level_weights[pairs.col]
        value = value + np.bincount(pairs.row, weights=terms, minlength=len(x))
        start += count
    return value


def level_rows(centers, weights, counts) -> list[np.ndarray]:
    """Each level's (centre, weight) rows in a canonical order: a level is a set, stored in Morton order."""
    rows, start = [], 0
    for count in counts:
        block = np.column_stack([centers[start:start + count], weights[start:start + count]]).astype(np.float64)
        rows.append(block[np.lexsort(block.T[::-1])])
        start += count
    return rows


def ball_samples(centre, radius: float, count: int, rng: np.random.Generator) -> np.ndarray:
    """(count, 3) points uniform in the closed ball B(centre, radius)."""
    directions = rng.normal(size=(count, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    return np.asarray(centre) + directions * radius * rng.uniform(0, 1, size=(count, 1)) ** (1 / 3)


def two_level_detail(seed: int = 0):
    """A coarse level (40 centres, sigma 0.5) on a patch of the sphere under the bumpy fine level.

    Returns centers, weights (coarse first) and levels [(sigma, kernel, count), ...].
    """
    rng = np.random.default_rng(seed + 100)
    coarse = rng.normal(size=(40, 3)) + np.array([3.0, 0.0, 0.0])
    coarse *= SPHERE_RADIUS / np.linalg.norm(coarse, axis=1, keepdims=True)
    coarse_weights = rng.uniform(-0.06, 0.06, size=40)
    fine, fine_weights, fine_sigma = bumpy_detail()
    centers = np.concatenate([coarse, fine]).astype(np.float32)
    weights = np.concatenate([coarse_weights, fine_weights]).astype(np.float32)
    return centers, weights, [(0.5, "wendland-c2", 40), (fine_sigma, "wendland-c2", len(fine))]


def free_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@contextlib.contextmanager
def running_server(app):
    """Serve ``app`` with uvicorn in a thread on a free localhost port; yield the base URL."""
    import uvicorn

    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            raise RuntimeError("uvicorn did not start")
        time.sleep(0.02)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout=10)


def npy_bytes(array) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, np.asarray(array), allow_pickle=False)
    return buffer.getvalue()


def read_npz(data: bytes) -> dict:
    with np.load(io.BytesIO(data), allow_pickle=False) as archive:
        return {name: archive[name] for name in archive.files}


BUMPY_KINDS = ("quadratic", "wendland-c2", "two levels")


def bumpy_model(kind: str, directory, executor, center, scale, **engine_options):
    """A sphere with a random signed detail field (one level of ``kind``'s kernel, or two levels): (model, oracle).

    ``oracle(points_world)`` is the exact F in world units.
    """
    from lipsdf.service.core.engine import EngineConfig, SdfModel

    if kind == "two levels":
        centers, weights, levels = two_level_detail()
    else:
        centers, weights, sigma = bumpy_detail()
        levels = [(sigma, kind, len(weights))]
    bundle = make_sphere_bundle(directory / "bumpy", center=center, scale=scale,
                                centers=centers, weights=weights, levels=levels)
    model = SdfModel(bundle, executor, EngineConfig(chunk_points=128, **engine_options))

    def oracle(points_world):
        x = (np.asarray(points_world) - center) / scale
        return scale * oracle_field(x, centers, weights, levels=levels)

    return model, oracle
