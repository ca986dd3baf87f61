"""The far-field shortcut: answers without the network where the far field's distance provably wins."""

from __future__ import annotations

import dataclasses
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from fastapi.testclient import TestClient

from lipsdf.service.api.app import create_app
from lipsdf.service.config import Settings
from lipsdf.service.core.engine import EngineConfig, SdfModel
from tests.service_fixtures import SPHERE_RADIUS, make_sphere_bundle

CENTER = np.array([0.5, 1.0, -1.5])
SCALE = 1.5
SLOPE = 0.7  # the network underestimates the distance by 30%, as a fitted one does far from the surface
SIGMA = 0.1


@pytest.fixture(scope="module")
def executor():
    with ThreadPoolExecutor(2) as pool:
        yield pool


def detail_on_the_sphere(count: int, seed: int):
    """Centres on the zero set with small weights of both signs: F = f + d differs from f within the support."""
    rng = np.random.default_rng(seed)
    directions = rng.normal(size=(count, 3))
    centers = SPHERE_RADIUS * directions / np.linalg.norm(directions, axis=1, keepdims=True)
    return centers, rng.uniform(-2e-3, 2e-3, size=count)


@pytest.fixture(scope="module")
def models(tmp_path_factory, executor):
    """(model with the shortcut, the same without it), both warm."""
    centers, weights = detail_on_the_sphere(300, seed=1)
    bundle = make_sphere_bundle(tmp_path_factory.mktemp("shortcut") / "sphere", center=CENTER, scale=SCALE,
                                centers=centers, weights=weights, sigma=SIGMA, kernel="wendland-c2",
                                network_slope=SLOPE)
    config = EngineConfig(chunk_points=512)
    with_shortcut = SdfModel(bundle, executor, config)
    without = SdfModel(bundle, executor, dataclasses.replace(config, far_field_shortcut=False))
    with_shortcut.warm(timeout=None)
    without.warm(timeout=None)
    return with_shortcut, without


def box_points(count: int, half: float, seed: int) -> np.ndarray:
    return CENTER + SCALE * np.random.default_rng(seed).uniform(-half, half, size=(count, 3))


def exact(points_world) -> np.ndarray:
    return SCALE * (np.linalg.norm((np.asarray(points_world) - CENTER) / SCALE, axis=1) - SPHERE_RADIUS)


def settled_signs(model: SdfModel, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(normalised points, D there, the shortcut's sign) through the engine's own far field and shortcut."""
    x = (points_world - CENTER) / SCALE
    far_field = model._far_field_for_queries()
    distance, _ = far_field.distance(x, gradient=False)
    return x, distance, model._shortcut_for_queries(far_field).settle(x, distance)


def test_the_shortcut_answers_bit_for_bit_as_the_network_path(models):
    with_shortcut, without = models
    points = np.concatenate([box_points(6000, 0.75, seed=2), box_points(2000, 2.5, seed=3)])
    np.testing.assert_array_equal(with_shortcut.value(points), without.value(points))
    for got, expected in zip(with_shortcut.gradient(points), without.gradient(points)):
        np.testing.assert_array_equal(got, expected)
    spheres = np.column_stack([points, np.random.default_rng(4).uniform(0.01, 0.3, len(points)) * SCALE])
    for got, expected in zip(with_shortcut.clearance(spheres), without.clearance(spheres)):
        np.testing.assert_array_equal(got, expected)
    x, _, sign = settled_signs(with_shortcut, points)
    # most far points of the cover's box skip the network: D beats a network 30% short of the distance
    lo, hi = with_shortcut.domain_box
    far = (np.abs(exact(points)) > 0.3 * SCALE) & np.all((x > lo) & (x < hi), axis=1)
    assert np.mean(sign[far] != 0) > 0.8
    assert np.array_equal(sign[sign != 0], np.sign(exact(points[sign != 0])).astype(np.int8))


def test_points_far_beyond_the_box_are_answered_from_the_outer_cubes(models):
    with_shortcut, without = models
    # a workspace 20x the model's box: nearly every point lies beyond the far field's grid
    points = box_points(5000, 12.0, seed=12)
    np.testing.assert_array_equal(with_shortcut.value(points), without.value(points))
    for got, expected in zip(with_shortcut.gradient(points), without.gradient(points)):
        np.testing.assert_array_equal(got, expected)
    x, distance, sign = settled_signs(with_shortcut, points)
    lo, hi = with_shortcut.domain_box
    beyond = ~np.all((x > lo) & (x < hi), axis=1)
    assert beyond.mean() > 0.99 and np.mean(sign[beyond] != 0) > 0.9
    assert np.all(sign[beyond & (sign != 0)] == 1)  # all outside the sphere
    # past the last cube (256x the grid's box) the network answers
    far_away = CENTER + SCALE * np.array([[600.0, 0.0, 0.0], [0.0, -900.0, 0.0]])
    assert np.array_equal(settled_signs(with_shortcut, far_away)[2], [0, 0])


def test_a_settled_point_lies_outside_the_support_where_f_is_below_the_far_distance(models):
    with_shortcut, _ = models
    points = box_points(20_000, 0.75, seed=5)
    x, distance, sign = settled_signs(with_shortcut, points)
    settled = sign != 0
    assert 0.2 < settled.mean() < 1.0
    # no settled point within sigma of a centre (in the support)
    centers = with_shortcut.detail.fields[0].centers
    nearest = np.min(np.linalg.norm(x[:, None, :] - centers[None, :, :], axis=2), axis=1)
    assert nearest[settled].min() > SIGMA
    field = with_shortcut.field(x[settled])
    assert np.all(np.abs(field) < distance[settled])
    assert np.array_equal(np.sign(field).astype(np.int8), sign[settled])
    assert (nearest < SIGMA).sum() > 1000  # the points held to that


def test_queries_answer_the_same_before_the_shortcut_is_built_and_when_it_fails(tmp_path, executor, monkeypatch):
    centers, weights = detail_on_the_sphere(100, seed=6)
    bundle = make_sphere_bundle(tmp_path / "sphere", center=CENTER, scale=SCALE, centers=centers, weights=weights,
                                sigma=SIGMA, kernel="wendland-c2", network_slope=SLOPE)
    reference = SdfModel(bundle, executor, EngineConfig(far_field_shortcut=False))
    reference.warm(timeout=None)
    points = box_points(3000, 1.5, seed=7)

    def broken(self):
        raise RuntimeError("no memory left")

    monkeypatch.setattr(SdfModel, "_build_shortcut", broken)
    model = SdfModel(bundle, executor)
    model.warm(timeout=None)
    state = model.certificates()["far_field_shortcut"]
    assert state["state"] == "failed" and "no memory left" in state["error"]
    np.testing.assert_array_equal(model.value(points), reference.value(points))
    assert reference.certificates()["far_field_shortcut"] == {"state": "disabled"}
    network_only = SdfModel(bundle, executor, EngineConfig(far_field="network"))
    assert network_only.certificates()["far_field_shortcut"] == {"state": "disabled"}


def test_the_built_shortcut_reports_its_corners_and_bytes(models):
    with_shortcut, _ = models
    state = with_shortcut.certificates()["far_field_shortcut"]
    assert state["state"] == "ready"
    assert 0 < state["stored_corners"] < state["corners"]
    assert state["bytes"] == 4 * (state["corners"] + 8 * 33 ** 3) and state["outer_corners"] > 0


def test_the_server_builds_the_shortcut_unless_configured_not_to(tmp_path):
    store = tmp_path / "store"
    centers, weights = detail_on_the_sphere(100, seed=8)
    make_sphere_bundle(store / "slow", name="slow", center=CENTER, scale=SCALE, centers=centers, weights=weights,
                       sigma=SIGMA, kernel="wendland-c2", network_slope=SLOPE)
    points = box_points(400, 1.0, seed=9)
    answers, states = {}, {}
    for shortcut in (True, False):
        settings = Settings(store=store, far_field_shortcut=shortcut, workers=0)
        with TestClient(create_app(settings)) as api:
            warm = api.post("/v1/models/slow/warm", params={"wait_s": 60}).json()
            assert warm["ready"]
            states[shortcut] = warm["certificates"]["far_field_shortcut"]["state"]
            response = api.post("/v1/models/slow/value", json={"points": points.tolist()})
            assert response.status_code == 200
            answers[shortcut] = np.array(response.json()["distance"])
    assert states == {True: "ready", False: "disabled"}
    np.testing.assert_array_equal(answers[True], answers[False])
