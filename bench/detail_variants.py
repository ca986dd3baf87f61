"""Refit only the detail field of fitted bundles, under config variants, on each bundle's own network.

    python bench/detail_variants.py --preset default --bundles bench/out/network/beast-default-64x6:beast ... \
        --variant '{}' --variant '{"zero_set_anchors": true}' [--output bench/results/detail-variants.md]

Each BUNDLE:MESH pairs a bundle directory with a mesh of ../shared/meshes. The network is read from the bundle
and kept; the detail field is fitted again with the preset plus each variant (same seed), then measured with
the fit's quality report (a variant's "_constants" sets module constants of the fit for its run, to study a
design constant before it becomes an option). Training is the costly part of a fit, so this isolates what a detail-field setting
buys in a fraction of the time. Prints one JSON line per (bundle, variant) and writes a table. With ``--save
DIR`` each refitted field is also written as a bundle, DIR/<bundle>-<variant number>, on the source bundle's
network and manifest (its detail section and K replaced; quality figures are the source's), for
bench/compare_queries.py to time against the source.
Normalised units (longest bbox side = 2).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

from lipsdf.service.core.bundle import read_bundle, write_bundle  # noqa: E402
from lipsdf.service.core.engine import build_value_only_network  # noqa: E402
from lipsdf.service.core.fit_config import preset  # noqa: E402
from lipsdf.service.core.mesh_input import load_mesh  # noqa: E402
from lipsdf.worker import detail as detail_fit  # noqa: E402
from lipsdf.worker.export import onnx_session  # noqa: E402
from lipsdf.worker.fit import Reporter, _onnx_field, _step_bound, bundle_levels, fit_detail_field  # noqa: E402
from lipsdf.worker.quality import quality_report  # noqa: E402


# A variant's key for module constants of the fit to set for its run ({"module.NAME": value}): a study of a
# design constant before it becomes an option, e.g. {"_constants": {"lipsdf.worker.coarse_levels.OFFSET": 0.4}}.
CONSTANTS_KEY = "_constants"


@contextlib.contextmanager
def module_constants(constants: dict):
    """Set ``{"package.module.NAME": value}`` for the duration, then restore each."""
    saved = []
    try:
        for dotted, value in constants.items():
            module_name, name = dotted.rsplit(".", 1)
            module = importlib.import_module(module_name)
            if not hasattr(module, name):
                raise SystemExit(f"{module_name} has no constant {name}")
            saved.append((module, name, getattr(module, name)))
            setattr(module, name, value)
        yield
    finally:
        for module, name, value in reversed(saved):
            setattr(module, name, value)


def save_refitted(source, fit, destination: Path) -> None:
    """The source bundle with its detail field replaced by ``fit`` (no preview, no stale quality claims)."""
    centers, weights, levels = bundle_levels(fit)
    manifest = {key: value for key, value in source.manifest.items() if key not in ("format_version", "quality")}
    detail = {key: value for key, value in manifest["detail"].items()
              if key not in ("sha256", "file", "bytes", "encoding", "count", "bytes_per_center")}
    largest = max(level["sigma_normalised"] for level in levels)
    detail.update(kernel=fit.kernel, levels=levels, sigma_normalised=largest, sigma_world=largest * source.scale,
                  fine_sigma_normalised=fit.sigma, mean_neighbours=fit.mean_neighbours)
    manifest.update(detail=detail, lipschitz_bound=fit.lipschitz_bound,
                    name=destination.name, quality={"note": f"detail refitted on {source.path}"})
    write_bundle(destination, manifest, source.network, centers, weights)


def measure(bundle_dir: Path, mesh_name: str, preset_name: str, variant: dict, save: Path | None = None) -> dict:
    mesh = load_mesh(ROOT.parent / "shared" / "meshes" / f"{mesh_name}.obj")
    source = read_bundle(bundle_dir)
    network = source.network
    field = _onnx_field(onnx_session(network, threads=2), onnx_session(build_value_only_network(network), threads=2))
    options = {key: value for key, value in variant.items() if key != CONSTANTS_KEY}
    config = preset(preset_name).replace(**options)
    rng = np.random.default_rng(config.seed)
    started = time.perf_counter()
    with module_constants(variant.get(CONSTANTS_KEY, {})):
        fit = fit_detail_field(mesh, field, config, rng, Reporter())
    detail_s = time.perf_counter() - started
    detail = fit.detail()
    quality = quality_report(mesh.trimesh, detail_fit.plus_detail(field, detail), field, detail,
                             _step_bound(detail, fit.lipschitz_bound), rng, samples=config.quality_samples,
                             tolerance=config.solver_tolerance)
    if save is not None:
        save_refitted(source, fit, save)
    rounds = (fit.zero_set_refinement or {}).get("added", [])
    return {
        "bundle": str(bundle_dir), "mesh": mesh_name, "variant": variant, "detail_s": detail_s,
        "centres": int(len(fit.centers)), "anchors": int(sum(r.get("anchors", 0) for r in rounds)),
        "mean": quality["surface_abs_F"]["mean"], "p99": quality["surface_abs_F"]["p99"],
        "zero_set_p99": quality["zero_set_to_mesh"]["p99"], "zero_set_max": quality["zero_set_to_mesh"]["max"],
        "distance": quality["surface_distance_estimate"]["mean"],
        "overestimation": quality["overestimation"]["fraction"], "sign": quality["sign_agreement"],
        "neighbours": quality["neighbours_near_surface"]["mean"], "K": fit.lipschitz_bound,
        "meaningful_mean": quality["where_meaningful"]["surface_abs_F"]["mean"],
        "meaningful_distance": quality["where_meaningful"]["surface_distance_estimate"]["mean"],
        "meaningful_zero_set_p99": quality["where_meaningful"]["zero_set_to_mesh"]["p99"],
        "coarse": [(level.record["sigma_normalised"], level.record["count"]) for level in fit.coarse_levels],
    }


def report(rows: list[dict], preset_name: str, path: Path) -> None:
    lines = [
        "| mesh | bundle | variant | detail s | centres | anchors | mean / p99 \\|F\\| | zero set p99 / max | "
        "\\|F\\|/\\|grad F\\| | where meaningful: mean \\|F\\| / \\|F\\|/\\|grad F\\| / zero set p99 | "
        "coarse levels: sigma (centres) | overest. | neigh. near | K |",
        "|" + "---|" * 14,
    ]
    for r in rows:
        lines.append(
            f"| {r['mesh']} | {Path(r['bundle']).name} | `{json.dumps(r['variant'])}` | {r['detail_s']:.0f} | "
            f"{r['centres']:,} | {r['anchors']} | {r['mean']:.2g} / {r['p99']:.2g} | "
            f"{r['zero_set_p99']:.2g} / {r['zero_set_max']:.2g} | {r['distance']:.2g} | "
            f"{r['meaningful_mean']:.2g} / {r['meaningful_distance']:.2g} / {r['meaningful_zero_set_p99']:.2g} | "
            f"{', '.join(f'{sigma:.3g} ({count:,})' for sigma, count in r['coarse']) or '-'} | "
            f"{100 * r['overestimation']:.3f}% | {r['neighbours']:.0f} | {r['K']:.0f} |")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(f"`python bench/detail_variants.py --preset {preset_name}` (detail field refitted on each "
                    "bundle's network; normalised units)\n\n" + "\n".join(lines) + "\n")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="default")
    parser.add_argument("--bundles", nargs="+", required=True, metavar="BUNDLE_DIR:MESH")
    parser.add_argument("--variant", action="append", type=json.loads, default=[],
                        help="JSON object of config changes; repeat (default: the preset alone)")
    parser.add_argument("--output", type=Path, default=ROOT / "bench" / "results" / "detail-variants.md")
    parser.add_argument("--save", type=Path, help="also write each refitted field as a bundle under this folder")
    args = parser.parse_args(argv)
    rows = []
    for item in args.bundles:
        bundle_dir, mesh_name = item.rsplit(":", 1)
        for number, variant in enumerate(args.variant or [{}]):
            save = None if args.save is None else args.save / f"{Path(bundle_dir).name}-{number}"
            rows.append(measure(Path(bundle_dir), mesh_name, args.preset, variant, save))
            print(json.dumps(rows[-1]), flush=True)
            report(rows, args.preset, args.output)
    return 0


if __name__ == "__main__":
    sys.exit(main())
