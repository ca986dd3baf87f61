"""Far closest-point queries start from the nearest possibly crossed leaf of the zero-set cover."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from lipsdf.service.core.cover_start import CrossedLeafIndex, crossed_leaves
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
                                     cover_levels=4, cover_start=True)
    without, _ = bumpy_model("wendland-c2", tmp_path_factory.mktemp("reference"), executor, CENTER, SCALE,
                             cover_levels=4)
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
    # the answer is never farther from the query than the reference's (the gradient flow from the query) by
    # more than a finest cell, and nearer on average
    reference, reference_distance, reference_converged = without.closest_point(queries, tolerance=1e-6)
    assert reference_converged.all()
    np.testing.assert_array_equal(distance, reference_distance)
    travel = np.linalg.norm(closest - queries, axis=1)
    reference_travel = np.linalg.norm(reference - queries, axis=1)
    finest = cover.describe()["finest_cell"] * SCALE
    assert np.all(travel <= reference_travel + finest)
    assert travel.mean() < reference_travel.mean()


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


def test_the_service_setting_turns_the_start_on(tmp_path):
    from fastapi.testclient import TestClient

    from lipsdf.service.api.app import create_app
    from lipsdf.service.config import Settings

    for setting in (False, True):
        app = create_app(Settings(store=tmp_path / str(setting), query_threads=1, closest_point_cover_start=setting))
        with TestClient(app):
            assert app.state.store._engine_config.cover_start is setting
