"""What the value bound of d on a ball buys: the same bundle with and without it, in one process.

    python bench/value_bound.py BUNDLE MESH [BUNDLE MESH ...] [--spheres 200000] [--segments 20000] [--rays 20000]

A ball is proven free of F's zero set from the slopes of d's gradient (``F(c) > a + Lambda (r - a)``) or, since
session 14, from bounds of d's value on the ball (``f(c) - r + lower > 0``: each RBF term between its values at
the ball's nearest and farthest points; ``MultilevelDetail.ball_range``). Each bundle is loaded twice,
``EngineConfig(value_bound=False)`` (the slopes alone: the baseline) and the default, each with its own zero-set
cover (built and timed before the runs); then, interleaved and best of three: clearance and the collision flags
on the robotics mix (half uniform in the padded box, half surface samples + N(0, 0.02^2), radii 0.01-0.05
normalised), sweeps (bench/scenes.py's: starts 0.02-0.12 off the surface, length <= 0.1, radii 0.005-0.03) and
raycasts (compare_queries.py's). Certified shares are judged against the exact mesh (Open3D's signed distance):
spheres whose distance exceeds 1.05 r, segments whose least clearance along 101 points exceeds 5% of r.
Soundness against the model itself: 64 points in each of up to 2000 certified spheres, and the swept volume of
up to 100 certified segments (centre + 14 points per sphere, 1e-3 normalised apart), must hold F > 0.
Normalised units unless marked; prints one markdown section per bundle.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parent))

from query import load_scene, surface_samples, timed  # noqa: E402

from lipsdf.service.core.bundle import read_bundle  # noqa: E402
from lipsdf.service.core.engine import EngineConfig, SdfModel  # noqa: E402

SHELL = np.vstack([np.eye(3), -np.eye(3), np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
                   / np.sqrt(3.0)])


def workload(bundle, mesh, args, rng):
    vertices, triangles = np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces)
    scale = bundle.scale
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    pad = 0.1 * (hi - lo)
    half = args.spheres // 2
    mix = np.vstack([rng.uniform(lo - pad, hi + pad, size=(half, 3)),
                     surface_samples(vertices, triangles, args.spheres - half, rng)
                     + rng.normal(scale=0.02 * scale, size=(args.spheres - half, 3))])
    spheres = np.column_stack([mix, rng.uniform(0.01, 0.05, size=len(mix)) * scale])
    start = surface_samples(vertices, triangles, args.segments, rng)
    outward = rng.normal(size=(args.segments, 3))
    outward /= np.linalg.norm(outward, axis=1, keepdims=True)
    start = start + outward * rng.uniform(0.02, 0.12, size=(args.segments, 1)) * scale
    step = rng.normal(size=(args.segments, 3))
    step /= np.linalg.norm(step, axis=1, keepdims=True)
    end = start + step * rng.uniform(0.0, 0.1, size=(args.segments, 1)) * scale
    segments = np.column_stack([start, end, rng.uniform(0.005, 0.03, size=args.segments) * scale])
    center, radius = (lo + hi) / 2, 0.75 * np.linalg.norm(hi - lo)
    directions = rng.normal(size=(args.rays, 3))
    origins = center + radius * directions / np.linalg.norm(directions, axis=1, keepdims=True)
    targets = rng.uniform(lo, hi, size=(args.rays, 3))
    units = (targets - origins) / np.linalg.norm(targets - origins, axis=1, keepdims=True)
    return spheres, segments, origins, units


def exact_truths(mesh_path: Path, spheres, segments):
    o3d, scene, _, _ = load_scene(mesh_path)

    def signed(points):
        return scene.compute_signed_distance(o3d.core.Tensor(points.astype(np.float32))).numpy().astype(np.float64)

    truly_free = signed(spheres[:, :3]) > 1.05 * spheres[:, 3]
    start, end, radius = segments[:, :3], segments[:, 3:6], segments[:, 6]
    least = np.full(len(segments), np.inf)
    for fraction in np.linspace(0.0, 1.0, 101):
        least = np.minimum(least, signed(start + fraction * (end - start)))
    return truly_free, least - radius > 0.05 * radius


def violations(model, spheres, free, segments, swept_free, rng) -> tuple[int, int]:
    """Certified spheres and segments holding a point with F <= 0 (the model's own field)."""
    bad_spheres = 0
    for row in np.flatnonzero(free)[:2000]:
        directions = rng.normal(size=(64, 3))
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        points = spheres[row, :3] + directions * spheres[row, 3] * rng.uniform(0, 1, size=(64, 1)) ** (1 / 3)
        bad_spheres += int((model.value(np.vstack([points, spheres[row, :3] + directions * spheres[row, 3]]))
                            <= 0.0).any())
    bad_segments = 0
    for row in np.flatnonzero(swept_free)[:100]:
        start, end, radius = segments[row, :3], segments[row, 3:6], segments[row, 6]
        steps = max(2, int(np.ceil(np.linalg.norm(end - start) / model.scale / 1e-3)) + 1)
        centres = start + np.linspace(0.0, 1.0, steps)[:, None] * (end - start)
        points = np.concatenate([centres, (centres[:, None, :] + radius * SHELL[None]).reshape(-1, 3)])
        bad_segments += int((model.value(points) <= 0.0).any())
    return bad_spheres, bad_segments


def measure(bundle_path: Path, mesh_path: Path, args) -> list[str]:
    bundle = read_bundle(bundle_path)
    mesh = trimesh.load(mesh_path, force="mesh", process=False)
    rng = np.random.default_rng(args.seed)
    spheres, segments, origins, units = workload(bundle, mesh, args, rng)
    truly_free, roomy = exact_truths(mesh_path, spheres, segments)
    executor = ThreadPoolExecutor(args.threads)
    variants = {"slopes alone (baseline)": EngineConfig(value_bound=False), "with the value bound": EngineConfig()}
    models, covers = {}, {}
    for label, config in variants.items():
        model = SdfModel(bundle, executor, config)
        started = time.perf_counter()
        covers[label] = (model.zero_set_cover().describe(), time.perf_counter() - started)
        model.clearance(spheres[:2000])
        model.sweep(segments[:500])
        model.raycast(origins[:200], units[:200])
        models[label] = model
    best = {label: {} for label in variants}
    answers = {}
    for _ in range(3):
        for label, model in models.items():
            runs = best[label]
            (clearance, free), seconds = timed(model.clearance, spheres)
            runs["clearance"] = min(runs.get("clearance", np.inf), seconds)
            (flags, _), seconds = timed(model.collision, spheres)
            runs["collision"] = min(runs.get("collision", np.inf), seconds)
            (swept_free, _, _), seconds = timed(model.sweep, segments)
            runs["sweep"] = min(runs.get("sweep", np.inf), seconds)
            (hit, distance, _, _), seconds = timed(model.raycast, origins, units)
            runs["raycast"] = min(runs.get("raycast", np.inf), seconds)
            answers[label] = (free, flags, swept_free, hit, distance)
    base_label = next(iter(variants))
    lines = [
        f"### {bundle_path.name}",
        "",
        f"`python bench/value_bound.py {bundle_path} {mesh_path}` ({len(spheres):,} spheres, {len(segments):,} "
        f"segments, {len(origins):,} rays, {args.threads} threads; best of three, interleaved).",
        "",
        "| engine | cover build s | crossed leaves | clearance M/s | collision M/s | sweeps k/s | raycast k rays/s "
        "| truly free spheres certified | roomy segments certified | violations (spheres / segments) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    # clearance and collision in M spheres/s, sweeps in k segments/s, raycasts in k rays/s
    work = {"clearance": len(spheres) / 1e6, "collision": len(spheres) / 1e6, "sweep": len(segments) / 1e3,
            "raycast": len(origins) / 1e3}
    for label, model in models.items():
        free, flags, swept_free, hit, distance = answers[label]
        bad = violations(model, spheres, free, segments, swept_free, np.random.default_rng(1))
        rate = {key: amount / best[label][key] for key, amount in work.items()}
        ratio = {key: best[base_label][key] / best[label][key] for key in work}
        cover, build = covers[label]
        lines.append(
            f"| {label} | {build:.1f} | {cover['crossed_leaves']:,} | {rate['clearance']:.3g} "
            f"({ratio['clearance']:.2f}x) | {rate['collision']:.3g} ({ratio['collision']:.2f}x) | "
            f"{rate['sweep']:.3g} ({ratio['sweep']:.2f}x) | {rate['raycast']:.3g} ({ratio['raycast']:.2f}x) | "
            f"{free[truly_free].mean():.1%} | {swept_free[roomy].mean():.1%} | {bad[0]} / {bad[1]} |")
    base_hit, base_distance = answers[base_label][3:]
    hit, distance = answers["with the value bound"][3:]
    both = hit & base_hit
    lines += ["", f"Raycast hits: the same rays hit in both on {np.mean(hit == base_hit):.2%}; largest difference of "
              f"the hit distance {np.abs(distance[both] - base_distance[both]).max() if both.any() else 0:.2g} "
              "(world units). Flags of clearance and collision equal in each engine: "
              f"{all(np.array_equal(a[0], a[1]) for a in answers.values())}.", ""]
    return lines


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("pairs", nargs="+", metavar="BUNDLE MESH")
    parser.add_argument("--spheres", type=int, default=200_000)
    parser.add_argument("--segments", type=int, default=20_000)
    parser.add_argument("--rays", type=int, default=20_000)
    parser.add_argument("--threads", type=int, default=len(os.sched_getaffinity(0)))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", type=Path)
    args = parser.parse_args(argv)
    if len(args.pairs) % 2:
        parser.error("give BUNDLE MESH pairs")
    lines = []
    for bundle_path, mesh_path in zip(args.pairs[::2], args.pairs[1::2]):
        lines += measure(Path(bundle_path), Path(mesh_path), args)
        print("\n".join(lines[-12:]), flush=True)
    if args.output:
        args.output.write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
