"""The network's cost frontier: accuracy against query cost over a grid of network sizes, detail field on top.

    python bench/network_frontier.py [--preset default] [--widths 32 48 64 96 128] [--depths 4 6 8 10]
                                     [--networks 32x4 64x6 128x10] [--rows RUN.jsonl ...]
                                     [--meshes spot fandisk ...] [--output bench/results/network.md]

Each (mesh, width, depth) is fitted with the preset (everything else as the preset has it) into
bench/out/network/<mesh>-<width>x<depth>, then measured in one process:

- accuracy from the bundle's quality report: mean and p99 |F| on fresh surface samples, zero set p99,
  |F|/|grad F|, overestimation, far-field relative error; sigma, neighbours near the surface, K;
- fit time and bundle size;
- in-process throughput (2 query threads) near the surface (area-uniform surface samples + N(0, 0.01^2)
  normalised noise) of value, gradient, closest point, raycast (rays aimed at surface points from 0.3 away)
  and clearance (radius 0.02).

Each row is also printed as a JSON line; ``--rows`` renders the table and plot from such lines (runs split
over several processes) without fitting. One table per preset, and one plot per mesh (mean |F| against the time of a value query near the surface)
in bench/results/network.png. Lengths normalised.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from lipsdf.service.core.bundle import read_bundle  # noqa: E402
from lipsdf.service.core.engine import EngineConfig, SdfModel  # noqa: E402
from lipsdf.service.core.fit_config import preset  # noqa: E402
from lipsdf.worker.fit import Reporter, fit_file  # noqa: E402
from query import surface_samples  # noqa: E402

SHARED_MESHES = ROOT.parent / "shared" / "meshes"
GOALS = {"mean": 3e-5, "p99": 3e-4, "zero_set_p99": 1e-3, "distance": 4e-5}


def throughput(bundle_dir: Path, mesh_path: Path, executor, points: int, rng) -> dict:
    """Queries per second near the surface, in process."""
    import trimesh

    bundle = read_bundle(bundle_dir)
    model = SdfModel(bundle, executor, EngineConfig())
    mesh = trimesh.load(mesh_path, force="mesh")
    base = surface_samples(np.asarray(mesh.vertices), np.asarray(mesh.faces), points, rng)
    near = base + rng.normal(scale=0.01 * bundle.scale, size=base.shape)
    direction = rng.normal(size=base.shape)
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    origins = base + 0.3 * bundle.scale * direction
    spheres = np.column_stack([near, np.full(len(near), 0.02 * bundle.scale)])
    model.zero_set_cover(wait=True)
    rates = {}
    for name, call, rows in (("value", lambda: model.value(near), len(near)),
                             ("gradient", lambda: model.gradient(near), len(near)),
                             ("closest", lambda: model.closest_point(near[: points // 10]), points // 10),
                             ("raycast", lambda: model.raycast(origins[: points // 10], -direction[: points // 10]),
                              points // 10),
                             ("clearance", lambda: model.clearance(spheres), len(spheres))):
        call()
        best = np.inf
        for _ in range(2):
            started = time.perf_counter()
            call()
            best = min(best, time.perf_counter() - started)
        rates[name] = rows / best
    return rates


def run(mesh: str, width: int, depth: int, preset_name: str, out: Path, executor, points: int) -> dict:
    destination = out / f"{mesh}-{preset_name}-{width}x{depth}"
    # the size asked for is the size measured: no fallback to a larger network
    config = preset(preset_name).replace(width=width, layers=depth, network_fallback=(), preview=False)
    started = time.perf_counter()
    fit_file(SHARED_MESHES / f"{mesh}.obj", destination, config, reporter=Reporter())
    wall = time.perf_counter() - started
    manifest = read_bundle(destination).manifest
    quality, detail = manifest["quality"], manifest["detail"]
    rates = throughput(destination, SHARED_MESHES / f"{mesh}.obj", executor, points, np.random.default_rng(0))
    return {
        "mesh": mesh, "width": width, "depth": depth, "parameters": manifest["network"]["parameters"],
        "wall_s": wall, "training_s": manifest["fit"]["timings_s"].get("training"),
        "mean": quality["surface_abs_F"]["mean"], "p99": quality["surface_abs_F"]["p99"],
        "zero_set_p99": quality["zero_set_to_mesh"]["p99"], "distance": quality["surface_distance_estimate"]["mean"],
        "overestimation": (quality.get("overestimation") or {}).get("fraction"),
        "far": quality["far_field_relative_error"]["mean"], "network_f_mean": quality["network_surface_abs_f"]["mean"],
        "sigma": detail.get("fine_sigma_normalised", detail["sigma_normalised"]),
        "neighbours": (quality.get("neighbours_near_surface") or {}).get("mean"), "K": manifest["lipschitz_bound"],
        "bundle_bytes": quality["bundle_bytes"], "network_bytes": manifest["network"]["bytes"], **rates,
    }


def meets(row: dict) -> bool:
    return all(row[key] is not None and row[key] <= goal for key, goal in GOALS.items())


def report(rows: list[dict], preset_name: str, path: Path) -> None:
    lines = [
        "# The network's cost frontier",
        "",
        f"`python bench/network_frontier.py --preset {preset_name}` (2 cores). Accuracy from each bundle's quality "
        "report (normalised units); throughput in process, 2 query threads, near the surface (k/s).",
        "Goals (issue 12's, for `default`): mean |F| <= 3e-5, p99 <= 3e-4, zero set p99 <= 1e-3, |F|/|grad F| "
        "<= 4e-5.",
        "",
        "| mesh | layers x width | parameters | fit s | network mean \\|f\\| | mean / p99 \\|F\\| | zero set p99 | "
        "\\|F\\|/\\|grad F\\| | overest. | far rel. err | sigma | neigh. near | K | network KB | bundle KB | "
        "value | gradient | closest | raycast | clearance | goals |",
        "|" + "---|" * 21,
    ]
    for r in rows:
        overestimation = "-" if r["overestimation"] is None else f"{100 * r['overestimation']:.2f}%"
        lines.append(
            f"| {r['mesh']} | {r['depth']} x {r['width']} | {r['parameters']:,} | {r['wall_s']:.0f} | "
            f"{r['network_f_mean']:.2g} | {r['mean']:.2g} / {r['p99']:.2g} | {r['zero_set_p99']:.2g} | "
            f"{r['distance']:.2g} | {overestimation} | {r['far']:.2g} | {r['sigma']:.3g} | "
            f"{r['neighbours'] or 0:.0f} | {r['K']:.3g} | {r['network_bytes'] / 1024:.0f} | "
            f"{r['bundle_bytes'] / 1024:.0f} | {r['value'] / 1e3:.0f} | {r['gradient'] / 1e3:.0f} | "
            f"{r['closest'] / 1e3:.1f} | {r['raycast'] / 1e3:.1f} | {r['clearance'] / 1e3:.0f} | "
            f"{'all' if meets(r) else '-'} |")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")


def plot(rows: list[dict], path: Path) -> None:
    """Per mesh, mean |F| (top) and zero set p99 (bottom) against the time of a value query near the surface."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    meshes = sorted({r["mesh"] for r in rows})
    figure, axes = plt.subplots(2, len(meshes), figsize=(3.6 * len(meshes), 6.4), dpi=100, squeeze=False)
    for column, mesh in enumerate(meshes):
        for axis, key, label in ((axes[0, column], "mean", "mean |F| on the surface"),
                                 (axes[1, column], "zero_set_p99", "zero set to mesh, p99")):
            for r in (r for r in rows if r["mesh"] == mesh):
                axis.scatter(1e6 / r["value"], r[key], color="tab:blue")
                axis.annotate(f"{r['depth']}x{r['width']}", (1e6 / r["value"], r[key]), fontsize=7)
            axis.axhline(GOALS[key], color="grey", linestyle=":")
            axis.set_yscale("log")
            axis.set_ylabel(label)
            axis.set_xlabel("µs per value query near the surface")
        axes[0, column].set_title(mesh)
    figure.tight_layout()
    figure.savefig(path)
    plt.close(figure)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="default")
    parser.add_argument("--widths", type=int, nargs="+", default=[32, 48, 64, 96, 128])
    parser.add_argument("--depths", type=int, nargs="+", default=[4, 6, 8, 10])
    parser.add_argument("--networks", nargs="+", metavar="WIDTHxDEPTH",
                        help="explicit networks (e.g. 32x4 64x6 128x10) instead of --widths x --depths")
    parser.add_argument("--meshes", nargs="+", default=sorted(p.stem for p in SHARED_MESHES.glob("*.obj")))
    parser.add_argument("--points", type=int, default=100_000)
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "out" / "network")
    parser.add_argument("--output", type=Path, default=ROOT / "bench" / "results" / "network.md")
    parser.add_argument("--rows", type=Path, nargs="+",
                        help="JSON-lines files of rows printed by earlier runs: render their table and plot, fit nothing")
    args = parser.parse_args(argv)
    if args.rows:
        rows = [json.loads(line) for path in args.rows for line in path.read_text().splitlines()
                if line.startswith("{")]
        report(rows, args.preset, args.output)
        plot(rows, args.output.with_suffix(".png"))
        return 0
    rows = []
    with ThreadPoolExecutor(2) as executor:
        for mesh in args.meshes:
            grid = ([tuple(int(n) for n in network.split("x")) for network in args.networks] if args.networks
                    else [(width, depth) for width in args.widths for depth in args.depths])
            for width, depth in grid:
                try:
                    rows.append(run(mesh, width, depth, args.preset, args.out, executor, args.points))
                except Exception as exc:  # a refused mesh (a flat sheet) is reported, not fatal
                    print(f"{mesh} {width}x{depth}: {exc.__class__.__name__}: {exc}", file=sys.stderr)
                    break
                print(json.dumps(rows[-1]), flush=True)
                report(rows, args.preset, args.output)
    if rows:
        plot(rows, args.output.with_suffix(".png"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
