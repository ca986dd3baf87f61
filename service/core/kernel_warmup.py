"""Compile the engine's numba kernels before the first request needs them.

The detail field, the certificates and the marchers are numba functions compiled on first call (and cached on
disk under ``NUMBA_CACHE_DIR`` where it is writable). With an empty cache, as in a fresh container, the first
queries of a server compiled them while holding the interpreter: on spot's ``default`` bundle the first value
took 0.9 s, the first clearance 0.9 s, the first raycast 4.4 s and the first ``warm`` 9.8 s against 2.1 s, and
every request in flight waited meanwhile (bench/results/startup.md). :func:`compile_kernels` runs every
query kind once on a small analytic model (a sphere network and a two-level Wendland detail field, written and
read back through the bundle format so its arrays have a fitted bundle's types), so ``lipsdf serve`` pays the
compilation once at startup, before it accepts a connection.
"""

from __future__ import annotations

import tempfile
import time
from concurrent.futures import Future
from pathlib import Path

import numpy as np

from .analytic_network import sphere_network
from .bundle import read_bundle, write_bundle
from .engine import EngineConfig, SdfModel
from .kernels import MAX_ABS_DPHI

WARMUP_RADIUS = 0.5  # normalised: the sphere's radius
WARMUP_LEVELS = ((0.3, 60), (0.12, 400))  # (sigma, centres) of each level, coarse first


class _InlineExecutor:
    """Runs each submitted function at once, in the calling thread: the warm-up needs no pool."""

    def submit(self, fn, /, *args, **kwargs):
        future: Future = Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except BaseException as exc:  # noqa: BLE001 - handed to the caller, as an executor does
            future.set_exception(exc)
        return future


def _warmup_bundle(directory: Path):
    rng = np.random.default_rng(0)
    count = sum(n for _, n in WARMUP_LEVELS)
    centers = rng.normal(size=(count, 3))
    centers *= WARMUP_RADIUS / np.linalg.norm(centers, axis=1, keepdims=True)
    weights = rng.uniform(-2e-3, 2e-3, size=count)
    starts = np.cumsum([0] + [n for _, n in WARMUP_LEVELS])
    bound = 1.0 + sum(MAX_ABS_DPHI["wendland-c2"] / sigma * float(np.abs(weights[a:b]).sum())
                      for (sigma, _), a, b in zip(WARMUP_LEVELS, starts[:-1], starts[1:]))
    manifest = {
        "name": "kernel-warmup",
        "created": "2024-01-01T00:00:00Z",
        "source": {"file_name": "sphere.obj"},
        "normalisation": {"center": [0.0, 0.0, 0.0], "scale": 1.0},
        "network": {"input": "points", "outputs": ["value", "gradient"]},
        "detail": {"kernel": "wendland-c2", "sigma_normalised": WARMUP_LEVELS[0][0],
                   "sigma_world": WARMUP_LEVELS[0][0],
                   "levels": [{"sigma_normalised": sigma, "kernel": "wendland-c2", "count": n}
                              for sigma, n in WARMUP_LEVELS]},
        "lipschitz_bound": bound,
        "bounds_world": {"min": [-WARMUP_RADIUS] * 3, "max": [WARMUP_RADIUS] * 3},
        "quality": {"note": "analytic bundle compiled at startup"},
    }
    write_bundle(directory, manifest, sphere_network(WARMUP_RADIUS), centers.astype(np.float32),
                 weights.astype(np.float32))
    return read_bundle(directory)


def compile_kernels(config: EngineConfig = EngineConfig()) -> float:
    """Run every query kind once on a small analytic model; returns the seconds it took.

    ``config`` is the engine configuration the server will use, so the same code paths (and kernels) run.
    """
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="lipsdf-warmup-") as temporary:
        model = SdfModel(_warmup_bundle(Path(temporary) / "bundle"), _InlineExecutor(), config)
    model.warm(timeout=None)
    rng = np.random.default_rng(1)
    points = rng.uniform(-1.0, 1.0, size=(64, 3))
    spheres = np.column_stack([points, rng.uniform(0.01, 0.1, size=len(points))])
    segments = np.column_stack([points, points + rng.normal(scale=0.05, size=points.shape),
                                rng.uniform(0.01, 0.05, size=len(points))])
    model.value(points)
    model.gradient(points)
    model.clearance(spheres)
    model.collision(spheres)
    model.sweep(segments)
    model.raycast(points * 3.0, -points)
    model.closest_point(points)
    return time.perf_counter() - started
