"""Fit the shared meshes with the presets and write bench/results/fit.md.

    python bench/fit.py                                   # fast + default on every mesh in ../shared/meshes
    python bench/fit.py --presets default --meshes spot   # a subset
    python bench/fit.py --variant bf16=1 --variant blue_noise=0 --meshes stanford-bunny --presets default

Each ``--variant key=value`` adds a run of every preset with that config change (bf16 autocast, plain
random centres, ...), so ablations are measured in the same process as their baseline. Bundles go to
bench/out/<mesh>-<preset>[-variant] (git-ignored). Numbers are normalised units (longest bbox side = 2)
unless marked world.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lipsdf.service.core.fit_config import preset  # noqa: E402
from lipsdf.service.core.mesh_input import MeshError  # noqa: E402
from lipsdf.worker.fit import Reporter, fit_file  # noqa: E402

SHARED_MESHES = ROOT.parent / "shared" / "meshes"
MESHES = tuple(sorted(path.stem for path in SHARED_MESHES.glob("*.obj")))
# issue 12's goals for `default` (normalised units)
GOALS = {"surface_mean": 3e-5, "surface_p99": 3e-4, "zero_set_p99": 1e-3, "sign": 0.999, "overestimation": 1e-3,
         "distance_mean": 4e-5, "neighbours": 60}


def _parse_variant(text: str) -> tuple[str, dict]:
    changes = {}
    for item in text.split(","):
        key, value = item.split("=")
        changes[key] = json.loads(value.lower()) if value.lower() in {"true", "false"} else json.loads(value)
    if "bf16" in changes or "blue_noise" in changes or "groupsort" in changes:
        changes = {k: bool(v) if k in {"bf16", "blue_noise", "groupsort"} else v for k, v in changes.items()}
    return text.replace("=", "").replace(",", "-"), changes


def run(mesh_name: str, preset_name: str, label: str, changes: dict, out_dir: Path) -> dict:
    config = preset(preset_name).replace(**changes)
    destination = out_dir / f"{mesh_name}-{preset_name}{'-' + label if label else ''}"
    started = time.perf_counter()
    def log(stage, fraction, overall, message):
        if stage != "detail" or fraction in (0.0, 0.35, 0.95):
            print(f"  [{time.perf_counter() - started:7.1f}s] {stage} {message}", file=sys.stderr, flush=True)

    try:
        result = fit_file(SHARED_MESHES / f"{mesh_name}.obj", destination, config, reporter=Reporter(log))
    except MeshError as exc:
        return {"mesh": mesh_name, "preset": preset_name, "variant": label or "-", "refused": str(exc)}
    wall = time.perf_counter() - started
    manifest = result.bundle.manifest
    import trimesh

    # the size the bundle is to beat: the same mesh as binary PLY (trimesh's export)
    ply_bytes = len(trimesh.load(SHARED_MESHES / f"{mesh_name}.obj", force="mesh").export(file_type="ply"))
    fit, quality, detail = manifest["fit"], manifest["quality"], manifest["detail"]
    levels = detail.get("levels", [])
    return {
        "mesh": mesh_name, "preset": preset_name, "variant": label or "-",
        "faces": manifest["source"]["faces"], "watertight": manifest["source"]["watertight"],
        "wall_s": wall, "timings_s": fit["timings_s"],
        "grad_f_surface_mean": fit["training"]["surface_grad_norm"]["mean"],
        "distance_max": fit["projection"]["distance_normalised"]["max"],
        "distance_p99": fit["projection"]["distance_normalised"]["p99"],
        "sigma": detail.get("fine_sigma_normalised", detail["sigma_normalised"]), "sigma_rule": detail["sigma_rule"],
        "sigma_max": detail["sigma_normalised"],
        # levels without a role are older bundles' (coarse first, the finest last)
        "coarse_levels": sum(1 for number, level in enumerate(levels)
                             if level.get("role", "fine" if number == len(levels) - 1 else "coarse") == "coarse"),
        "coarse_centres": sum(level["count"] for number, level in enumerate(levels)
                              if level.get("role", "fine" if number == len(levels) - 1 else "coarse") == "coarse"),
        "fine_classes": sum(1 for level in levels if level.get("role") == "fine") or 1,
        "neighbours": detail["mean_neighbours"], "centres": detail["count"],
        "neighbours_near_surface": quality.get("neighbours_near_surface"),
        "overestimation": (quality.get("overestimation") or {}).get("fraction"),
        "detail_bytes": detail["bytes"], "network_bytes": manifest["network"]["bytes"],
        "cg_iterations": fit["solver"]["iterations"],
        "surface": quality["surface_abs_F"], "surface_f": quality["network_surface_abs_f"],
        "surface_distance": quality["surface_distance_estimate"],
        "zero_set": quality["zero_set_to_mesh"], "sign": quality["sign_agreement"],
        "far": quality["far_field_relative_error"], "K": manifest["lipschitz_bound"],
        "bundle_bytes": quality["bundle_bytes"], "ratio": quality["compression_ratio"],
        "ply_bytes": ply_bytes, "encoding": detail.get("encoding", "float32"),
        "meaningful": quality.get("where_meaningful"),
    }


def _g(value) -> str:
    return "-" if value is None else f"{value:.2g}"


def _ply_ratio(row: dict) -> str:
    return f"{row['bundle_bytes'] / row['ply_bytes']:.2f}x" if row.get("ply_bytes") else "-"


def _judged(row: dict) -> tuple[dict, dict, dict]:
    """(surface |F|, |F|/|grad F|, zero set) stats a row is judged by.

    Issue 12 judges the open meshes "where |F| is meaningful": the surface samples where the mesh separates
    inside from outside and the zero set without the points where it leaves them undecided (worker/quality.py).
    A closed mesh is judged on every sample.
    """
    meaningful = row.get("meaningful")
    if row.get("watertight") or not meaningful:
        return row["surface"], row["surface_distance"], row["zero_set"]
    return meaningful["surface_abs_F"], meaningful["surface_distance_estimate"], meaningful["zero_set_to_mesh"]


def _met(row: dict) -> dict[str, bool]:
    """Which of issue 12's goals a `default` row meets."""
    near = row["neighbours_near_surface"] or {}
    surface, distance, zero_set = _judged(row)
    return {
        "mean |F|": surface["mean"] <= GOALS["surface_mean"],
        "p99 |F|": surface["p99"] <= GOALS["surface_p99"],
        "zero set p99": (zero_set["p99"] or 0.0) <= GOALS["zero_set_p99"],
        "sign": row["sign"] >= GOALS["sign"],
        "overest.": row["overestimation"] is not None and row["overestimation"] <= GOALS["overestimation"],
        "|F|/|grad F|": distance["mean"] <= GOALS["distance_mean"],
        "neigh. <= 60": near.get("mean") is not None and near["mean"] <= GOALS["neighbours"],
    }


def _meaningful_cell(row: dict) -> str:
    meaningful = row.get("meaningful")
    if row.get("watertight") or not meaningful:
        return "-"
    zero_set = meaningful["zero_set_to_mesh"]
    return (f"{100 * meaningful['separating_share']:.1f}% / {_g(meaningful['surface_abs_F']['mean'])} / "
            f"{_g(meaningful['surface_distance_estimate']['mean'])} / {_g(zero_set['p99'])} "
            f"({zero_set['undecided_points']})")


def write_report(rows: list[dict], path: Path) -> None:
    lines = [
        "# Fit benchmark",
        "",
        f"`python bench/fit.py` on {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"torch threads = all cores. Lengths in normalised units (longest bbox side = 2).",
        "Goals for `default` (issue 12): mean |F| on the surface <= 3e-5, p99 <= 3e-4, zero-set-to-mesh p99 <= 1e-3, "
        "sign agreement >= 99.9%, overestimation (|F| > |SDF| + 1e-3 on box points) <= 0.1%, |F|/|grad F| mean "
        "<= 4e-5, neighbours per query point near the surface <= 60, wall <= 300 s (ogre 360 s); `fast` <= 90 s. "
        "Open meshes are judged where |F| is meaningful (the surface where the mesh separates inside from outside, "
        "the zero set without the points where it leaves them undecided; worker/quality.py).",
        "",
        "| mesh | preset | variant | wall s | train s | detail s | quality s | max dist | sigma fine / largest | "
        "levels (coarse centres) | neigh. per centre | neigh. near surface mean / p99 | CG it. | "
        "|F| mean / p99 / max | |F|/|grad F| mean / p99 | zero set mean / p99 / max | sign | overest. | "
        "far rel. err mean | K | bundle KB | B per centre | network KB | bundle / binary PLY | "
        "open mesh, where meaningful: separating / mean |F| / |F|/|grad F| / zero set p99 (undecided) | goals met |",
        "|" + "---|" * 26,
    ]
    for r in rows:
        if "refused" in r:
            lines.append(f"| {r['mesh']} | {r['preset']} | {r['variant']} | refused: {r['refused']} |"
                         + " |" * 22)
            continue
        t = r["timings_s"]
        near = r.get("neighbours_near_surface") or {}
        met = _met(r)
        missed = [name for name, ok in met.items() if not ok]
        goals = "all" if not missed else "missed: " + ", ".join(missed)
        overestimation = "-" if r.get("overestimation") is None else f"{100 * r['overestimation']:.2f}%"
        lines.append(
            f"| {r['mesh']} | {r['preset']} | {r['variant']} | {r['wall_s']:.0f} | {t.get('training', 0):.0f} | "
            f"{t.get('detail', 0):.1f} | {t.get('quality', 0):.1f} | {r['distance_max']:.3g} | "
            f"{r['sigma']:.3g} / {r.get('sigma_max', r['sigma']):.3g} | "
            f"{r.get('coarse_levels', 0)} ({r.get('coarse_centres', 0)}) | {r['neighbours']:.0f} | "
            f"{_g(near.get('mean'))} / {_g(near.get('p99'))} | {r['cg_iterations']} | "
            f"{_g(r['surface']['mean'])} / {_g(r['surface']['p99'])} / {_g(r['surface']['max'])} | "
            f"{_g(r['surface_distance']['mean'])} / {_g(r['surface_distance']['p99'])} | "
            f"{_g(r['zero_set']['mean'])} / {_g(r['zero_set']['p99'])} / {_g(r['zero_set']['max'])} | "
            f"{100 * r['sign']:.2f}% | {overestimation} | "
            f"{_g(r['far']['mean'])} | {r['K']:.3g} | {r['bundle_bytes'] / 1024:.0f} | "
            f"{r.get('detail_bytes', 0) / max(r['centres'], 1):.1f} | {r.get('network_bytes', 0) / 1024:.0f} | "
            f"{_ply_ratio(r)} | {_meaningful_cell(r)} | {goals if r['preset'] == 'default' else '-'} |"
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--presets", nargs="+", default=["fast", "default"])
    parser.add_argument("--meshes", nargs="+", default=list(MESHES))
    parser.add_argument("--variant", action="append", default=[], help="key=value[,key=value] config change")
    parser.add_argument("--no-base", action="store_true", help="run only the variants, not the presets as they are")
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "out")
    parser.add_argument("--report", type=Path, default=ROOT / "bench" / "results" / "fit.md")
    parser.add_argument("--json", type=Path, help="also dump the rows as JSON here")
    args = parser.parse_args()
    variants = ([] if args.no_base and args.variant else [("", {})]) + [_parse_variant(v) for v in args.variant]
    rows = []
    for mesh_name in args.meshes:
        for preset_name in args.presets:
            for label, changes in variants:
                rows.append(run(mesh_name, preset_name, label, changes, args.out))
                print(json.dumps(rows[-1]), flush=True)
                write_report(rows, args.report)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
