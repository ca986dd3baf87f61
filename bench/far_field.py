"""The far field: F against sign(F) max(|F|, D) (the distance to the cover's possibly crossed leaves).

    python bench/far_field.py BUNDLE_DIR MESH [BUNDLE_DIR MESH ...] [--points 200000] [--output FILE]

For each bundle, two engines in one process on the same executor: ``far_field="network"`` (F, the
reference) and ``"cover"`` (the default). Reports, against Open3D's signed distance to the mesh on uniform
points of the padded box ([-1.1, 1.1]^3 normalised):

- where |SDF| > 0.1 (normalised): median and p99 of | |G| - |SDF| | / |SDF|, and the share of points where
  |G| exceeds |SDF| by more than 1e-3 (the mesh is not F's zero set: a few are expected near it);
- the far field's build (seconds, bytes) and the value rate on uniform and near-surface points, and the
  clearance rate and share of truly free spheres certified on issue 13's robotics mix (half uniform, half
  surface samples + N(0, 0.02^2), radii in [0.01, 0.05]), best of three interleaved, with the ratio to F;
- spheres certified free that reach more than 1e-3 into the mesh (none expected).

Normalised units unless marked.
"""

from __future__ import annotations

import argparse
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lipsdf.service.core.bundle import read_bundle  # noqa: E402
from lipsdf.service.core.engine import EngineConfig, SdfModel  # noqa: E402
from query import load_scene, surface_samples  # noqa: E402 - bench/ is the script's directory

FAR = 0.1
ROUNDS = 3


def best_rate(functions: dict, argument, count: int) -> dict:
    """Rows per second of each function, best of ROUNDS, the functions interleaved round by round."""
    best = {name: np.inf for name in functions}
    for _ in range(ROUNDS):
        for name, function in functions.items():
            started = time.perf_counter()
            function(argument)
            best[name] = min(best[name], time.perf_counter() - started)
    return {name: count / seconds for name, seconds in best.items()}


def measure(bundle_dir: Path, mesh: Path, points: int, executor, rng) -> dict:
    bundle = read_bundle(bundle_dir)
    o3d, scene, vertices, triangles = load_scene(mesh)
    network = SdfModel(bundle, executor, EngineConfig(far_field="network"))
    cover = SdfModel(bundle, executor)
    network.warm(timeout=None)
    started = time.perf_counter()
    states = cover.warm(timeout=None)
    warm_seconds = time.perf_counter() - started
    scale, center = network.scale, network.center

    def mesh_sdf(world):
        return scene.compute_signed_distance(o3d.core.Tensor(world.astype(np.float32))).numpy().astype(np.float64)

    uniform = center + scale * rng.uniform(-1.1, 1.1, size=(points, 3))
    truth = mesh_sdf(uniform) / scale
    values = {"network": network.value(uniform) / scale, "cover": cover.value(uniform) / scale}
    far = np.abs(truth) > FAR
    errors = {}
    for name, value in values.items():
        relative = np.abs(np.abs(value[far]) - np.abs(truth[far])) / np.abs(truth[far])
        errors[name] = (float(np.median(relative)), float(np.percentile(relative, 99)),
                        float(np.mean(np.abs(value[far]) > np.abs(truth[far]) + 1e-3)))
    near = surface_samples(vertices, triangles, points, rng) + rng.normal(scale=0.01 * scale, size=(points, 3))
    half = points // 2
    centres = np.concatenate([uniform[:half], surface_samples(vertices, triangles, points - half, rng)
                              + rng.normal(scale=0.02 * scale, size=(points - half, 3))])
    spheres = np.column_stack([centres, scale * rng.uniform(0.01, 0.05, size=points)])
    truly_free = mesh_sdf(centres) > spheres[:, 3]
    certified = {name: model.clearance(spheres)[1] for name, model in (("network", network), ("cover", cover))}
    # the mesh is not F's zero set, but a sphere certified free while reaching 1e-3 into the mesh would be news
    violations = {name: int(np.sum(flags & (mesh_sdf(centres) < spheres[:, 3] - 1e-3 * scale)))
                  for name, flags in certified.items()}
    rates = {"uniform": best_rate({"network": network.value, "cover": cover.value}, uniform, points),
             "near": best_rate({"network": network.value, "cover": cover.value}, near, points),
             "clearance": best_rate({"network": network.clearance, "cover": cover.clearance}, spheres, points)}
    return {"bundle": str(bundle_dir), "mesh": mesh.stem, "far_points": int(far.sum()), "errors": errors,
            "far_field": states["far_field"], "warm_seconds": warm_seconds, "rates": rates,
            "certified": {name: float(flags[truly_free].mean()) for name, flags in certified.items()},
            "violations": violations}


def render(rows, args) -> str:
    lines = [f"`python bench/far_field.py ... --points {args.points}` ({args.threads} query threads; best of "
             f"{ROUNDS} interleaved; normalised units). G = sign(F) max(|F|, D).", "",
             "| mesh | far points | F: median / p99 rel. error, over by 1e-3 | G: median / p99, over by 1e-3 | "
             "far field build s, MB | value uniform M/s, G/F | value near M/s, G/F | clearance M/s, G/F | "
             "truly free certified, F -> G | certified but 1e-3 into the mesh, F / G |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for row in rows:
        f, g = row["errors"]["network"], row["errors"]["cover"]
        far = row["far_field"]
        rates = row["rates"]

        def rate(kind):
            cover, network = rates[kind]["cover"], rates[kind]["network"]
            return f"{cover / 1e6:.3f} ({cover / network:.2f}x)"

        lines.append(f"| {row['mesh']} | {row['far_points']:,} | {f[0]:.3f} / {f[1]:.3f}, {f[2]:.2%} | "
                     f"{g[0]:.3f} / {g[1]:.3f}, {g[2]:.2%} | {far.get('seconds', float('nan')):.2f}, "
                     f"{far.get('bytes', 0) / 1e6:.1f} | {rate('uniform')} | {rate('near')} | {rate('clearance')} | "
                     f"{row['certified']['network']:.1%} -> {row['certified']['cover']:.1%} | "
                     f"{row['violations']['network']} / {row['violations']['cover']} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("pairs", nargs="+", help="BUNDLE_DIR MESH pairs")
    parser.add_argument("--points", type=int, default=200_000)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", type=Path)
    args = parser.parse_args(argv)
    if len(args.pairs) % 2:
        parser.error("give BUNDLE_DIR MESH pairs")
    rng = np.random.default_rng(args.seed)
    rows = []
    with ThreadPoolExecutor(args.threads) as executor:
        for bundle_dir, mesh in zip(args.pairs[::2], args.pairs[1::2]):
            rows.append(measure(Path(bundle_dir), Path(mesh), args.points, executor, rng))
            print(rows[-1], flush=True)
    report = render(rows, args)
    print(report)
    if args.output:
        args.output.write_text(report)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
