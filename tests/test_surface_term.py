"""The surface term of the training loss: separating surface samples, and the pull of f's zero set onto the mesh."""

from __future__ import annotations

import numpy as np
import torch
import trimesh

from lipsdf.worker.sampling import balance_classes, draw_training_points, separating_surface_points, winding_inside
from lipsdf.worker.train import evaluate_network, surface_loss, train_network
from tests.worker_fixtures import TINY, procedural_mesh


def test_separating_points_drop_a_sheet_that_bounds_nothing():
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    sheet = trimesh.Trimesh(vertices=[[2, -0.5, -0.5], [2, 0.5, -0.5], [2, 0.5, 0.5], [2, -0.5, 0.5]],
                            faces=[[0, 1, 2], [0, 2, 3]])
    mesh = trimesh.util.concatenate([box, sheet])
    points = separating_surface_points(mesh, 20_000, np.random.default_rng(0))
    on_sheet = np.isclose(points[:, 0], 2.0)
    # the box's six faces (6 of 7 area units) are kept, the sheet (1 unit) is not
    assert not on_sheet.any()
    assert 0.8 * 20_000 * 6 / 7 < len(points) <= 20_000
    assert np.allclose(np.abs(points).max(axis=1), 0.5)


def test_surface_loss_scales_with_the_hinge_weight():
    values = torch.tensor([0.1, -0.3])
    assert float(surface_loss(values, 10.0, 0.5)) == float(0.5 * 10.0 * 0.2)


def test_the_surface_term_pulls_f_to_zero_on_the_mesh():
    mesh = procedural_mesh("torus")
    rng = np.random.default_rng(0)
    config = TINY.replace(epochs=4)
    points = draw_training_points(mesh.trimesh, config.samples, rng, noise=config.surface_noise)
    inside = winding_inside(mesh.trimesh, points)
    points, inside = balance_classes(mesh.trimesh, points, inside, rng, config.surface_noise)
    labels = np.where(inside, -1.0, 1.0).astype(np.float32)
    surface = separating_surface_points(mesh.trimesh, 20_000, rng).astype(np.float32)
    check = separating_surface_points(mesh.trimesh, 5_000, np.random.default_rng(1))
    mean_abs = {}
    for weight in (0.0, 1.0):
        model, _ = train_network(points.astype(np.float32), labels, config.replace(surface_weight=weight),
                                 device=torch.device("cpu"), surface=surface)
        mean_abs[weight] = np.abs(evaluate_network(model, check)[0]).mean()
    assert mean_abs[1.0] < 0.7 * mean_abs[0.0]
