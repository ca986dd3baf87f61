"""Raycast latency per request size, on one thread: what a client sending a few rays at a time waits for.

    python bench/raycast_batches.py BUNDLE_DIR [BUNDLE_DIR ...] [--batches 1 100 10000]

A march runs until its slowest ray ends, so small requests pay for each step's fixed cost, not for the
arithmetic. Each bundle's engine runs its chunks inline (one thread, cover built first); rays from N(0, 2^2)
origins toward the model's centre. The baseline is the reference marcher (numpy calls per step,
``EngineConfig(compiled_march=False)``) on the same bundle in the same process, interleaved with the compiled
march (service/core/ray_march.py), best of three; the answers must be identical.
"""

from __future__ import annotations

import argparse
import sys
import time
from concurrent.futures import Executor, Future
from pathlib import Path

import numpy as np

from lipsdf.service.core.bundle import read_bundle
from lipsdf.service.core.engine import EngineConfig, SdfModel


class InlineExecutor(Executor):
    def submit(self, fn, /, *args, **kwargs):
        future = Future()
        future.set_result(fn(*args, **kwargs))
        return future


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("bundles", nargs="+", type=Path)
    parser.add_argument("--batches", nargs="+", type=int, default=[1, 100, 10_000])
    args = parser.parse_args(argv)
    print("| bundle | rays a request | reference ms | compiled ms | ratio |")
    print("|---|---|---|---|---|")
    for path in args.bundles:
        bundle = read_bundle(path)
        models = {label: SdfModel(bundle, InlineExecutor(), EngineConfig(compiled_march=compiled))
                  for label, compiled in (("reference", False), ("compiled", True))}
        for model in models.values():
            model.warm(timeout=None)
        rng = np.random.default_rng(0)
        rays = {}
        for n in args.batches:
            origins = bundle.center + bundle.scale * rng.normal(size=(n, 3)) * 2.0
            rays[n] = (origins, bundle.center - origins)
        best: dict[tuple[str, int], float] = {}
        reference = {}
        for _ in range(3):
            for label, model in models.items():
                for n, (origins, directions) in rays.items():
                    repeats = max(1, 2000 // n)
                    started = time.perf_counter()
                    for _ in range(repeats):
                        answer = model.raycast(origins, directions)
                    seconds = (time.perf_counter() - started) / repeats
                    best[label, n] = min(best.get((label, n), np.inf), seconds)
                    if n in reference and not all(np.array_equal(a, b, equal_nan=True)
                                                  for a, b in zip(reference[n], answer)):
                        raise SystemExit(f"{path}: {label} answers differ from the reference's at {n} rays")
                    reference.setdefault(n, answer)
        for n in args.batches:
            base, now = best["reference", n], best["compiled", n]
            print(f"| {path.name} | {n:,} | {base * 1e3:.2f} | {now * 1e3:.2f} | {base / now:.2f}x |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
