"""`lipsdf serve` compiles the engine's numba kernels before it listens: afterwards no query compiles one."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

QUERIES = textwrap.dedent("""
    import json, sys, tempfile
    from concurrent.futures import ThreadPoolExecutor
    from pathlib import Path
    import numpy as np
    import numba
    from lipsdf.service.core import detail, far_field, far_field_bound, ray_march, zero_set_cover
    from lipsdf.service.core.engine import SdfModel
    from lipsdf.service.core.kernel_warmup import compile_kernels
    from tests.service_fixtures import make_sphere_bundle

    def compiled():
        return {f"{module.__name__}.{name}": len(value.signatures)
                for module in (detail, far_field, far_field_bound, ray_march, zero_set_cover)
                for name, value in vars(module).items() if isinstance(value, numba.core.registry.CPUDispatcher)}

    if sys.argv[1] == "warm":
        compile_kernels()
    before = compiled()
    rng = np.random.default_rng(3)
    centers = rng.normal(size=(700, 3))
    centers *= 0.5 / np.linalg.norm(centers, axis=1, keepdims=True)
    weights = rng.uniform(-1e-3, 1e-3, size=700)
    with tempfile.TemporaryDirectory() as directory:
        bundle = make_sphere_bundle(Path(directory) / "b", centers=centers, weights=weights, center=(1.0, 2.0, 3.0),
                                    scale=2.5, levels=[(0.25, "wendland-c2", 100), (0.08, "wendland-c2", 600)])
    model = SdfModel(bundle, ThreadPoolExecutor(2))
    model.warm(timeout=None)
    points = np.array([1.0, 2.0, 3.0]) + 2.5 * rng.uniform(-1, 1, size=(300, 3))
    spheres = np.column_stack([points, rng.uniform(0.02, 0.2, size=300)])
    segments = np.column_stack([points, points + rng.normal(scale=0.1, size=points.shape), spheres[:, 3]])
    model.value(points); model.gradient(points); model.clearance(spheres); model.collision(spheres)
    model.sweep(segments); model.raycast(points + 8.0, -points); model.closest_point(points)
    after = compiled()
    print(json.dumps({"before": before, "after": after}))
""")


def run_queries(mode: str) -> dict:
    done = subprocess.run([sys.executable, "-c", QUERIES, mode], cwd=REPO, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_after_the_warm_up_no_query_compiles_a_kernel_and_without_it_they_do():
    cold = run_queries("cold")
    compiled_by_queries = {name for name, count in cold["after"].items() if count > cold["before"][name]}
    assert len(compiled_by_queries) >= 10, "the queries compile the engine's kernels on first use"

    warm = run_queries("warm")
    assert set(name for name, count in warm["before"].items() if count) >= compiled_by_queries
    assert warm["after"] == warm["before"], "a query after the warm-up compiled a kernel"
