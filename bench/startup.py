"""A fresh server's first requests: `lipsdf serve` with an empty numba cache, kernels compiled at start or not.

    python bench/startup.py BUNDLE_DIR [--rounds 2] [--output FILE]

Each round starts ``lipsdf serve`` twice on a copy of the bundle, each time with an empty ``NUMBA_CACHE_DIR``
(what a fresh container has): once with ``LIPSDF_COMPILE_KERNELS_AT_START=true`` (the default), once false.
Reports the seconds until ``/healthz`` answers, then each request's latency from this process, one at a time:
``warm`` of the model (its certificates), the first and second value, clearance and raycast (1000 points,
spheres or rays, binary).
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lipsdf.service.core.bundle import read_bundle  # noqa: E402
from load import NPY, npy  # noqa: E402 - bench/ is the script's directory
from serve_process import serve  # noqa: E402


def first_requests(store: Path, compile_at_start: bool, bundle) -> dict:
    rng = np.random.default_rng(0)
    points = bundle.center + bundle.scale * rng.uniform(-1.0, 1.0, size=(1000, 3))
    spheres = np.column_stack([points, bundle.scale * rng.uniform(0.01, 0.05, size=1000)])
    origins = bundle.center + 2.0 * bundle.scale * rng.normal(size=(1000, 3))
    rays = np.hstack([origins, points - origins])
    with tempfile.TemporaryDirectory() as cache:
        os.environ["NUMBA_CACHE_DIR"] = cache
        started = time.perf_counter()
        with serve(store, query_threads=2, settings={"compile_kernels_at_start": str(compile_at_start).lower()},
                   start_timeout_s=300) as (url, _):
            row = {"healthy": time.perf_counter() - started}
            with httpx.Client(base_url=url, timeout=300) as client:
                for name, call in [
                    ("warm", lambda: client.post("/v1/models/m/warm", params={"wait_s": 120})),
                    *[(f"{kind} {order}", lambda kind=kind, body=body: client.post(f"/v1/models/m/{kind}",
                                                                                     content=npy(body), headers=NPY))
                      for order in ("first", "second")
                      for kind, body in (("value", points), ("clearance", spheres), ("raycast", rays))]]:
                    tick = time.perf_counter()
                    response = call()
                    response.raise_for_status()
                    row[name] = time.perf_counter() - tick
    return row


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("bundle", type=Path)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--output", type=Path)
    args = parser.parse_args(argv)
    bundle = read_bundle(args.bundle)
    names = ["healthy", "warm", "value first", "clearance first", "raycast first", "value second",
             "clearance second", "raycast second"]
    lines = ["| server | " + " | ".join(f"{name} s" for name in names) + " |",
             "|---|" + "---|" * len(names)]
    with tempfile.TemporaryDirectory() as temporary:
        store = Path(temporary) / "store"
        shutil.copytree(args.bundle, store / "m")
        for round_index in range(args.rounds):
            for compile_at_start in (True, False):
                row = first_requests(store, compile_at_start, bundle)
                label = f"kernels compiled at start: {'yes' if compile_at_start else 'no'}, round {round_index + 1}"
                lines.append(f"| {label} | " + " | ".join(f"{row[name]:.3f}" for name in names) + " |")
    text = "\n".join([f"`python bench/startup.py {args.bundle}`: `lipsdf serve` with an empty NUMBA_CACHE_DIR each "
                      "time, 2 query threads, requests one at a time from this process (1000 rows, binary).", "",
                      *lines]) + "\n"
    print(text)
    if args.output:
        args.output.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
