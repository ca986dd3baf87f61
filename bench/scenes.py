"""Scenes: union clearance against one model, certified sweeps against dense sampling, pose updates over HTTP.

    python bench/scenes.py BUNDLE MESH BUNDLE MESH BUNDLE MESH [--spheres 100000] [--output bench/results/scenes.md]

Three fitted bundles (with their meshes, for the exact distance) are placed
side by side at random rotations. Measured in one process, 2 query threads:

1. **Clearance over the scene vs one model**: a robotics-like set of spheres,
   each near one of the objects (surface samples pushed out along the mesh's
   distance by 0-0.1 normalised units, radii 0.005-0.05), so a third lie near
   each object. The scene answers all of them; the baseline is object 0 alone
   on the same spheres (its own model, same engine). Also the scene with every
   object evaluated (no far-field skip). Checks that the scene's answer equals
   the least of the objects' own answers at the transformed points.
2. **Sweeps** on object 0 alone: segments of length <= 0.1 (normalised) from
   near-surface starts; throughput, and soundness: every certified-free
   segment's swept volume sampled every 1e-4 (normalised) along the segment,
   at the centre and 14 points of each sphere, F > 0 everywhere (violations
   counted); the share of segments certified among those whose true least
   clearance (exact mesh distance, Open3D, every 1e-3) exceeds 5% of the radius.
3. **Pose updates**: ``PUT /v1/scenes/{id}/poses`` on a 100-object scene over
   HTTP (uvicorn on loopback), median and p95 of 50 updates.
"""

from __future__ import annotations

import argparse
import math
import shutil
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lipsdf.service.core.bundle import read_bundle  # noqa: E402
from lipsdf.service.core.engine import EngineConfig, SdfModel  # noqa: E402
from lipsdf.service.core.scene_field import SceneField  # noqa: E402
from lipsdf.service.core.scenes import quaternion_to_matrix  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from query import load_scene, surface_samples  # noqa: E402


def timed(function, *args, repeat: int = 3):
    best, result = math.inf, None
    for _ in range(repeat):
        start = time.perf_counter()
        result = function(*args)
        best = min(best, time.perf_counter() - start)
    return result, best


def random_rotation(rng) -> np.ndarray:
    q = rng.normal(size=4)
    return quaternion_to_matrix(q / np.linalg.norm(q))


class Posed:
    """One object: its model, mesh (Open3D scene for exact distances) and pose."""

    def __init__(self, bundle: Path, mesh: Path, executor):
        self.model = SdfModel(read_bundle(bundle), executor, EngineConfig())
        self.model.warm(timeout=None)  # cover and far-field bound built before anything is timed
        self.o3d, self.raycasting, self.vertices, self.triangles = load_scene(mesh)
        self.pose = np.eye(4)

    def to_world(self, points):
        return points @ self.pose[:3, :3].T + self.pose[:3, 3]

    def to_model(self, points):
        return (points - self.pose[:3, 3]) @ self.pose[:3, :3]

    def signed_distance(self, world):
        """Exact signed distance to the mesh (negative inside), world units."""
        query = self.o3d.core.Tensor(self.to_model(world).astype(np.float32))
        return self.raycasting.compute_signed_distance(query).numpy().astype(np.float64)


def place(objects, rng):
    """Side by side along x, a gap of half the largest size between neighbours, random rotations."""
    x = 0.0
    for posed in objects:
        size = posed.model.scale
        rotation = random_rotation(rng)
        posed.pose[:3, :3] = rotation
        posed.pose[:3, 3] = np.array([x + size, 0.0, 0.0]) - rotation @ posed.model.center
        x += 2.5 * size


def robot_spheres(objects, count, rng):
    """Spheres near the objects' surfaces (a third each), off by 0-0.1 normalised, radii 0.005-0.05.

    Returns the spheres (shuffled) and, per sphere, the object it was placed near.
    """
    parts, owners = [], []
    for posed in objects:
        n = count // len(objects)
        base = surface_samples(posed.vertices, posed.triangles, n, rng)
        offset = rng.normal(size=(n, 3))
        offset /= np.linalg.norm(offset, axis=1, keepdims=True)
        points = base + offset * rng.uniform(0.0, 0.1, size=(n, 1)) * posed.model.scale
        radius = rng.uniform(0.005, 0.05, size=n) * posed.model.scale
        parts.append(np.column_stack([posed.to_world(points), radius]))
        owners.append(np.full(n, len(owners)))
    order = rng.permutation(sum(len(part) for part in parts))
    return np.concatenate(parts)[order], np.concatenate(owners)[order]


def clearance_section(objects, spheres, owners) -> list[str]:
    field = SceneField([o.model for o in objects], np.stack([o.pose for o in objects]))
    every = SceneField([o.model for o in objects], np.stack([o.pose for o in objects]), far_field=False)
    base = objects[0]
    local0 = np.column_stack([base.to_model(spheres[:, :3]), spheres[:, 3]])
    field.clearance(spheres[:1000])  # warm-up (numba, onnxruntime)
    every.clearance(spheres[:1000])
    base.model.clearance(local0[:1000])
    (single, _), single_s = timed(base.model.clearance, local0)
    (scene_c, scene_free, scene_obj), scene_s = timed(field.clearance, spheres)
    (every_c, every_free, _), every_s = timed(every.clearance, spheres)
    own_spheres = [np.column_stack([o.to_model(spheres[owners == k, :3]), spheres[owners == k, 3]])
                   for k, o in enumerate(objects)]
    _, each_s = timed(lambda: [o.model.clearance(part) for o, part in zip(objects, own_spheres)])
    own = np.stack([o.model.clearance(np.column_stack([o.to_model(spheres[:, :3]), spheres[:, 3]]))[0]
                    for o in objects], axis=1)
    relative = np.abs(scene_c - own.min(axis=1)) / np.maximum(np.abs(own.min(axis=1)), 1e-30)
    exact = np.stack([o.signed_distance(spheres[:, :3]) for o in objects], axis=1).min(axis=1) - spheres[:, 3]
    n = len(spheres)
    lines = [
        "## 1. Clearance: a 3-object scene against one model on the same spheres",
        "",
        f"{n:,} spheres, a third near each object (in-process engine, 2 query threads; best of 3).",
        "",
        "| run | spheres/s | ratio to one model |",
        "| --- | --- | --- |",
        f"| object 0 alone (its own model) on every sphere | {n / single_s:,.0f} | 1.00 |",
        f"| each object alone on the spheres placed near it (by hand, no union) | {n / each_s:,.0f} | "
        f"{single_s / each_s:.2f} |",
        f"| scene, far-field skip (default) | {n / scene_s:,.0f} | {single_s / scene_s:.2f} |",
        f"| scene, every object evaluated | {n / every_s:,.0f} | {single_s / every_s:.2f} |",
        "",
        f"- scene answer vs the least of the objects' own clearances: max relative difference "
        f"{relative.max():.2e} (goal 1e-9); objects given = argmin on {np.mean(scene_obj == own.argmin(axis=1)):.2%}",
        f"- far-field skip and every object agree: clearance max |diff| {np.abs(scene_c - every_c).max():.2e}, "
        f"flags equal on {np.mean(scene_free == every_free):.2%}",
        f"- certified free: {scene_free.mean():.1%} of the spheres (exact mesh clearance > 0: "
        f"{(exact > 0).mean():.1%}; "
        f"> 5% of r: {(exact > 0.05 * spheres[:, 3]).mean():.1%}, of which certified "
        f"{scene_free[exact > 0.05 * spheres[:, 3]].mean():.1%}); violations (certified free with exact mesh "
        f"clearance <= 0): {int((scene_free & (exact <= 0)).sum())}",
        "",
    ]
    return lines


def sweep_section(objects, count, rng) -> list[str]:
    posed = objects[0]
    model = posed.model
    scale = model.scale
    start = surface_samples(posed.vertices, posed.triangles, count, rng)
    outward = rng.normal(size=(count, 3))
    outward /= np.linalg.norm(outward, axis=1, keepdims=True)
    start = start + outward * rng.uniform(0.02, 0.12, size=(count, 1)) * scale
    step = rng.normal(size=(count, 3))
    step /= np.linalg.norm(step, axis=1, keepdims=True)
    end = start + step * rng.uniform(0.0, 0.1, size=(count, 1)) * scale
    radius = rng.uniform(0.005, 0.03, size=count) * scale
    segments = np.column_stack([start, end, radius])
    model.sweep(segments[:1000])
    (free, contact, clearance), seconds = timed(model.sweep, segments)
    # exact least clearance along each segment (Open3D on the mesh, every 1e-3 normalised)
    lengths = np.linalg.norm(end - start, axis=1) / scale
    least = np.full(count, np.inf)
    for fraction in np.linspace(0.0, 1.0, 101):
        points = start + fraction * (end - start)
        least = np.minimum(least, posed.signed_distance(posed.to_world(points)))
    least -= radius
    roomy = least > 0.05 * radius
    # soundness: sample the swept volume of certified segments densely (1e-4 normalised along the segment)
    checked = np.flatnonzero(free)[:300]
    directions = np.vstack([np.eye(3), -np.eye(3), np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
                            / math.sqrt(3)])
    violations, samples = 0, 0
    for row in checked:
        steps = max(2, int(math.ceil(lengths[row] / 1e-4)) + 1)
        centres = start[row] + np.linspace(0.0, 1.0, steps)[:, None] * (end[row] - start[row])
        points = np.concatenate([centres, (centres[:, None, :] + radius[row] * directions[None]).reshape(-1, 3)])
        values = model.value(points)
        samples += len(points)
        violations += int((values <= 0).any())
    by_room = [f"| ({lo:g}, {hi:g}] r | {int(sel.sum()):,} | {free[sel].mean():.1%} |"
               for lo, hi in ((0.05, 0.5), (0.5, 1.0), (1.0, 2.0), (2.0, 4.0), (4.0, math.inf))
               for sel in [(least > lo * radius) & (least <= hi * radius)]]
    return [
        "## 2. Sweeps on one model",
        "",
        f"{count:,} segments of length 0-0.1 normalised from starts 0.02-0.12 outside object 0, radii 0.005-0.03.",
        "",
        "| measure | value | goal |",
        "| --- | --- | --- |",
        f"| segments/s (in-process, 2 threads) | {count / seconds:,.0f} | >= 50,000 |",
        f"| certified free | {free.mean():.1%} | |",
        f"| certified among segments whose exact least clearance > 5% of r | {free[roomy].mean():.1%} "
        f"({int(roomy.sum()):,} segments) | >= 90% |",
        f"| violations: certified segments with F <= 0 in the sampled swept volume | {violations} of "
        f"{len(checked)} ({samples:,} samples, 1e-4 steps, centre + 14 points per sphere) | 0 |",
        f"| certified segments with exact mesh clearance <= 0 somewhere (the zero set is not the mesh) | "
        f"{int((free & (least <= 0)).sum())} | |",
        "",
        "Certified share by the segment's exact least clearance (in multiples of its radius):",
        "",
        "| least clearance | segments | certified free |",
        "| --- | --- | --- |",
        *by_room,
        "",
    ]


def pose_section(bundle: Path) -> list[str]:
    import httpx

    from lipsdf.service.api import create_app
    from lipsdf.service.config import Settings
    from tests.service_fixtures import running_server

    store = Path(tempfile.mkdtemp(prefix="lipsdf-scenes-"))
    try:
        shutil.copytree(bundle, store / "model")
        rng = np.random.default_rng(5)
        with running_server(create_app(Settings(store=store, log_level="warning"))) as url, httpx.Client() as http:
            objects = [{"model": "model", "pose": {"translation": rng.normal(size=3).tolist()}} for _ in range(100)]
            assert http.post(f"{url}/v1/scenes", json={"id": "many", "objects": objects}).status_code == 201
            durations = []
            for _ in range(50):
                poses = [{"translation": rng.normal(size=3).tolist(),
                          "rotation": (q / np.linalg.norm(q)).tolist()} for q in rng.normal(size=(100, 4))]
                started = time.perf_counter()
                response = http.put(f"{url}/v1/scenes/many/poses", json={"poses": poses})
                durations.append(time.perf_counter() - started)
                assert response.status_code == 200, response.text
            baseline = []
            for _ in range(50):
                started = time.perf_counter()
                http.get(f"{url}/healthz")
                baseline.append(time.perf_counter() - started)
        durations = np.array(durations) * 1e3
        baseline = np.array(baseline) * 1e3
        return [
            "## 3. Pose updates over HTTP",
            "",
            f"`PUT /v1/scenes/many/poses` with 100 quaternion poses, 50 updates: median {np.median(durations):.2f} ms, "
            f"p95 {np.percentile(durations, 95):.2f} ms, max {durations.max():.2f} ms (goal < 10 ms; loopback, "
            "the file written and fsynced; client and server share one process). Baseline in the same loop: "
            f"`GET /healthz` median {np.median(baseline):.2f} ms, p95 {np.percentile(baseline, 95):.2f} ms.",
            "",
        ]
    finally:
        shutil.rmtree(store, ignore_errors=True)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("pairs", nargs=6, metavar="BUNDLE MESH", help="three bundles, each followed by its mesh")
    parser.add_argument("--spheres", type=int, default=100_000)
    parser.add_argument("--segments", type=int, default=50_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", type=Path)
    args = parser.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    with ThreadPoolExecutor(2, thread_name_prefix="bench") as executor:
        objects = [Posed(Path(args.pairs[i]), Path(args.pairs[i + 1]), executor) for i in (0, 2, 4)]
        place(objects, rng)
        lines = ["# Scenes benchmark", "",
                 f"`python bench/scenes.py {' '.join(args.pairs)} --spheres {args.spheres} --segments "
                 f"{args.segments}` (objects: {', '.join(Path(args.pairs[i]).name for i in (0, 2, 4))}), 2 cores.",
                 ""]
        lines += clearance_section(objects, *robot_spheres(objects, args.spheres, rng))
        lines += sweep_section(objects, args.segments, rng)
    lines += pose_section(Path(args.pairs[0]))
    text = "\n".join(lines)
    print(text)
    if args.output:
        args.output.write_text(text + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
