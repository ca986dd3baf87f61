"""The surface term of the training loss: separating surface samples, and the pull of f's zero set onto the mesh."""

from __future__ import annotations

import numpy as np
import torch
import trimesh

from lipsdf.worker.sampling import balance_classes, draw_training_points, separating_surface_points, winding_inside
from lipsdf.worker.train import evaluate_network, surface_loss, surface_slope_loss, train_network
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


def test_separating_normals_point_from_the_inside_label_to_the_outside_one():
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    # the box turned inside out inside a larger one: its faces' own normals point into it, out of the shell
    shell = trimesh.util.concatenate([trimesh.creation.box(extents=(3.0, 3.0, 3.0)), box.copy()])
    shell.faces[len(shell.faces) - len(box.faces):] = shell.faces[len(shell.faces) - len(box.faces):, ::-1]
    for mesh, outward_sign in ((box, 1.0), (shell, -1.0)):
        points, outward = separating_surface_points(mesh, 5_000, np.random.default_rng(0), normals=True)
        assert len(points) == len(outward) > 4_000
        assert np.allclose(np.linalg.norm(outward, axis=1), 1.0)
        inner = np.abs(points).max(axis=1) < 1.0
        assert inner.sum() > 300
        # on the unit box the normal that leaves the inside label is the sign of the coordinate at +-0.5
        side = np.argmax(np.abs(points[inner]), axis=1)
        rows = np.arange(inner.sum())
        assert np.allclose(outward[inner][rows, side], outward_sign * np.sign(points[inner][rows, side]))
        assert not winding_inside(mesh, points + 1e-3 * outward).any()
        assert winding_inside(mesh, points - 1e-3 * outward).all()
        # the plain call keeps the same points from the same random stream
        assert np.array_equal(separating_surface_points(mesh, 5_000, np.random.default_rng(0)), points)


def test_surface_slope_loss_is_the_shortfall_of_f_rising_across_the_surface():
    ahead, behind = torch.tensor([0.002, 0.001, 0.003]), torch.tensor([-0.002, -0.001, 0.003])
    # rises by 2 eps: nothing; by eps: eps / 2 short; not at all: eps short
    expected = 0.5 * 10.0 * np.mean([0.0, 0.001, 0.002])
    assert np.isclose(float(surface_slope_loss(ahead, behind, 0.002, 10.0, 0.5)), expected)


def test_the_slope_term_steepens_f_at_the_surface():
    mesh = procedural_mesh("torus")
    rng = np.random.default_rng(0)
    config = TINY.replace(epochs=4, surface_weight=0.3)
    points = draw_training_points(mesh.trimesh, config.samples, rng, noise=config.surface_noise)
    inside = winding_inside(mesh.trimesh, points)
    points, inside = balance_classes(mesh.trimesh, points, inside, rng, config.surface_noise)
    labels = np.where(inside, -1.0, 1.0).astype(np.float32)
    surface, normals = separating_surface_points(mesh.trimesh, 20_000, rng, normals=True)
    check = separating_surface_points(mesh.trimesh, 5_000, np.random.default_rng(1))
    slope = {}
    for weight in (0.0, 3.0):
        model, _ = train_network(points.astype(np.float32), labels, config.replace(surface_slope_weight=weight),
                                 device=torch.device("cpu"), surface=surface, surface_normals=normals)
        slope[weight] = np.linalg.norm(evaluate_network(model, check)[1], axis=1).mean()
    assert slope[3.0] > slope[0.0] + 0.03, slope


def test_pause_points_are_called_every_step_and_change_nothing():
    # a fit that waits at its pause points (a job beside a busy server) must train the very same network
    mesh = procedural_mesh("torus")
    rng = np.random.default_rng(0)
    config = TINY.replace(epochs=2)
    points = draw_training_points(mesh.trimesh, config.samples, rng, noise=config.surface_noise)
    labels = np.where(winding_inside(mesh.trimesh, points), -1.0, 1.0).astype(np.float32)
    calls = []
    plain, history = train_network(points.astype(np.float32), labels, config, device=torch.device("cpu"))
    paused, _ = train_network(points.astype(np.float32), labels, config, device=torch.device("cpu"),
                              pause_point=lambda: calls.append(1))
    assert len(calls) == history.steps > 0
    for a, b in zip(plain.state_dict().values(), paused.state_dict().values()):
        assert torch.equal(a, b)
