"""Build the zero-set cover of fitted bundles and measure what it certifies.

    python bench/cover.py BUNDLE_DIR [BUNDLE_DIR ...] [--levels 4 5]

Per bundle and depth: build wall time on all cores (the engine's executor), nodes, leaves free and possibly
crossed, memory, the share of uniform points of the domain box in free leaves, and the raycast throughput with
the cover and with it off (the reference marcher, same rays, same process). Normalised units.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from lipsdf.service.core.bundle import read_bundle
from lipsdf.service.core.engine import EngineConfig, SdfModel


def rays(model: SdfModel, count: int, rng: np.random.Generator):
    """World rays from a sphere around the domain towards uniform points of the normalised [-1, 1]^3."""
    lo, hi = model._domain_lo, model._domain_hi
    center, radius = (lo + hi) / 2, 0.75 * np.linalg.norm(hi - lo)
    directions = rng.normal(size=(count, 3))
    origins = center + radius * directions / np.linalg.norm(directions, axis=1, keepdims=True)
    targets = rng.uniform(-1.0, 1.0, size=(count, 3))
    return model.center + model.scale * origins, targets - origins


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("bundles", type=Path, nargs="+")
    parser.add_argument("--levels", type=int, nargs="+", default=[5])
    parser.add_argument("--rays", type=int, default=20_000)
    args = parser.parse_args(argv)
    with ThreadPoolExecutor(len(os.sched_getaffinity(0))) as executor:
        for path in args.bundles:
            bundle = read_bundle(path)
            reference = SdfModel(bundle, executor, EngineConfig(zero_set_cover=False))
            rng = np.random.default_rng(0)
            origins, directions = rays(reference, args.rays, rng)
            reference.raycast(origins[:100], directions[:100])
            started = time.perf_counter()
            hit_ref = reference.raycast(origins, directions)[0]
            reference_rate = args.rays / (time.perf_counter() - started)
            for levels in args.levels:
                model = SdfModel(bundle, executor, EngineConfig(cover_levels=levels))
                started = time.perf_counter()
                cover = model.zero_set_cover()
                wall = time.perf_counter() - started
                box = rng.uniform(model._domain_lo, model._domain_hi, size=(200_000, 3))
                started = time.perf_counter()
                hit = model.raycast(origins, directions)[0]
                rate = args.rays / (time.perf_counter() - started)
                print(json.dumps({"bundle": str(path), "centres": int(bundle.weights.shape[0]), **cover.describe(),
                                  "build_wall_s": round(wall, 2), "free_share_of_box": float(cover.locate(box).free.mean()),
                                  "rays_per_s": round(rate), "rays_per_s_without_cover": round(reference_rate),
                                  "same_hits": float(np.mean(hit == hit_ref))}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
