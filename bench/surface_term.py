"""The network alone, trained with and without the surface term: what each surface_weight buys.

    python bench/surface_term.py MESH_NAME WEIGHTS [JSON_CONFIG_CHANGES]
    python bench/surface_term.py spot 0,0.1,0.3,1
    python bench/surface_term.py --step-cost        # training seconds per epoch with and without the term

Trains the `default` preset's network (same samples, labels and seed for every weight) on a mesh of
../shared/meshes and prints one JSON line per weight: training seconds, |f| on fresh separating surface samples
(mean, p99), |f|/|grad f| there (p99, max: the centres' distance to f = 0 that sets sigma), mean |grad f| on
the surface, the network's overestimation (share of uniform box points with |f| > |SDF| + 1e-3, libigl's exact
distance with winding-number sign), sign agreement and the far-field median relative error (|SDF| > 0.1).
Normalised units.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from lipsdf.service.core.fit_config import DEFAULT
from lipsdf.service.core.mesh_input import load_mesh
from lipsdf.worker.quality import signed_mesh_distance
from lipsdf.worker.sampling import (BOX_PADDING, balance_classes, draw_training_points, separating_surface_points,
                                    winding_inside)
from lipsdf.worker.train import evaluate_network, train_network

MESHES = Path(__file__).resolve().parents[2] / "shared" / "meshes"


def step_cost() -> int:
    """Seconds per epoch of the default network with the surface rows in every step and without, same process."""
    torch.set_num_threads(2)
    rng = np.random.default_rng(0)
    points = rng.uniform(-1, 1, size=(51_200, 3)).astype(np.float32)
    labels = np.where(np.linalg.norm(points, axis=1) < 0.6, -1.0, 1.0).astype(np.float32)
    surface = rng.normal(size=(20_000, 3))
    surface = (0.6 * surface / np.linalg.norm(surface, axis=1, keepdims=True)).astype(np.float32)
    seconds = {}
    for weight in (0.0, 0.3, 0.0, 0.3):
        config = DEFAULT.replace(epochs=3, surface_weight=weight, surface_phases=3)
        _, history = train_network(points, labels, config, device=torch.device("cpu"), surface=surface)
        seconds.setdefault(weight, []).append(min(history.epoch_seconds))
    base, term = min(seconds[0.0]), min(seconds[0.3])
    print(json.dumps({"epoch_s_without": round(base, 3), "epoch_s_with": round(term, 3),
                      "ratio": round(term / base, 3), "steps_per_epoch": 50}))
    return 0


def main(argv: list[str]) -> int:
    if argv == ["--step-cost"]:
        return step_cost()
    if len(argv) < 2:
        print(__doc__, file=sys.stderr)
        return 2
    name, weights = argv[0], [float(w) for w in argv[1].split(",")]
    config = DEFAULT.replace(**(json.loads(argv[2]) if len(argv) > 2 else {}))
    mesh = load_mesh(MESHES / f"{name}.obj").trimesh
    torch.set_num_threads(2)
    rng = np.random.default_rng(0)
    points = draw_training_points(mesh, config.samples, rng, uniform_fraction=config.uniform_fraction,
                                  noise=config.surface_noise)
    inside = winding_inside(mesh, points)
    points, inside = balance_classes(mesh, points, inside, rng, config.surface_noise)
    labels = np.where(inside, -1.0, 1.0).astype(np.float32)
    surface, normals = separating_surface_points(mesh, config.samples, rng, normals=True)
    test_rng = np.random.default_rng(1)
    box = test_rng.uniform(-1 - BOX_PADDING, 1 + BOX_PADDING, size=(50_000, 3))
    exact = signed_mesh_distance(mesh, box)
    check = separating_surface_points(mesh, 50_000, test_rng)
    far = np.abs(exact) > 0.1
    for weight in weights:
        started = time.perf_counter()
        model, _ = train_network(points.astype(np.float32), labels, config.replace(surface_weight=weight),
                                 device=torch.device("cpu"), surface=surface, surface_normals=normals)
        seconds = time.perf_counter() - started
        f, _ = evaluate_network(model, box)
        on_surface, gradients = evaluate_network(model, check)
        norm = np.linalg.norm(gradients, axis=1)
        distance = np.abs(on_surface) / np.maximum(norm, 1e-9)
        print(json.dumps({
            "mesh": name, "surface_weight": weight, "surface_slope_weight": config.surface_slope_weight, "train_s": round(seconds),
            "surface_f_mean": float(np.abs(on_surface).mean()), "surface_f_p99": float(np.quantile(np.abs(on_surface), 0.99)),
            "distance_p99": float(np.quantile(distance, 0.99)), "distance_max": float(distance.max()),
            "grad_on_surface": float(norm.mean()),
            "overestimation": float(np.mean(np.abs(f) > np.abs(exact) + 1e-3)),
            "sign": float(np.mean((f < 0) == (exact < 0))),
            "far_relative_error_median": float(np.median(np.abs(f[far] - exact[far]) / np.abs(exact[far]))),
        }), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
