"""Query throughput of several bundles of one mesh, in one process, on the same points, rays and spheres.

    python bench/compare_queries.py MESH BASELINE_BUNDLE OTHER_BUNDLE ... [--points 200000] [--rays 50000]

For a change to the fit (e.g. local supports) measured on its query cost: each bundle is loaded into the
service's engine (all cores), warmed (numba, onnxruntime, its zero-set cover built before timing), then timed
on near-surface value and gradient (surface samples + N(0, 0.01^2) normalised), raycasts (from a sphere
around the box to uniform points in it) and clearance on the robotics mix (half uniform in the padded box,
half surface samples + N(0, 0.02^2), radii uniform in [0.01, 0.05] normalised); the bundles interleaved,
query by query, for `--rounds` rounds, and the best of them kept.
Prints a markdown table with each bundle's rates and their ratio to the first bundle's, and what the
certificates achieve: the share of the mix's spheres that clearance certifies free, and the cover's possibly
crossed leaves (the band around the surface where raycasts march).
"""

from __future__ import annotations

import argparse
import os
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parent))

from query import surface_samples, timed  # noqa: E402

from lipsdf.service.core.bundle import read_bundle  # noqa: E402
from lipsdf.service.core.engine import EngineConfig, SdfModel  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("mesh", type=Path)
    parser.add_argument("bundles", type=Path, nargs="+", help="the first is the baseline")
    parser.add_argument("--points", type=int, default=200_000)
    parser.add_argument("--rays", type=int, default=50_000)
    parser.add_argument("--threads", type=int, default=len(os.sched_getaffinity(0)))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds; the best of them is kept")
    args = parser.parse_args(argv)

    mesh = trimesh.load(args.mesh, force="mesh", process=False)
    vertices, triangles = np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces)
    bundles = [read_bundle(path) for path in args.bundles]
    scale = bundles[0].scale
    rng = np.random.default_rng(args.seed)
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    pad = 0.1 * (hi - lo)
    near = surface_samples(vertices, triangles, args.points, rng) + rng.normal(scale=0.01 * scale,
                                                                               size=(args.points, 3))
    center, radius = (lo + hi) / 2, 0.75 * np.linalg.norm(hi - lo)
    directions = rng.normal(size=(args.rays, 3))
    origins = center + radius * directions / np.linalg.norm(directions, axis=1, keepdims=True)
    targets = rng.uniform(lo, hi, size=(args.rays, 3))
    units = (targets - origins) / np.linalg.norm(targets - origins, axis=1, keepdims=True)
    half = args.points // 2
    mix = np.vstack([rng.uniform(lo - pad, hi + pad, size=(half, 3)),
                     surface_samples(vertices, triangles, args.points - half, rng)
                     + rng.normal(scale=0.02 * scale, size=(args.points - half, 3))])
    spheres = np.column_stack([mix, rng.uniform(0.01, 0.05, size=len(mix)) * scale])

    executor = ThreadPoolExecutor(args.threads)
    models = []
    for bundle in bundles:
        model = SdfModel(bundle, executor, EngineConfig())
        model.gradient(near[:20_000])
        model.raycast(origins[:200], units[:200])
        models.append(model)
    queries = {"value": (lambda m: m.value(near), len(near) / 1e6),
               "gradient": (lambda m: m.gradient(near), len(near) / 1e6),
               "raycast": (lambda m: m.raycast(origins, units), len(origins) / 1e3),
               "clearance": (lambda m: m.clearance(spheres), len(spheres) / 1e6)}
    # interleaved: each round times every query on every bundle in turn, so the machine's drift
    # falls on all of them alike; the best of the rounds is kept
    best = [{name: float("inf") for name in queries} for _ in models]
    for _ in range(args.rounds):
        for name, (query, _) in queries.items():
            for number, model in enumerate(models):
                _, seconds = timed(query, model)
                best[number][name] = min(best[number][name], seconds)
    rows = []
    for path, bundle, model, times in zip(args.bundles, bundles, models, best):
        cover = model.zero_set_cover().describe()
        _, certified = model.clearance(spheres)
        neighbours = float(model.detail.neighbour_count((near - bundle.center) / bundle.scale).mean())
        rows.append({"bundle": path.name if path.name != path.parent.name else str(path),
                     "path": str(path), "neighbours": neighbours, "K": bundle.lipschitz_bound,
                     **{name: size / times[name] for name, (_, size) in queries.items()},
                     "certified": float(np.mean(certified)), "crossed_leaves": cover["crossed_leaves"]})
        print(rows[-1], flush=True)
    base = rows[0]
    print(f"\n{args.threads} threads; {args.points} near-surface points, {args.rays} rays, {len(spheres)} spheres\n")
    print("| bundle | neighbours near | K | value near M/s | gradient near M/s | raycast k rays/s | clearance M/s "
          "| spheres certified free | crossed leaves |")
    print("|---|---|---|---|---|---|---|---|---|")
    for row in rows:
        cells = [f"{row[key]:.3g} ({row[key] / base[key]:.2f}x)" for key in ("value", "gradient", "raycast", "clearance")]
        print(f"| {row['path']} | {row['neighbours']:.1f} | {row['K']:.0f} | " + " | ".join(cells)
              + f" | {100 * row['certified']:.1f}% | {row['crossed_leaves']} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
