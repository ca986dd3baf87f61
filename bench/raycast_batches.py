"""Raycast latency per request size, on one thread: what a client sending a few rays at a time waits for.

    python bench/raycast_batches.py BUNDLE_DIR [BUNDLE_DIR ...] [--batches 1 100 10000]

A march runs until its slowest ray ends, at a fixed cost of numpy calls per step whatever the number of rays
still marching, so small requests pay for the bookkeeping, not for the arithmetic. Each bundle's engine runs
its chunks inline (one thread, cover built first); rays from N(0, 2^2) origins toward the model's centre.
The baseline is session 14's `DetailField.nearest_center_lower_bound` (numpy calls on the step's points),
swapped in and out in the same process, interleaved, best of three; the hits must be identical.
"""

from __future__ import annotations

import argparse
import sys
import time
from concurrent.futures import Executor, Future
from pathlib import Path

import numpy as np

from lipsdf.service.core import detail as detail_module
from lipsdf.service.core.bundle import read_bundle
from lipsdf.service.core.engine import SdfModel


class InlineExecutor(Executor):
    def submit(self, fn, /, *args, **kwargs):
        future = Future()
        future.set_result(fn(*args, **kwargs))
        return future


def numpy_lower_bound(self, points):
    """Session 14's form of DetailField.nearest_center_lower_bound (the baseline)."""
    points = np.asarray(self._check_points(points), dtype=np.float64)
    if not self.count:
        return np.full(points.shape[0], np.inf)
    with self._coarse_lock:
        if self._coarse is None:
            self._coarse = self._build_coarse_distances()
    lo, hi, cell, dims, distances = self._coarse
    clamped = np.clip(points, lo, hi)
    outside = np.linalg.norm(points - np.clip(points, self._tree.mins, self._tree.maxes), axis=1)
    index = np.minimum(np.floor((clamped - lo) / cell).astype(np.int64), dims - 1)
    centre = lo + (index + 0.5) * cell
    lower = distances[index[:, 0], index[:, 1], index[:, 2]] - np.linalg.norm(points - centre, axis=1)
    return np.maximum(np.maximum(lower, outside), 0.0)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("bundles", nargs="+", type=Path)
    parser.add_argument("--batches", nargs="+", type=int, default=[1, 100, 10_000])
    args = parser.parse_args(argv)
    today = detail_module.DetailField.nearest_center_lower_bound
    print("| bundle | rays a request | baseline ms | today ms | ratio |")
    print("|---|---|---|---|---|")
    for path in args.bundles:
        bundle = read_bundle(path)
        model = SdfModel(bundle, InlineExecutor())
        model.warm(timeout=None)
        rng = np.random.default_rng(0)
        rays = {}
        for n in args.batches:
            origins = bundle.center + bundle.scale * rng.normal(size=(n, 3)) * 2.0
            rays[n] = (origins, bundle.center - origins)
        best: dict[tuple[str, int], float] = {}
        reference = {}
        for _ in range(3):
            for label, implementation in (("baseline", numpy_lower_bound), ("today", today)):
                detail_module.DetailField.nearest_center_lower_bound = implementation
                for n, (origins, directions) in rays.items():
                    repeats = max(1, 2000 // n)
                    started = time.perf_counter()
                    for _ in range(repeats):
                        answer = model.raycast(origins, directions)
                    seconds = (time.perf_counter() - started) / repeats
                    best[label, n] = min(best.get((label, n), np.inf), seconds)
                    if n in reference and not np.array_equal(reference[n], answer[1], equal_nan=True):
                        raise SystemExit(f"{path}: {label} hits differ from the baseline's at {n} rays")
                    reference.setdefault(n, answer[1])
        detail_module.DetailField.nearest_center_lower_bound = today
        for n in args.batches:
            base, now = best["baseline", n], best["today", n]
            print(f"| {path.name} | {n:,} | {base * 1e3:.2f} | {now * 1e3:.2f} | {base / now:.2f}x |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
