"""Measure fitted bundles, of any format, against their meshes with the service's engine.

    python bench/bundle_quality.py bench/out/ogre-default:ogre OLD_DIR/ogre-default:ogre ...

Each argument is BUNDLE_DIR:MESH_NAME (a mesh of ../shared/meshes). Prints one JSON line per bundle:
|F| on fresh surface samples, overestimation (share of uniform points of the padded box where |F| > |SDF| +
1e-3, the exact signed distance from libigl and winding numbers as the reference), the detail centres whose
support holds a fresh surface point (what a query near the surface sums, over every level), and K. It lets
bundles fitted by earlier code, which did not record the last two, be compared with today's in one process.
Normalised units (longest bbox side = 2).
"""

from __future__ import annotations

import json
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

from lipsdf.service.core.bundle import read_bundle  # noqa: E402
from lipsdf.service.core.engine import SdfModel  # noqa: E402
from lipsdf.service.core.mesh_input import load_mesh  # noqa: E402
from lipsdf.worker.quality import OVERESTIMATION_SLACK, signed_mesh_distance  # noqa: E402
from lipsdf.worker.sampling import BOX_PADDING, sample_surface  # noqa: E402

SAMPLES = 50_000


def measure(bundle_dir: Path, mesh_name: str) -> dict:
    mesh = load_mesh(ROOT.parent / "shared" / "meshes" / f"{mesh_name}.obj")
    bundle = read_bundle(bundle_dir)
    rng = np.random.default_rng(0)
    with ThreadPoolExecutor(2) as pool:
        model = SdfModel(bundle, pool)
        surface = sample_surface(mesh.trimesh, SAMPLES, rng)
        box = rng.uniform(-1.0 - BOX_PADDING, 1.0 + BOX_PADDING, size=(SAMPLES, 3))
        surface_value = model.value(mesh.center + mesh.scale * surface) / mesh.scale
        box_value = model.value(mesh.center + mesh.scale * box) / mesh.scale
        neighbours = model.detail.neighbour_count(surface[:20_000])
    reference = signed_mesh_distance(mesh.trimesh, box)
    return {
        "bundle": str(bundle_dir), "mesh": mesh_name, "format_version": bundle.manifest["format_version"],
        "levels": len(bundle.levels), "centres": int(bundle.weights.shape[0]),
        "surface_abs_F_mean": float(np.abs(surface_value).mean()),
        "surface_abs_F_p99": float(np.quantile(np.abs(surface_value), 0.99)),
        "overestimation": float(np.mean(np.abs(box_value) > np.abs(reference) + OVERESTIMATION_SLACK)),
        "sign_agreement": float(np.mean((box_value < 0) == (reference < 0))),
        "neighbours_near_surface_mean": float(neighbours.mean()),
        "neighbours_near_surface_p99": float(np.quantile(neighbours, 0.99)),
        "K": bundle.lipschitz_bound,
    }


def main(argv: list[str]) -> int:
    if not argv:
        print(__doc__, file=sys.stderr)
        return 2
    for item in argv:
        bundle_dir, mesh_name = item.rsplit(":", 1)
        print(json.dumps(measure(Path(bundle_dir), mesh_name)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
