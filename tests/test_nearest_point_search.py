"""Far closest-point queries start from the nearest possibly crossed leaf of the zero-set cover."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from scipy.spatial import cKDTree

from lipsdf.service.core.nearest_point_search import TANGENT_ROUNDS, TANGENT_STEP, CrossedLeafIndex, crossed_leaves, project_from_cover
from lipsdf.service.core.engine import EngineConfig, SdfModel
from tests.service_fixtures import SPHERE_RADIUS, bumpy_model, make_sphere_bundle
from tests.test_zero_set_cover import CENTER, SCALE, leaf_boxes


@pytest.fixture(scope="module")
def executor():
    with ThreadPoolExecutor(2) as pool:
        yield pool


@pytest.fixture(scope="module")
def models(tmp_path_factory, executor):
    """(model starting far queries from the cover, the same bundle starting every query where it is, oracle)."""
    with_start, oracle = bumpy_model("wendland-c2", tmp_path_factory.mktemp("start"), executor, CENTER, SCALE,
                                     cover_levels=4)
    without, _ = bumpy_model("wendland-c2", tmp_path_factory.mktemp("reference"), executor, CENTER, SCALE,
                             cover_levels=4, closest_point_search="descent")
    with_start.warm(timeout=None)
    without.warm(timeout=None)
    return with_start, without, oracle


def far_queries(count: int, seed: int = 5) -> np.ndarray:
    rng = np.random.default_rng(seed)
    directions = rng.normal(size=(count, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    return CENTER + SCALE * directions * rng.uniform(SPHERE_RADIUS + 0.25, SPHERE_RADIUS + 0.6, size=(count, 1))


def test_crossed_leaves_are_the_covers_leaves_of_no_sign(models):
    cover = models[0].zero_set_cover()
    lower, size = crossed_leaves(cover)
    leaves = np.flatnonzero((cover.first_child < 0) & (cover.sign == 0))
    expected_lower, expected_size = leaf_boxes(cover, leaves)
    assert len(lower) == len(leaves) > 0
    found = {tuple(np.round(np.append(c, s), 9)) for c, s in zip(lower, size)}
    expected = {tuple(np.round(np.append(c, s), 9)) for c, s in zip(expected_lower, expected_size)}
    assert found == expected


def test_nearest_points_lie_on_the_nearest_crossed_leaf(models):
    """Against brute force over every crossed leaf: the returned point is in a leaf, at the least box distance."""
    cover = models[0].zero_set_cover()
    index = CrossedLeafIndex(cover)
    rng = np.random.default_rng(2)
    x = rng.uniform(-1.2, 1.2, size=(300, 3))
    starts = index.nearest_points(x)
    inside = np.all((starts[:, None, :] >= index.lower - 1e-12) & (starts[:, None, :] <= index.upper + 1e-12), axis=2)
    assert inside.any(axis=1).all()
    clamped = np.clip(x[:, None, :], index.lower, index.upper)
    least = np.linalg.norm(clamped - x[:, None, :], axis=2).min(axis=1)
    np.testing.assert_allclose(np.linalg.norm(starts - x, axis=1), least, atol=1e-12)


def test_far_queries_start_from_the_cover_and_land_on_the_zero_set(models):
    model, without, oracle = models
    queries = far_queries(200)
    cover = model.zero_set_cover()
    x0 = model._to_normalised(queries)
    far, starts = model._cover_starts(cover, x0)
    assert far.sum() >= 50  # in free leaves certified farther than the Newton zone (0.15 here) from the zero set
    assert np.all(np.linalg.norm(starts[far] - x0[far], axis=1) > 0.1)
    np.testing.assert_array_equal(starts[~far], x0[~far])
    closest, distance, converged = model.closest_point(queries, tolerance=1e-6)
    assert converged.all()
    assert np.abs(oracle(closest)).max() <= 1.5e-6
    np.testing.assert_allclose(distance, oracle(queries), atol=2e-6)  # F at the query, not at its start
    # against the nearest point of a dense sample of the zero set: nearer than the gradient flow from the query
    reference, reference_distance, reference_converged = without.closest_point(queries, tolerance=1e-6)
    assert reference_converged.all()
    np.testing.assert_array_equal(distance, reference_distance)
    nearest = cKDTree(zero_set_sample(oracle, 30_000)).query(queries)[0]
    excess = np.linalg.norm(closest - queries, axis=1) - nearest
    reference_excess = np.linalg.norm(reference - queries, axis=1) - nearest
    assert np.median(excess) <= 0.4 * np.median(reference_excess)
    assert excess.mean() <= 0.8 * reference_excess.mean()


def zero_set_sample(oracle, count: int, seed: int = 0) -> np.ndarray:
    """Points of the bumpy sphere's F = 0 along random rays from its centre (bisection; the shape is star-shaped)."""
    directions = np.random.default_rng(seed).normal(size=(count, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    inner, outer = np.full(count, 0.5 * SPHERE_RADIUS * SCALE), np.full(count, 1.5 * SPHERE_RADIUS * SCALE)
    assert np.all(oracle(CENTER + directions * inner[:, None]) < 0) and np.all(oracle(CENTER + directions * outer[:, None]) > 0)
    for _ in range(30):
        middle = 0.5 * (inner + outer)
        inside = oracle(CENTER + directions * middle[:, None]) < 0
        inner, outer = np.where(inside, middle, inner), np.where(inside, outer, middle)
    return CENTER + directions * (0.5 * (inner + outer))[:, None]


def test_a_far_query_on_a_distance_keeps_its_newton_step(tmp_path, executor):
    """Where F is a distance (an analytic sphere), far queries land on the nearest point after one step."""
    bundle = make_sphere_bundle(tmp_path / "sphere", center=CENTER, scale=SCALE)
    model = SdfModel(bundle, executor, EngineConfig(cover_levels=4))
    model.warm(timeout=None)
    queries = far_queries(100, seed=9)
    far, _ = model._cover_starts(model.zero_set_cover(), model._to_normalised(queries))
    assert far.sum() >= 25
    projections = []
    project = model._closest_normalised
    model._closest_normalised = lambda x, *args: projections.append(len(x)) or project(x, *args)
    closest, _, converged = model.closest_point(queries)
    assert converged.all()
    offsets = queries - CENTER
    world_radius = SPHERE_RADIUS * SCALE
    np.testing.assert_allclose(closest, CENTER + world_radius * offsets / np.linalg.norm(offsets, axis=1, keepdims=True),
                               atol=1e-5)
    assert sum(projections) == len(queries) - far.sum()  # the far ones were never projected


SKEW = np.array([0.6, -0.3, 1.0])


class SkewedPlane:
    """F = slope z; its projection lands on z = 0 along SKEW, not along the normal, and counts its points."""

    def __init__(self, slope: float, fails_from=None):
        self.slope, self.fails_from, self.projected = slope, fails_from, 0

    def field(self, x, gradient=False):
        value = self.slope * np.asarray(x, dtype=np.float64)[:, 2]
        return (value, np.tile([0.0, 0.0, self.slope], (len(x), 1))) if gradient else value

    def project(self, x, iterations=None, newton_anywhere=False):
        x = np.asarray(x, dtype=np.float64)
        self.projected += len(x)
        converged = np.ones(len(x), dtype=bool)
        if self.fails_from is not None:
            converged[np.isclose(x[:, 2], self.fails_from)] = False
        return x - x[:, 2:3] * SKEW, self.field(x), converged, np.tile([0.0, 0.0, 1.0], (len(x), 1))


def plane_queries(count: int = 50):
    rng = np.random.default_rng(3)
    x0 = rng.uniform(-1, 1, size=(count, 3)) + [0, 0, 2]
    far = np.arange(count) % 5 != 0
    starts = x0.copy()
    starts[far] = x0[far] * [1, 1, 0] + rng.normal(scale=0.3, size=(far.sum(), 3)) * [1, 1, 0] + [0, 0, 0.1]
    return x0, far, starts


def test_far_queries_land_from_the_cover_then_tangent_steps_approach_the_nearest_point():
    plane = SkewedPlane(0.5)  # not a distance: no Newton shortcut
    x0, far, starts = plane_queries()
    x, value, converged = project_from_cover(plane.project, plane.field, 1e-9, x0, far, starts)
    assert converged.all()
    np.testing.assert_array_equal(value, 0.5 * x0[:, 2])  # F at the query, also where the start was the cover's
    nearest = x0 * [1, 1, 0]
    landed = np.where(far[:, None], plane.project(starts)[0], plane.project(x0)[0])
    # on a plane every tangent step lands nearer, halving the offset from the nearest point each round
    np.testing.assert_allclose(x - nearest, (1 - TANGENT_STEP) ** TANGENT_ROUNDS * (landed - nearest), atol=1e-12)
    error, landed_error = (np.linalg.norm(a - nearest, axis=1) for a in (x, landed))
    assert np.all(error <= 0.5 * landed_error + 1e-12) and landed_error.min() > 0.01


def test_a_cover_start_that_does_not_converge_is_projected_from_the_query():
    plane = SkewedPlane(0.5, fails_from=0.1)  # from every cover start
    x0, far, starts = plane_queries()
    x, _, converged = project_from_cover(plane.project, plane.field, 1e-9, x0, far, starts)
    assert converged.all()
    nearest = x0 * [1, 1, 0]
    landed = plane.project(x0)[0]
    np.testing.assert_allclose(x - nearest, (1 - TANGENT_STEP) ** TANGENT_ROUNDS * (landed - nearest), atol=1e-12)


def test_an_unconverged_answer_takes_no_tangent_step():
    plane = SkewedPlane(0.5, fails_from=2.0)
    x0 = np.array([[0.0, 0.0, 2.0], [1.0, 0.0, 1.0]])
    x, _, converged = project_from_cover(plane.project, plane.field, 1e-9, x0, np.zeros(2, dtype=bool), x0)
    np.testing.assert_array_equal(converged, [False, True])
    np.testing.assert_array_equal(x[0], x0[0] - 2.0 * SKEW)
    assert np.linalg.norm(x[1] - [1.0, 0.0, 0.0]) < np.linalg.norm(SKEW[:2])


def test_where_f_is_a_distance_a_far_query_keeps_its_newton_step():
    plane = SkewedPlane(1.0)
    x0, far, starts = plane_queries()
    x, _, converged = project_from_cover(plane.project, plane.field, 1e-9, x0, far, starts)
    assert converged.all()
    np.testing.assert_array_equal(x[far], x0[far] * [1, 1, 0])  # the foot of the normal, at once
    assert plane.projected == (1 + TANGENT_ROUNDS) * (~far).sum()  # the near ones: a landing, then tangent steps


def test_queries_near_the_surface_start_where_they_are(models):
    model, without, oracle = models
    rng = np.random.default_rng(8)
    directions = rng.normal(size=(200, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    near = CENTER + SCALE * directions * (SPHERE_RADIUS + rng.uniform(-0.01, 0.01, size=(200, 1)))
    first = model.closest_point(near)
    second = without.closest_point(near)
    for a, b in zip(first, second):
        np.testing.assert_array_equal(a, b)


def test_the_service_setting_chooses_the_search(tmp_path):
    from fastapi.testclient import TestClient

    from lipsdf.service.api.app import create_app
    from lipsdf.service.config import Settings

    for setting in ("descent", "nearest"):
        app = create_app(Settings(store=tmp_path / setting, query_threads=1, closest_point_search=setting))
        with TestClient(app):
            assert app.state.store._engine_config.closest_point_search == setting


def test_a_failed_cover_build_leaves_the_closest_point_starting_at_the_queries(tmp_path, executor):
    bundle = make_sphere_bundle(tmp_path / "sphere", center=CENTER, scale=SCALE)
    model = SdfModel(bundle, executor, EngineConfig(cover_levels=4))
    descent = SdfModel(bundle, executor, EngineConfig(cover_levels=4, closest_point_search="descent"))

    def broken_build():
        raise MemoryError("no room for the cover")

    model._cover._build = broken_build
    queries = far_queries(50, seed=4)
    closest, distance, converged = model.closest_point(queries)
    assert converged.all()
    assert model.certificates()["zero_set_cover"]["state"] == "failed"
    for a, b in zip((closest, distance, converged), descent.closest_point(queries)):
        np.testing.assert_array_equal(a, b)


def test_a_cover_still_building_at_the_deadline_answers_deadline_exceeded(tmp_path, executor):
    import threading

    from lipsdf.service.core.load_limits import DeadlineExceeded, deadline

    bundle = make_sphere_bundle(tmp_path / "sphere", center=CENTER, scale=SCALE)
    model = SdfModel(bundle, executor, EngineConfig(cover_levels=4))
    release = threading.Event()
    build = model._cover._build
    model._cover._build = lambda: release.wait(30) and build()
    try:
        with deadline(0.3), pytest.raises(DeadlineExceeded, match="zero-set cover"):
            model.closest_point(far_queries(10))
    finally:
        release.set()
    assert model.zero_set_cover(wait=True) is not None
    closest, _, converged = model.closest_point(far_queries(10))
    assert converged.all()
