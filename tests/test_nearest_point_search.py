"""Far closest-point queries start from the nearest possibly crossed leaf of the zero-set cover."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from lipsdf.service.core.nearest_point_search import TANGENT_ROUNDS, TANGENT_STEP, CrossedLeafIndex, crossed_leaves, project_from_cover
from tests.service_fixtures import SPHERE_RADIUS, bumpy_model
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
    # the answer is the nearer of the cover start's landing and the reference's (the gradient flow from the
    # query): never farther than the reference's, nearer for some queries
    reference, reference_distance, reference_converged = without.closest_point(queries, tolerance=1e-6)
    assert reference_converged.all()
    np.testing.assert_array_equal(distance, reference_distance)
    travel = np.linalg.norm(closest - queries, axis=1)
    reference_travel = np.linalg.norm(reference - queries, axis=1)
    assert np.all(travel <= reference_travel + 1e-12)
    nearer = travel < reference_travel - 1e-6
    assert nearer.sum() >= 5, nearer.sum()
    kept = travel >= reference_travel - 1e-12
    np.testing.assert_array_equal(closest[kept], reference[kept])


SKEW = np.array([0.6, -0.3, 1.0])


def skewed_plane_projection(x):
    """Onto the plane z = 0 along SKEW, not along the normal: (landing, F = z at x, converged, normal)."""
    x = np.asarray(x, dtype=np.float64)
    return x - x[:, 2:3] * SKEW, x[:, 2].copy(), np.ones(len(x), dtype=bool), np.tile([0.0, 0.0, 1.0], (len(x), 1))


def test_the_nearer_landing_is_kept_then_tangent_steps_approach_the_nearest_point():
    rng = np.random.default_rng(3)
    x0 = rng.uniform(-1, 1, size=(50, 3)) + [0, 0, 2]
    far = np.arange(50) % 5 != 0
    starts = x0.copy()
    starts[far] = x0[far] * [1, 1, 0] + rng.normal(scale=0.3, size=(far.sum(), 3)) * [1, 1, 0] + [0, 0, 0.1]
    x, value, converged = project_from_cover(skewed_plane_projection, x0, far, starts)
    assert converged.all()
    np.testing.assert_array_equal(value, x0[:, 2])  # F at the query, also where the start was the cover's
    nearest = x0 * [1, 1, 0]
    chosen = skewed_plane_projection(x0)[0]  # near queries: their own projection
    landings = np.stack([chosen[far], skewed_plane_projection(starts[far])[0]])
    first = np.linalg.norm(landings - x0[far], axis=2).argmin(axis=0)
    chosen[far] = landings[first, np.arange(far.sum())]  # far ones: the nearer of the two
    # on a plane every tangent step lands nearer, halving the offset from the nearest point each round
    np.testing.assert_allclose(x - nearest, (1 - TANGENT_STEP) ** TANGENT_ROUNDS * (chosen - nearest), atol=1e-12)
    error, chosen_error = (np.linalg.norm(a - nearest, axis=1) for a in (x, chosen))
    assert np.all(error <= 0.5 * chosen_error + 1e-12) and chosen_error.min() > 0.01


def test_a_landing_that_did_not_converge_is_not_kept():
    x0 = np.array([[0.0, 0.0, 2.0], [1.0, 0.0, 2.0]])
    starts = np.array([[0.1, 0.0, 0.1], [1.0, 0.0, 2.0]])
    far = np.array([True, False])

    def project_not_from_the_query(x):
        landing, value, converged, normal = skewed_plane_projection(x)
        converged[np.isclose(x[:, 2], 2.0)] = False  # from any query
        return landing, value, converged, normal

    x, _, converged = project_from_cover(project_not_from_the_query, x0, far, starts)
    np.testing.assert_array_equal(converged, [True, False])
    assert x[0, 2] == 0.0 and np.linalg.norm(x[0] - x0[0]) < np.linalg.norm(starts[0] - SKEW * 0.1 - x0[0]) + 1e-12
    np.testing.assert_array_equal(x[1], skewed_plane_projection(x0[1:])[0][0])  # not converged, not moved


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
