"""The closest point's kinds of steps and starts, on the same points of one bundle, in one process.

    python bench/projection.py BUNDLE MESH [--starts near|uniform] [--points 20000] [--threads 1] [--rounds 3]

Near-surface starts (surface samples + N(0, 0.01^2) normalised, as in bench/query.py) or uniform ones in the
mesh's box padded by 10%, projected by the default engine (secant steps; far queries projected from the
zero-set cover's start and from the query, the nearer landing kept, then tangent steps:
`closest_point_search="nearest"`), by secant steps from every query (`"descent"`), and by each other
`EngineConfig.projection_steps` ("newton"; "bounded", the reference) from every query, interleaved for
`--rounds` rounds, best kept; every engine's certificates built first. Reports the rate, the evaluations of F per point (value only, value and
gradient) and of the certified radius, how many converged, how far the answers lie from the mesh, from
the mesh's nearest point to the start, how much farther from the start than the mesh's distance (all Open3D)
and from the reference's answers, as a markdown table.
"""

from __future__ import annotations

import argparse
import math
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from query import load_scene, surface_samples, timed  # noqa: E402

from lipsdf.service.core.bundle import read_bundle  # noqa: E402
from lipsdf.service.core.engine import EngineConfig, SdfModel  # noqa: E402

# name -> engine options; the last is the reference
VARIANTS = {
    "secant, nearest search (default)": {},
    "secant, descent": dict(closest_point_search="descent"),
    "newton, descent": dict(projection_steps="newton", closest_point_search="descent"),
    "bounded, descent": dict(projection_steps="bounded", closest_point_search="descent"),
}


def counted_projection(model: SdfModel, points: np.ndarray):
    """(closest, converged, evaluations per point: value, value and gradient, certified radius)."""
    counts = {"value": 0, "gradient": 0, "radius": 0}
    field, radius = model.field, model.zero_free_radius

    def counting_field(x, gradient=False):
        counts["gradient" if gradient else "value"] += len(x)
        return field(x, gradient)

    def counting_radius(x, *args, **kwargs):
        counts["radius"] += len(x)
        return radius(x, *args, **kwargs)

    model.field, model.zero_free_radius = counting_field, counting_radius
    try:
        closest, _, converged = model.closest_point(points)
    finally:
        del model.field, model.zero_free_radius
    return closest, converged, {key: count / len(points) for key, count in counts.items()}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("bundle", type=Path)
    parser.add_argument("mesh", type=Path)
    parser.add_argument("--starts", choices=("near", "uniform"), default="near")
    parser.add_argument("--points", type=int, default=20_000)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    rng = np.random.default_rng(args.seed)
    bundle = read_bundle(args.bundle)
    executor = ThreadPoolExecutor(args.threads)
    models = {name: SdfModel(bundle, executor, EngineConfig(**options)) for name, options in VARIANTS.items()}
    for model in models.values():
        model.warm(timeout=None)
    o3d, scene, vertices, triangles = load_scene(args.mesh)
    if args.starts == "near":
        near = surface_samples(vertices, triangles, args.points, rng) + rng.normal(scale=0.01 * bundle.scale,
                                                                                    size=(args.points, 3))
    else:
        lo, hi = vertices.min(axis=0), vertices.max(axis=0)
        near = rng.uniform(lo - 0.1 * (hi - lo), hi + 0.1 * (hi - lo), size=(args.points, 3))
    nearest_on_mesh = scene.compute_closest_points(o3d.core.Tensor(near.astype(np.float32)))["points"].numpy()
    mesh_distance = np.linalg.norm(nearest_on_mesh - near, axis=1)
    rows = {}
    for name, model in models.items():
        closest, converged, evaluations = counted_projection(model, near)
        gap = np.abs(scene.compute_distance(o3d.core.Tensor(closest.astype(np.float32))).numpy()) / bundle.scale
        from_nearest = np.linalg.norm(closest - nearest_on_mesh, axis=1) / bundle.scale
        excess = (np.linalg.norm(closest - near, axis=1) - mesh_distance) / bundle.scale
        rows[name] = dict(closest=closest, converged=converged.mean(), within=np.mean(gap <= 1e-3),
                          gap_p99=np.percentile(gap, 99), nearest_p50=np.median(from_nearest),
                          nearest_p99=np.percentile(from_nearest, 99),
                          nearest_far=np.mean(from_nearest > 0.01), excess_p50=np.median(excess),
                          excess_p99=np.percentile(excess, 99), seconds=math.inf, **evaluations)
    for _ in range(args.rounds):
        for name, model in models.items():
            _, seconds = timed(model.closest_point, near)
            rows[name]["seconds"] = min(rows[name]["seconds"], seconds)

    reference = rows["bounded, descent"]
    print(f"Bundle `{args.bundle}`, mesh `{args.mesh}`: {args.points:,} {args.starts} starts, {args.threads} "
          f"thread(s), best of {args.rounds} interleaved rounds.\n")
    print("| engine | k points/s | x reference | value evals / pt | value + gradient evals / pt | radius evals / pt "
          "| converged | within 1e-3 of the mesh | gap p99 | from the mesh's nearest point: p50 / p99 / share > 0.01 "
          "| farther than the mesh's distance: p50 / p99 | from the reference's answer, p99 / max |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for name, row in rows.items():
        apart = np.linalg.norm(row["closest"] - reference["closest"], axis=1) / bundle.scale
        print(f"| {name} | {args.points / row['seconds'] / 1e3:.1f} | {reference['seconds'] / row['seconds']:.2f} "
              f"| {row['value']:.2f} | {row['gradient']:.2f} | {row['radius']:.2f} | {row['converged']:.4%} "
              f"| {row['within']:.2%} | {row['gap_p99']:.2e} | {row['nearest_p50']:.1e} / {row['nearest_p99']:.1e} / {row['nearest_far']:.3%} "
              f"| {row['excess_p50']:.1e} / {row['excess_p99']:.1e} | {np.percentile(apart, 99):.1e} / {apart.max():.1e} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
