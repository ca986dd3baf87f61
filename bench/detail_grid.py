"""The detail field's loops: an earlier commit's against today's, on the same bundles and points.

    python bench/detail_grid.py [--baseline REF] [--queries] bench/out/s13default/stanford-bunny-default:stanford-bunny ...

Each argument is BUNDLE_DIR:MESH_NAME (a mesh of ../shared/meshes). For each bundle the detail field (every
level, as the service builds it) is built with the baseline's service/core/detail.py (``git show REF:...``,
loaded as a module beside today's; session 12 compared with session 11's cd1b9e5, session 13 with session
12's 732fcfb, the default) and with today's, then timed on the same near-surface points (surface samples +
N(0, 0.01^2), in the Morton order the engine sorts queries into), one thread, best of five, interleaved:
value, value + gradient, the gradient bound on balls of radius 0.005 and 0.02 (a last and an early
sphere-tracing step) and the support mask. Also reported: the centres a value query visits per point (the
cells' contents, not the neighbours). Answers are checked against the baseline's to rounding (the bounds to
the slack they now carry). Normalised units.

With ``--queries``, whole engine queries instead (two query threads, the zero-set cover built first): the
engine built over the baseline's detail field and over today's, raycasts (rays from a sphere around the box
towards uniform points in it), the robotics clearance mix and closest points, interleaved, best of three, so
that the machine's drift (10-20% between runs of bench/query.py here) falls on both alike. Answers compared:
the same hits, clearances and closest points to rounding.

Session 12 also tried here, and dropped: cells of sigma / 2 and sigma / 3 with each row's z range cut to the
ball's chord (132 and 120 centres visited per point on the bunny instead of 247, but 1.1-1.2x at best and
slower for the bounds: a query then walks 25-49 short spans), and the chord cut alone on sigma cells (208
visited, no change in speed); bench/results/query.md, session 12.
"""

from __future__ import annotations

import contextlib
import importlib.util
import inspect
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import trimesh

ROOT = Path(__file__).resolve().parents[1]

from lipsdf.service.core import detail as detail_module  # noqa: E402
from lipsdf.service.core import multilevel  # noqa: E402
from lipsdf.service.core.bundle import read_bundle  # noqa: E402
from lipsdf.service.core.engine import EngineConfig, SdfModel  # noqa: E402
from lipsdf.service.core.mesh_input import load_mesh  # noqa: E402
from lipsdf.service.core.spatial_order import morton_order  # noqa: E402
from lipsdf.worker.sampling import sample_surface  # noqa: E402

BASELINE_COMMIT = "732fcfb"  # session 12's last commit
POINTS = 100_000
REPEATS = 5


def _baseline_module(ref: str):
    source = subprocess.run(["git", "-C", str(ROOT), "show", f"{ref}:service/core/detail.py"],
                            check=True, capture_output=True, text=True).stdout
    source = source.replace("from .kernels import", "from lipsdf.service.core.kernels import")
    path = Path("/tmp") / f"lipsdf_detail_{ref}.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location(f"lipsdf_detail_{ref}", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # numba's cache finds a compiled loop's module by name
    spec.loader.exec_module(module)
    if "reach" not in inspect.signature(module.DetailField.nearest_center_distance).parameters:
        module.DetailField = _with_reach(module.DetailField)
    return module


def _with_reach(field_class):
    """An older DetailField whose nearest_center_distance takes today's ``reach`` (the same answers, found
    from afar as that version did), so that today's engine runs over it."""
    class WithReach(field_class):
        def nearest_center_distance(self, points, reach=None):
            distances = super().nearest_center_distance(points)
            return distances if reach is None else np.where(distances < reach, distances, np.inf)

    return WithReach


@contextlib.contextmanager
def _detail_class(field_class):
    """Build detail fields with ``field_class`` (a baseline's DetailField) inside the block."""
    original = multilevel.DetailField
    multilevel.DetailField = field_class
    try:
        yield
    finally:
        multilevel.DetailField = original


def _build(bundle, field_class):
    with _detail_class(field_class):
        return multilevel.MultilevelDetail(bundle.centers, bundle.weights, bundle.levels, index="grid")


def _visited(field, points) -> float:
    """Centres in the cells a value query at each point walks, summed over the lookups, mean per point."""
    total = 0
    for part in field.fields:
        start, origin, size, dims = part._grid_args()
        lo = np.floor((points - part.sigma - origin) / size).astype(np.int64)
        hi = np.floor((points + part.sigma - origin) / size).astype(np.int64)
        for q in range(0, len(points), 97):  # a sample of the points: the count is a mean
            x0, y0 = np.maximum(lo[q, :2], 0)
            x1, y1 = np.minimum(hi[q, :2], dims[:2] - 1)
            for ix in range(x0, x1 + 1):
                for iy in range(y0, y1 + 1):
                    z0 = max(int(np.floor((points[q, 2] - part.sigma - origin[2]) / size)), 0)
                    z1 = min(int(np.floor((points[q, 2] + part.sigma - origin[2]) / size)), dims[2] - 1)
                    if z1 >= z0:
                        row = (ix * dims[1] + iy) * dims[2]
                        total += int(start[row + z1 + 1] - start[row + z0])
    return total / len(range(0, len(points), 97))


def measure(bundle_dir: Path, mesh_name: str, baseline) -> list[dict]:
    import numba

    numba.set_num_threads(1)
    mesh = load_mesh(ROOT.parent / "shared" / "meshes" / f"{mesh_name}.obj")
    bundle = read_bundle(bundle_dir)
    rng = np.random.default_rng(0)
    points = sample_surface(mesh.trimesh, POINTS, rng) + rng.normal(0.0, 0.01, size=(POINTS, 3))
    points = np.ascontiguousarray(points[morton_order(points)])
    variants = {"baseline": _build(bundle, baseline.DetailField), "today": _build(bundle, detail_module.DetailField)}
    operations = {
        "value": lambda f: f.evaluate(points),
        "value + gradient": lambda f: f.evaluate(points, gradient=True),
        "gradient bound (0.005)": lambda f: f.gradient_bound(points, 0.005),
        "gradient bound (0.02)": lambda f: f.gradient_bound(points, 0.02),
        "support mask": lambda f: f.support_mask(points),
    }
    reference = {name: op(variants["baseline"]) for name, op in operations.items()}
    slopes = {f"gradient bound ({radius})": variants["baseline"].step_terms(points, radius)[2][:, 0]
              for radius in (0.005, 0.02)}
    best = {(v, o): np.inf for v in variants for o in operations}
    for _ in range(REPEATS):
        for variant, field in variants.items():
            for name, op in operations.items():
                started = time.thread_time()
                answer = op(field)
                best[variant, name] = min(best[variant, name], time.thread_time() - started)
                expected = reference[name]
                if name == "value + gradient":
                    answer, expected = np.column_stack([answer[0], answer[1]]), np.column_stack(expected)
                if name == "support mask":
                    assert np.array_equal(answer, expected), (variant, name)
                elif name.startswith("gradient bound"):
                    # never below the baseline's bound; above it by at most the sums' slack (relative, and
                    # times the slope sum on the gradient's norm) and rounding
                    slack = getattr(detail_module, "BOUND_SUM_SLACK", 0.0)
                    assert (answer >= expected * (1.0 - 1e-12)).all(), (variant, name)
                    assert (answer <= expected * (1.0 + 10.0 * slack) + 10.0 * slack * slopes[name]
                            + 1e-12).all(), (variant, name)
                else:
                    np.testing.assert_allclose(answer, expected, rtol=1e-9, atol=1e-12, err_msg=f"{variant} {name}")
    rows = []
    for variant, field in variants.items():
        rows.append({"mesh": mesh_name, "variant": variant, "visited": _visited(field, points),
                     **{name: POINTS / best[variant, name] / 1e6 for name in operations}})
    return rows


QUERY_REPEATS = 3
QUERY_RAYS = 20_000
QUERY_SPHERES = 200_000
QUERY_CLOSEST = 20_000


def _engine(bundle, field_class, executor):
    with _detail_class(field_class):
        model = SdfModel(bundle, executor, EngineConfig())
    model.warm(timeout=None)
    return model


def measure_queries(bundle_dir: Path, mesh_name: str, baseline) -> list[dict]:
    mesh = load_mesh(ROOT.parent / "shared" / "meshes" / f"{mesh_name}.obj")
    world = trimesh.Trimesh(mesh.to_world(mesh.vertices), mesh.faces, process=False)
    bundle = read_bundle(bundle_dir)
    rng = np.random.default_rng(0)
    lo, hi = world.bounds
    pad = 0.1 * (hi - lo)
    center, radius = (lo + hi) / 2, 0.75 * np.linalg.norm(hi - lo)
    directions = rng.normal(size=(QUERY_RAYS, 3))
    origins = center + radius * directions / np.linalg.norm(directions, axis=1, keepdims=True)
    targets = rng.uniform(lo, hi, size=(QUERY_RAYS, 3))
    units = (targets - origins) / np.linalg.norm(targets - origins, axis=1, keepdims=True)
    half = QUERY_SPHERES // 2
    scale = bundle.scale
    mix = np.vstack([rng.uniform(lo - pad, hi + pad, size=(half, 3)),
                     sample_surface(world, QUERY_SPHERES - half, rng)
                     + rng.normal(scale=0.02 * scale, size=(QUERY_SPHERES - half, 3))])
    spheres = np.column_stack([mix, rng.uniform(0.01, 0.05, size=len(mix)) * scale])
    near = sample_surface(world, QUERY_CLOSEST, rng) + rng.normal(scale=0.01 * scale, size=(QUERY_CLOSEST, 3))
    executor = ThreadPoolExecutor(2)
    engines = {"baseline": _engine(bundle, baseline.DetailField, executor),
               "today": _engine(bundle, detail_module.DetailField, executor)}
    operations = {
        "raycast": (lambda m: m.raycast(origins, units), QUERY_RAYS),
        "clearance": (lambda m: m.clearance(spheres), QUERY_SPHERES),
        "closest point": (lambda m: m.closest_point(near), QUERY_CLOSEST),
    }
    answers = {}
    best = {(v, o): np.inf for v in engines for o in operations}
    for _ in range(QUERY_REPEATS):
        for variant, model in engines.items():
            for name, (op, _) in operations.items():
                started = time.perf_counter()
                answers[variant, name] = op(model)
                best[variant, name] = min(best[variant, name], time.perf_counter() - started)
    executor.shutdown()
    (hit_a, t_a, *_), (hit_b, t_b, *_) = answers["baseline", "raycast"], answers["today", "raycast"]
    both = hit_a & hit_b
    checks = {"same hits": float(np.mean(hit_a == hit_b)),
              "ray t max diff": float(np.abs(t_a[both] - t_b[both]).max() / scale) if both.any() else 0.0,
              "same free": float(np.mean(answers["baseline", "clearance"][1] == answers["today", "clearance"][1])),
              "closest max diff": float(np.abs(answers["baseline", "closest point"][0]
                                               - answers["today", "closest point"][0]).max() / scale)}
    return [{"mesh": mesh_name, "variant": v, **{name: count / best[v, name] for name, (_, count) in operations.items()},
             **checks} for v in engines]


def main_queries(argv: list[str], baseline) -> int:
    print("| mesh | loops | raycast k rays/s | clearance M spheres/s | closest point M/s | same hits / free | "
          "largest ray t / closest point difference |")
    print("|---|---|---|---|---|---|---|")
    for item in argv:
        bundle_dir, mesh_name = item.rsplit(":", 1)
        rows = measure_queries(Path(bundle_dir), mesh_name, baseline)
        base = rows[0]
        for row in rows:
            print(f"| {row['mesh']} | {row['variant']} | {row['raycast'] / 1e3:.1f} ({row['raycast'] / base['raycast']:.2f}x) | "
                  f"{row['clearance'] / 1e6:.3f} ({row['clearance'] / base['clearance']:.2f}x) | "
                  f"{row['closest point'] / 1e6:.4f} ({row['closest point'] / base['closest point']:.2f}x) | "
                  f"{row['same hits']:.4%} / {row['same free']:.4%} | {row['ray t max diff']:.1e} / "
                  f"{row['closest max diff']:.1e} |", flush=True)
    return 0


def main(argv: list[str]) -> int:
    ref = BASELINE_COMMIT
    if argv[:1] == ["--baseline"]:
        ref, argv = argv[1], argv[2:]
    queries = argv[:1] == ["--queries"]
    if queries:
        argv = argv[1:]
    if not argv:
        print(__doc__, file=sys.stderr)
        return 2
    baseline = _baseline_module(ref)
    print(f"baseline: {ref}")
    if queries:
        return main_queries(argv, baseline)
    print("| mesh | loops | centres visited per point | value M/s | value + gradient M/s | "
          "gradient bound (0.005) M/s | gradient bound (0.02) M/s | support mask M/s |")
    print("|---|---|---|---|---|---|---|---|")
    for item in argv:
        bundle_dir, mesh_name = item.rsplit(":", 1)
        rows = measure(Path(bundle_dir), mesh_name, baseline)
        base = rows[0]
        for row in rows:
            ratio = {k: f"{row[k]:.2f} ({row[k] / base[k]:.2f}x)" for k in
                     ("value", "value + gradient", "gradient bound (0.005)", "gradient bound (0.02)",
                      "support mask")}
            print(f"| {row['mesh']} | {row['variant']} | {row['visited']:.0f} | "
                  f"{ratio['value']} | {ratio['value + gradient']} | {ratio['gradient bound (0.005)']} | "
                  f"{ratio['gradient bound (0.02)']} | {ratio['support mask']} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
