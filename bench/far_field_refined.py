"""The far field's D from the cover's crossed leaves refined K levels (a measurement; not what the engine builds).

    python bench/far_field_refined.py BUNDLE_DIR MESH [--levels 1] [--points 200000]

Splits each possibly crossed leaf of the model's zero-set cover into octants, certifies each child as the
cover certifies its cells (F at its centre, the engine's zero-free radius against its half-diagonal), keeps
the uncertified and splits again, ``--levels`` times; then sets D at every corner of the far field's grid
to the distance to the kept cubes (a k-d tree of their centres: the exact box distance to the 8 nearest, the
9th centre's distance less a half-diagonal for the rest; never below today's D) and reports, against Open3D's
signed distance on uniform points of the padded box, the median and p99 relative error of G = sign(F) max(|F|, D)
where |SDF| > 0.1, and the share over it by 1e-3, with today's far field and the refined one, and the build
seconds of each step. bench/results/query.md, session 25.
"""

from __future__ import annotations

import argparse
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lipsdf.service.core.bundle import read_bundle  # noqa: E402
from lipsdf.service.core.engine import SdfModel  # noqa: E402
from lipsdf.service.core.nearest_point_search import crossed_leaves  # noqa: E402
from lipsdf.service.core.zero_set_cover import OCTANTS, _certify  # noqa: E402
from query import load_scene  # noqa: E402 - bench/ is the script's directory

FAR = 0.1
NEAREST = 8


def refine(model: SdfModel, levels: int) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Lower corners and sides of the crossed leaves' descendants not certified free, ``levels`` splits deep."""
    def value(x):
        return model._map_chunks(lambda chunk: (model.field(chunk),), x)[0]

    def radius(x, abs_value, values):
        return model._map_chunks(lambda c, a, v: (model.zero_free_radius(c, a, (v, model._network(c, False))),),
                                 x, abs_value, values)[0]

    lower, size = crossed_leaves(model.zero_set_cover())
    log = [f"{len(size):,} crossed leaves"]
    started = time.perf_counter()
    for level in range(levels):
        size = np.repeat(size / 2.0, 8)
        lower = (lower[:, None, :] + size.reshape(-1, 8)[:, :, None] * OCTANTS[None]).reshape(-1, 3)
        kept = np.zeros(len(size), dtype=bool)
        for width in np.unique(size):
            rows = np.flatnonzero(size == width)
            _, sign = _certify(lower[rows] + 0.5 * width, 0.5 * np.sqrt(3.0) * width, value, radius)
            kept[rows] = sign == 0
        log.append(f"level {level + 1}: {int(kept.sum()):,} of {len(kept):,} kept "
                   f"({time.perf_counter() - started:.1f} s)")
        lower, size = lower[kept], size[kept]
    return lower, size, log


def refined_corners(far, lower: np.ndarray, size: np.ndarray) -> tuple[np.ndarray, float]:
    """The far field's corner table with D the distance to the given cubes where that is larger; seconds."""
    started = time.perf_counter()
    corners = far._corners
    index = np.stack(np.meshgrid(*[np.arange(n) for n in corners.shape], indexing="ij"), -1).reshape(-1, 3)
    position = far._lo + index * far._cell
    today = corners.reshape(-1).astype(np.float64)
    rows = np.flatnonzero(today > 0.0)
    distance, nearest = cKDTree(lower + 0.5 * size[:, None]).query(position[rows], k=NEAREST + 1, workers=-1)
    best = np.full(len(rows), np.inf)
    for m in range(NEAREST):
        low = lower[nearest[:, m]]
        gap = np.maximum(np.maximum(low - position[rows], position[rows] - (low + size[nearest[:, m], None])), 0.0)
        best = np.minimum(best, np.linalg.norm(gap, axis=1))
    tighter = today.copy()
    tighter[rows] = np.maximum(today[rows], np.minimum(best, distance[:, NEAREST] - 0.5 * np.sqrt(3.0) * size.max()))
    stored = tighter.astype(np.float32)
    stored = np.where(stored.astype(np.float64) > tighter, np.nextafter(stored, np.float32(-np.inf)), stored)
    return stored.reshape(corners.shape), time.perf_counter() - started


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("bundle", type=Path)
    parser.add_argument("mesh", type=Path)
    parser.add_argument("--levels", type=int, default=1)
    parser.add_argument("--points", type=int, default=200_000)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    rng = np.random.default_rng(0)
    with ThreadPoolExecutor(args.threads) as executor:
        model = SdfModel(read_bundle(args.bundle), executor)
        model.warm(timeout=None)
        far = model._far_field.get(wait=True)
        lower, size, log = refine(model, args.levels)
        corners, corner_seconds = refined_corners(far, lower, size)
        o3d, scene, _, _ = load_scene(args.mesh)
        uniform = model.center + model.scale * rng.uniform(-1.1, 1.1, size=(args.points, 3))
        truth = scene.compute_signed_distance(o3d.core.Tensor(uniform.astype(np.float32))).numpy() / model.scale
        far_points = np.abs(truth) > FAR

        def errors(values):
            relative = np.abs(np.abs(values[far_points]) - np.abs(truth[far_points])) / np.abs(truth[far_points])
            over = np.mean(np.abs(values[far_points]) > np.abs(truth[far_points]) + 1e-3)
            return f"median {np.median(relative):.3f}, p99 {np.percentile(relative, 99):.3f}, over by 1e-3 {over:.2%}"

        today = errors(model.value(uniform) / model.scale)
        far._corners = corners
        refined = errors(model.value(uniform) / model.scale)
    print("; ".join(log) + f"; corner distances {corner_seconds:.1f} s")
    print(f"G today: {today}")
    print(f"G refined {args.levels} level(s): {refined}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
