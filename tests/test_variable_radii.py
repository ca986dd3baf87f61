"""Per-centre support radii in one lookup, and the levels that MultilevelDetail merges into one."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.distance import cdist

from lipsdf.service.core.bundle import Level
from lipsdf.service.core.detail import DetailField
from lipsdf.service.core.kernels import phi
from lipsdf.service.core.multilevel import MERGE_MIN_SHARE, MERGE_RADIUS_RATIO, MultilevelDetail, lookup_groups

KERNELS = ["quadratic", "wendland-c2"]


def classes(rng, n=2500):
    """Centres on a noisy sheet, each with one of four radii sigma / 2^(c/6) (the local-support classes)."""
    centers = np.column_stack([rng.uniform(-0.6, 0.6, size=(n, 2)), rng.normal(scale=0.03, size=n)])
    radii = 0.12 / 2.0 ** (rng.integers(0, 4, size=n) / 6.0)
    weights = rng.normal(scale=0.01, size=n)
    return centers, weights, radii


def brute(points, centers, weights, radii, kernel):
    return phi(cdist(points, centers) / radii, kernel) @ weights


def ball_gradients(field, centre, radius, rng, count=1500):
    directions = rng.normal(size=(count, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    samples = centre + directions * radius * rng.uniform(0, 1, size=(count, 1)) ** (1 / 3)
    return np.linalg.norm(field.evaluate(samples, gradient=True)[1], axis=1)


@pytest.mark.parametrize("kernel", KERNELS)
def test_per_centre_radii_match_brute_force_and_the_kdtree(kernel):
    rng = np.random.default_rng(5)
    centers, weights, radii = classes(rng)
    grid = DetailField(centers, weights, radii, kernel)
    tree = DetailField(centers, weights, radii, kernel, index="kdtree")
    assert not grid.uniform and grid.sigma == radii.max()
    points = np.vstack([centers[:40], rng.uniform(-0.8, 0.8, size=(2000, 3)) * [1, 1, 0.2]])
    values, gradients = grid.evaluate(points, gradient=True)
    expected = brute(points, centers, weights, radii, kernel)
    assert np.abs(expected).max() > 1e-3
    np.testing.assert_allclose(values, expected, rtol=0, atol=1e-13)
    np.testing.assert_array_equal(grid.evaluate(points), values)
    tree_values, tree_gradients = tree.evaluate(points, gradient=True)
    np.testing.assert_allclose(tree_values, values, rtol=0, atol=1e-13)
    np.testing.assert_allclose(tree_gradients, gradients, rtol=0, atol=1e-11)
    h = 1e-6
    for axis in range(3):
        step = np.zeros(3)
        step[axis] = h
        numeric = (grid.evaluate(points[40:] + step) - grid.evaluate(points[40:] - step)) / (2 * h)
        np.testing.assert_allclose(gradients[40:, axis], numeric, atol=1e-6)
    within = cdist(points, centers) < radii
    np.testing.assert_array_equal(grid.support_mask(points), within.any(axis=1))
    np.testing.assert_array_equal(tree.support_mask(points), within.any(axis=1))
    np.testing.assert_array_equal(grid.neighbour_count(points), within.sum(axis=1))
    balls = rng.uniform(0.0, 0.1, size=len(points))
    np.testing.assert_allclose(grid.gradient_bound(points, balls), tree.gradient_bound(points, balls), atol=1e-11)


@pytest.mark.parametrize("kernel", KERNELS)
def test_per_centre_gradient_bound_holds_under_dense_sampling(kernel):
    rng = np.random.default_rng(6)
    centers, weights, radii = classes(rng, n=600)
    field = DetailField(centers, weights, radii, kernel)
    balls = np.column_stack([rng.uniform(-0.6, 0.6, size=(30, 2)), rng.normal(scale=0.05, size=30)])
    balls_radii = rng.uniform(0.0, 0.08, size=30)
    bound = field.gradient_bound(balls, balls_radii)
    assert (bound > 0).all()
    for centre, radius, limit in zip(balls, balls_radii, bound):
        assert ball_gradients(field, centre, radius, rng).max() <= limit * (1 + 1e-9) + 1e-12
    # a bound that used the largest radius for every centre would be a different (looser slope) number
    uniform = DetailField(centers, weights, radii.max(), kernel)
    assert not np.allclose(uniform.gradient_bound(balls, balls_radii), bound)


def test_bad_radii_are_refused():
    centers = np.zeros((3, 3))
    weights = np.ones(3)
    for radii in (np.array([0.1, 0.0, 0.1]), np.array([0.1, np.nan, 0.1]), np.array([0.1, 0.1]), -0.1):
        with pytest.raises(ValueError, match="sigma"):
            DetailField(centers, weights, radii, "wendland-c2")


def test_lookup_groups_merge_close_radii_of_one_kernel_only():
    levels = [Level(0.17, "wendland-c2", 30), Level(0.06, "wendland-c2", 200), Level(0.0, "wendland-c2", 0),
              Level(0.0277, "wendland-c2", 900), Level(0.0247, "wendland-c2", 800), Level(0.022, "wendland-c2", 700),
              Level(0.0196, "wendland-c2", 600), Level(0.0150, "wendland-c2", 100), Level(0.0140, "quadratic", 50)]
    # 0.0277 / 0.0196 = 1.41 merges; 0.0277 / 0.0150 = 1.85 does not; another kernel never does
    assert lookup_groups(levels) == [[0], [1], [3, 4, 5, 6], [7], [8]]
    assert 0.0277 / 0.0196 <= MERGE_RADIUS_RATIO < 0.0277 / 0.0150
    # a small level beside a large one of nearly the same radius keeps its own lookup
    small = [Level(0.0287, "wendland-c2", 35), Level(0.0277, "wendland-c2", 300_000)]
    assert 35 < MERGE_MIN_SHARE * 300_035 and lookup_groups(small) == [[0], [1]]


@pytest.mark.parametrize("kernel", KERNELS)
def test_merged_levels_answer_as_their_sum_and_keep_their_bounds(kernel):
    rng = np.random.default_rng(7)
    centers, weights, radii = classes(rng, n=2000)
    order = np.argsort(-radii, kind="stable")
    centers, weights, radii = centers[order], weights[order], radii[order]
    coarse = np.array([[0.0, 0.0, 0.0], [0.3, 0.1, 0.0]])
    values_of, counts = np.unique(radii, return_counts=True)
    levels = [Level(0.5, kernel, 2)] + [Level(float(r), kernel, int(c)) for r, c in zip(values_of[::-1], counts[::-1])]
    all_centers = np.vstack([coarse, centers])
    all_weights = np.concatenate([[0.002, -0.001], weights])
    all_radii = np.concatenate([[0.5, 0.5], radii])
    detail = MultilevelDetail(all_centers, all_weights, levels)
    assert len(detail.fields) == 2 and detail.fields[1].count == 2000 and not detail.fields[1].uniform
    points = np.vstack([centers[:50], rng.uniform(-0.9, 0.9, size=(1500, 3)) * [1, 1, 0.3]])
    values, gradients = detail.evaluate(points, gradient=True)
    np.testing.assert_allclose(values, brute(points, all_centers, all_weights, all_radii, kernel), rtol=0, atol=1e-13)
    separate = [DetailField(all_centers[s:s + lv.count], all_weights[s:s + lv.count], lv.sigma, kernel)
                for lv, s in zip(levels, np.cumsum([0] + [lv.count for lv in levels])[:-1])]
    np.testing.assert_allclose(gradients, sum(f.evaluate(points, gradient=True)[1] for f in separate), atol=1e-12)
    exact_support = (cdist(points, all_centers) - all_radii).min(axis=1)
    support = detail.support_distance(points)
    assert (support <= np.maximum(exact_support, 0.0) + 1e-15).all()
    assert (detail.support_distance_lower_bound(points) <= support + 1e-15).all()
    np.testing.assert_array_equal(detail.support_mask(points), exact_support < 0)
    np.testing.assert_array_equal(detail.neighbour_count(points), (cdist(points, all_centers) < all_radii).sum(axis=1))
    balls = rng.uniform(0.0, 0.06, size=40)
    bound = detail.gradient_bound(points[:40], balls)
    for centre, radius, limit in zip(points[:40], balls, bound):
        assert ball_gradients(detail, centre, radius, rng).max() <= limit * (1 + 1e-9) + 1e-12
