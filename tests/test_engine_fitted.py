"""The query engine on a really fitted bundle agrees with the worker's torch model."""

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
import torch

from lipsdf.service.core.bundle import read_bundle
from lipsdf.service.core.detail import DetailField
from lipsdf.service.core.engine import EngineConfig, SdfModel
from lipsdf.worker.fit import fit_mesh
from lipsdf.worker.quality import mesh_distance

from tests.worker_fixtures import TINY, procedural_mesh, random_surface_points


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    mesh = procedural_mesh("box")
    result = fit_mesh(mesh, tmp_path_factory.mktemp("engine") / "box", TINY.replace(epochs=4))
    executor = ThreadPoolExecutor(2)
    model = SdfModel(read_bundle(result.bundle.path), executor)
    yield mesh, result, model
    executor.shutdown()


def test_engine_matches_torch_network_plus_detail(fitted):
    mesh, result, model = fitted
    bundle = result.bundle
    rng = np.random.default_rng(0)
    normalised = np.concatenate([rng.uniform(-1.2, 1.2, size=(3000, 3)),
                                 random_surface_points(mesh, 3000, seed=1) + rng.normal(0, 0.02, size=(3000, 3))])
    world = mesh.center + mesh.scale * normalised
    with torch.no_grad():
        f, grad_f, margin = result.network.value_and_gradient(
            torch.from_numpy(normalised.astype(np.float32)), return_kink_margin=True)
    detail = DetailField(bundle.centers, bundle.weights, bundle.sigma, bundle.kernel, index="kdtree")
    d, grad_d = detail.evaluate(normalised.astype(np.float32), gradient=True)
    expected = mesh.scale * (f.numpy() + d)
    distance, gradient = model.gradient(world)
    assert np.allclose(model.value(world), expected, atol=2e-5 * mesh.scale)
    assert np.allclose(distance, expected, atol=2e-5 * mesh.scale)
    smooth = margin.numpy() > 1e-4
    assert smooth.mean() > 0.9
    assert np.allclose(gradient[smooth], (grad_f.numpy() + grad_d)[smooth], atol=1e-4)


def test_closest_points_of_the_fitted_box_lie_on_the_mesh(fitted):
    mesh, result, model = fitted
    rng = np.random.default_rng(2)
    start = random_surface_points(mesh, 2000, seed=3) + rng.normal(0, 0.03, size=(2000, 3))
    points, _, converged = model.closest_point(mesh.center + mesh.scale * start)
    assert converged.mean() > 0.99
    landed = (points[converged] - mesh.center) / mesh.scale
    # the box's zero set is within the tiny fit's surface error of the mesh
    assert np.quantile(mesh_distance(mesh.trimesh, landed), 0.99) < 0.03


def test_rays_towards_the_box_hit_it_from_outside(fitted):
    mesh, _, model = fitted
    targets = mesh.center + mesh.scale * random_surface_points(mesh, 500, seed=4)
    origins = np.tile(mesh.center + mesh.scale * np.array([3.0, 2.5, 2.0]), (500, 1))
    hits = model.raycast(origins, targets - origins)
    hit, t, points = hits[0], hits[1], hits[2]
    # rays aimed at silhouette edges may graze past the (rounded) tiny fit; those must be true misses
    assert hit.mean() > 0.9
    for index in np.flatnonzero(~hit):
        direction = targets[index] - origins[index]
        samples = origins[index] + np.linspace(0.0, 1.5, 5000)[:, None] * direction
        assert model.value(samples).min() > 0.0
    # a conservative march never goes past the first crossing: F keeps the origin's sign all along [0, t)
    lengths = np.linalg.norm(targets - origins, axis=1)
    units = (targets - origins) / lengths[:, None]
    for index in np.flatnonzero(hit)[::5]:
        samples = origins[index] + np.linspace(0.0, t[index], 2000, endpoint=False)[:, None] * units[index]
        assert model.value(samples).min() > 0.0
    # so it ends near the surface point aimed at, unless the fit's zero set lies behind the mesh's face there
    # (F > 0 at that point: the first crossing comes later); and it stops on the zero set
    beyond = hit & (t > lengths + 0.01 * mesh.scale)
    assert beyond.mean() < 0.05 and (model.value(targets[beyond]) > 0.0).all()
    assert np.abs(model.value(points[hit])).max() < 1e-3 * mesh.scale


def test_the_far_field_shortcut_changes_no_answer_of_the_fitted_box(fitted):
    mesh, result, model = fitted
    reference = SdfModel(read_bundle(result.bundle.path), model._executor, EngineConfig(far_field_shortcut=False))
    model.warm(timeout=None)
    reference.warm(timeout=None)
    rng = np.random.default_rng(5)
    normalised = rng.uniform(-1.3, 1.3, size=(20_000, 3))
    points = mesh.center + mesh.scale * normalised
    np.testing.assert_array_equal(model.value(points), reference.value(points))
    for got, expected in zip(model.gradient(points), reference.gradient(points)):
        np.testing.assert_array_equal(got, expected)
    spheres = np.column_stack([points, rng.uniform(0.0, 0.2, len(points)) * mesh.scale])
    for got, expected in zip(model.clearance(spheres), reference.clearance(spheres)):
        np.testing.assert_array_equal(got, expected)
    far_field = model._far_field_for_queries()
    distance, _ = far_field.distance(normalised, gradient=False)
    sign = model._shortcut_for_queries(far_field).settle(normalised, distance)
    assert np.mean(sign != 0) > 0.2  # a substantial share answered without the network
    settled = sign != 0
    assert np.array_equal(sign[settled], np.where(mesh.trimesh.contains(normalised[settled]), -1, 1).astype(np.int8))
