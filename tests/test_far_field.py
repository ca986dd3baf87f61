"""The far field: F raised to the distance from the cover's possibly crossed leaves, against exact distances."""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from fastapi.testclient import TestClient

from lipsdf.service.api.app import create_app
from lipsdf.service.config import Settings
from lipsdf.service.core.engine import EngineConfig, SdfModel
from lipsdf.service.core.far_field import unproven_outer_cells
from lipsdf.service.core.far_field_bound import build_far_field_bound
from lipsdf.service.core.scene_field import SceneField
from tests.service_fixtures import SPHERE_RADIUS, make_sphere_bundle

CENTER = np.array([0.5, 1.0, -1.5])
SCALE = 1.5
SLOPE = 0.7  # the network underestimates the distance by 30%, as a fitted one does far from the surface


@pytest.fixture(scope="module")
def executor():
    with ThreadPoolExecutor(2) as pool:
        yield pool


@pytest.fixture(scope="module")
def slow_sphere(tmp_path_factory, executor):
    """(model answering with the far field, the same bundle answering with F)."""
    bundle = make_sphere_bundle(tmp_path_factory.mktemp("far") / "slow", center=CENTER, scale=SCALE,
                                network_slope=SLOPE)
    tight = SdfModel(bundle, executor, EngineConfig(chunk_points=256))
    network = SdfModel(bundle, executor, EngineConfig(chunk_points=256, far_field="network"))
    tight.warm(timeout=None)
    return tight, network


def exact(points_world) -> np.ndarray:
    """Signed distance to the sphere (the zero set of both fields), world units."""
    x = (np.asarray(points_world) - CENTER) / SCALE
    return SCALE * (np.linalg.norm(x, axis=1) - SPHERE_RADIUS)


def uniform_points(count: int, half: float, seed: int) -> np.ndarray:
    return CENTER + SCALE * np.random.default_rng(seed).uniform(-half, half, size=(count, 3))


def test_on_an_exact_distance_the_far_field_is_the_field_itself(tmp_path, executor):
    bundle = make_sphere_bundle(tmp_path / "exact", center=CENTER, scale=SCALE)
    tight = SdfModel(bundle, executor)
    network = SdfModel(bundle, executor, EngineConfig(far_field="network"))
    tight.warm(timeout=None)
    points = uniform_points(3000, 2.5, seed=1)
    np.testing.assert_array_equal(tight.value(points), network.value(points))
    for got, expected in zip(tight.gradient(points), network.gradient(points)):
        np.testing.assert_array_equal(got, expected)
    assert tight.certificates()["far_field"]["state"] == "ready"


def test_the_far_field_never_exceeds_the_distance_and_is_tight_away_from_the_surface(slow_sphere):
    tight, network = slow_sphere
    points = np.concatenate([uniform_points(20_000, 0.69, seed=2),  # the cover's box: [-0.7, 0.7] normalised
                             uniform_points(20_000, 3.0, seed=12)])
    field, reference, truth = tight.value(points), network.value(points), exact(points)
    assert np.array_equal(np.sign(field), np.sign(reference))
    assert np.all(np.abs(field) >= np.abs(reference))
    assert np.all(np.abs(field) <= np.abs(truth) + 1e-6 * SCALE)
    beyond = np.abs((points - CENTER) / SCALE).max(axis=1) > 0.7
    assert np.mean(np.abs(field[beyond]) > np.abs(reference[beyond])) > 0.5  # tighter outside the box too
    away = (np.abs(truth) > 0.1 * SCALE) & ~beyond
    relative = (np.abs(truth[away]) - np.abs(field[away])) / np.abs(truth[away])
    network_relative = (np.abs(truth[away]) - np.abs(reference[away])) / np.abs(truth[away])
    assert np.median(network_relative) == pytest.approx(1 - SLOPE, abs=1e-4)
    # the crossed leaves reach at most two finest cells (0.011 normalised here) beyond the zero set
    diagonal = np.sqrt(3.0) * tight.zero_set_cover().describe()["finest_cell"] * SCALE
    assert np.all(np.abs(truth[away]) - np.abs(field[away]) <= 2 * diagonal)
    assert np.median(relative) < 0.1


def test_the_far_field_is_about_1_lipschitz_and_its_gradient_is_its_slope(slow_sphere):
    tight, _ = slow_sphere
    rng = np.random.default_rng(3)
    a = uniform_points(5000, 2.0, seed=4)
    b = a + SCALE * rng.normal(scale=0.03, size=a.shape)
    difference = np.abs(tight.value(a) - tight.value(b))
    assert np.all(difference <= np.linalg.norm(a - b, axis=1) * 1.01 + 1e-7)
    points = a[np.abs(exact(a)) > 0.3 * SCALE][:500]
    value, gradient = tight.gradient(points)
    np.testing.assert_array_equal(value, tight.value(points))
    step = 1e-5 * SCALE
    numeric = np.stack([(tight.value(points + step * e) - tight.value(points - step * e)) / (2 * step)
                        for e in np.eye(3)], axis=1)
    # away from the surface the distance to the leaves wins, and is smooth but where the nearest leaf changes
    close = np.linalg.norm(numeric - gradient, axis=1) < 1e-3
    assert close.mean() > 0.95
    # between grid corners the interpolated bound's slope may pass 1 by a little (the safety of |G| as a step
    # rests on G <= the distance, tested above, not on this)
    assert np.all(np.linalg.norm(gradient, axis=1) <= 1.01)


def test_clearance_and_collision_prove_free_what_the_network_alone_cannot(slow_sphere):
    tight, network = slow_sphere
    rng = np.random.default_rng(5)
    directions = rng.normal(size=(2000, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    gap = rng.uniform(0.15, 0.19, size=2000)  # normalised distance of the centres from the surface, in the cover
    centres = CENTER + SCALE * directions * (SPHERE_RADIUS + gap)[:, None]
    radii = SCALE * gap * 0.75  # free, but F = 0.7 gap is below the radius
    spheres = np.column_stack([centres, radii])
    clearance, free = tight.clearance(spheres)
    _, free_by_network = network.clearance(spheres)
    assert free.mean() > 0.9 and not free_by_network.any()
    np.testing.assert_array_equal(clearance, tight.value(centres) - radii)
    flags, margin = tight.collision(spheres)
    np.testing.assert_array_equal(flags, free)
    assert np.all(margin[flags] <= exact(centres[flags]) - radii[flags] + 1e-9)
    touching = np.column_stack([centres, SCALE * gap * 1.01])  # every one reaches the sphere
    assert not tight.clearance(touching)[1].any() and not tight.collision(touching)[0].any()


def test_unproven_outer_cells_hold_every_zero_outside_the_box():
    lo, hi = -np.ones(3), np.ones(3)
    hidden = np.array([3.0, 0.0, 0.0])

    def with_a_zero_outside(x):  # 1-Lipschitz, zero on a sphere of radius 0.4 around ``hidden``
        return np.linalg.norm(x - hidden, axis=1) - 0.4

    cells, size = unproven_outer_cells(build_far_field_bound(lo, hi, with_a_zero_outside, 100.0), with_a_zero_outside)
    assert len(cells) > 0
    rng = np.random.default_rng(6)
    directions = rng.normal(size=(500, 3))
    zeros = hidden + 0.4 * directions / np.linalg.norm(directions, axis=1, keepdims=True)
    inside = np.all((zeros[:, None, :] >= cells - 1e-12) & (zeros[:, None, :] <= cells + size[:, None] + 1e-12),
                    axis=2)
    assert inside.any(axis=1).all()

    def sphere_inside(x):  # zeros only inside the box: the coarse cells next to it prove nothing, their children do
        return np.linalg.norm(x, axis=1) - 0.5

    bound = build_far_field_bound(np.full(3, -0.52), np.full(3, 0.52), sphere_inside, 100.0)  # a tight box
    assert len(unproven_outer_cells(bound, sphere_inside, splits=0)[0]) > 0
    assert len(unproven_outer_cells(bound, sphere_inside)[0]) == 0


def test_a_scene_answers_the_least_of_its_objects_far_fields(slow_sphere):
    tight, _ = slow_sphere
    poses = np.stack([np.eye(4), np.eye(4)])
    poses[1, :3, 3] = [4.0, 0.0, 0.0]
    scene = SceneField([tight, tight], poses)
    points = uniform_points(3000, 3.0, seed=7)
    distance, winner = scene.value(points)
    each = np.stack([tight.value(points), tight.value(points - poses[1, :3, 3])], axis=1)
    np.testing.assert_array_equal(distance, each.min(axis=1))
    np.testing.assert_array_equal(winner, each.argmin(axis=1))


def test_queries_answer_with_f_until_the_far_field_is_built_then_with_it(tmp_path, executor, monkeypatch):
    bundle = make_sphere_bundle(tmp_path / "slow", center=CENTER, scale=SCALE, network_slope=SLOPE)
    build = SdfModel._build_far_field
    release = threading.Event()

    def held_build(self):
        release.wait(10)
        return build(self)

    monkeypatch.setattr(SdfModel, "_build_far_field", held_build)
    model = SdfModel(bundle, executor)
    points = uniform_points(200, 0.69, seed=8)
    away = np.abs(exact(points)) > 0.1 * SCALE
    np.testing.assert_allclose(model.value(points), SLOPE * exact(points), atol=1e-6)  # F, not waiting
    assert model.certificates()["far_field"]["state"] == "building"
    release.set()
    model.warm(timeout=None)
    tightened = model.value(points)
    assert np.all(np.abs(tightened[away]) > SLOPE * np.abs(exact(points[away])) + 1e-6)
    assert np.all(np.abs(tightened) <= np.abs(exact(points)) + 1e-6 * SCALE)


def test_a_failed_far_field_build_leaves_the_network_answering(tmp_path, executor, monkeypatch):
    bundle = make_sphere_bundle(tmp_path / "slow", center=CENTER, scale=SCALE, network_slope=SLOPE)

    def broken(self):
        raise RuntimeError("no memory left")

    monkeypatch.setattr(SdfModel, "_build_far_field", broken)
    model = SdfModel(bundle, executor)
    points = uniform_points(100, 2.0, seed=9)
    model.warm(timeout=None)
    np.testing.assert_allclose(model.value(points), SLOPE * exact(points), atol=1e-6)
    state = model.certificates()["far_field"]
    assert state["state"] == "failed" and "no memory left" in state["error"]
    with pytest.raises(ValueError, match="far_field"):
        SdfModel(bundle, executor, EngineConfig(far_field="exact"))


def test_the_server_answers_with_the_far_field_unless_configured_network(tmp_path):
    store = tmp_path / "store"
    make_sphere_bundle(store / "slow", name="slow", center=CENTER, scale=SCALE, network_slope=SLOPE)
    points = uniform_points(50, 2.0, seed=10)
    away = np.abs(exact(points)) > 0.3 * SCALE
    answers = {}
    for far_field in ("cover", "network"):
        with TestClient(create_app(Settings(store=store, far_field=far_field, workers=0))) as api:
            assert api.post("/v1/models/slow/warm", params={"wait_s": 60}).json()["ready"]
            response = api.post("/v1/models/slow/value", json={"points": points.tolist()})
            assert response.status_code == 200
            answers[far_field] = np.array(response.json()["distance"])
    np.testing.assert_allclose(answers["network"], SLOPE * exact(points), atol=1e-5)
    assert np.all(np.abs(answers["cover"][away]) > np.abs(answers["network"][away]))
    assert np.all(np.abs(answers["cover"]) <= np.abs(exact(points)) + 1e-5)
