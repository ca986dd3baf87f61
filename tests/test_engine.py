"""Engine against exact oracles: an analytic sphere network plus optional detail field."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
from scipy.spatial.distance import cdist
import onnx
import pytest

from lipsdf.service.core.bundle import read_bundle
from lipsdf.service.core.detail import BOUND_SUM_SLACK, DetailField
from lipsdf.service.core.engine import EngineConfig, SdfModel, build_value_only_network
from lipsdf.service.core.errors import InvalidInput
from lipsdf.service.core.kernels import MAX_ABS_DPHI
from tests.service_fixtures import (BUMPY_KINDS, SPHERE_RADIUS, ball_samples, bumpy_detail, bumpy_model,
                                    make_sphere_bundle, oracle_field, oscillating_detail, sphere_network,
                                    two_level_detail)

CENTER = np.array([1.0, -2.0, 0.5])
SCALE = 2.0
WORLD_RADIUS = SPHERE_RADIUS * SCALE


@pytest.fixture(scope="module")
def executor():
    with ThreadPoolExecutor(2) as pool:
        yield pool


@pytest.fixture(scope="module")
def plain(tmp_path_factory, executor):
    """Sphere of world radius 1 around CENTER, no detail field."""
    bundle = make_sphere_bundle(tmp_path_factory.mktemp("plain") / "sphere", center=CENTER, scale=SCALE)
    return SdfModel(bundle, executor, EngineConfig(chunk_points=64))


@pytest.fixture(scope="module", params=BUMPY_KINDS)
def bumpy(request, tmp_path_factory, executor):
    """Sphere with a random signed detail field: (model, oracle)."""
    return bumpy_model(request.param, tmp_path_factory.mktemp("bumpy"), executor, CENTER, SCALE)


def random_points(rng, n, spread=1.6):
    return CENTER + rng.uniform(-spread, spread, size=(n, 3))


# ------------------------------------------------------------------ detail field

@pytest.mark.parametrize("kernel", ["quadratic", "wendland-c2"])
def test_grid_matches_kdtree_baseline(kernel):
    rng = np.random.default_rng(1)
    centers = rng.uniform(-1, 1, size=(3000, 3))
    weights = rng.normal(scale=0.01, size=3000)
    grid = DetailField(centers, weights, 0.08, kernel)
    tree = DetailField(centers, weights, 0.08, kernel, index="kdtree")
    points = np.vstack([centers[:50], rng.uniform(-1.3, 1.3, size=(3000, 3))])
    radii = rng.uniform(0.0, 0.2, size=len(points))
    value_grid, gradient_grid = grid.evaluate(points, gradient=True)
    value_tree, gradient_tree = tree.evaluate(points, gradient=True)
    assert np.abs(value_tree).max() > 1e-3
    np.testing.assert_allclose(value_grid, value_tree, rtol=0, atol=1e-14)
    np.testing.assert_allclose(gradient_grid, gradient_tree, rtol=0, atol=1e-12)
    np.testing.assert_allclose(grid.evaluate(points), value_tree, rtol=0, atol=1e-14)
    np.testing.assert_array_equal(grid.support_mask(points), tree.support_mask(points))
    np.testing.assert_allclose(grid.local_weight_sum(points, radii), tree.local_weight_sum(points, radii), atol=1e-13)
    np.testing.assert_allclose(grid.gradient_bound(points, radii), tree.gradient_bound(points, radii), atol=1e-11)
    np.testing.assert_array_equal(grid.nearest_center_distance(points), tree.nearest_center_distance(points))


def test_grid_rows_cut_to_the_ball_keep_every_centre_within_reach():
    """Centres just inside a ball, in every direction (the corners of the ball's cells included), are found."""
    rng = np.random.default_rng(21)
    sigma = 0.05
    points = rng.uniform(-1, 1, size=(4000, 3))
    directions = rng.normal(size=(4000, 3))
    directions[:1000] = np.sign(directions[:1000])  # towards the cells' corners, where rows are cut
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    centers = points + (1.0 - 1e-6) * sigma * directions
    weights = rng.uniform(0.5, 1.0, size=len(centers))
    grid = DetailField(centers, weights, sigma, "wendland-c2")
    assert grid.support_mask(points).all()
    assert (grid.evaluate(points) > 0).all()
    radius = 0.5 * sigma
    near = points + (1.0 - 1e-6) * radius * directions
    expected = (cdist(near, centers) <= radius) @ weights
    np.testing.assert_allclose(grid.local_weight_sum(near, radius), expected, rtol=1e-12)
    assert (expected >= weights).all()


@pytest.mark.parametrize("kernel", ["quadratic", "wendland-c2"])
def test_detail_value_is_the_same_with_and_without_the_gradient(kernel):
    """Bit for bit: a value query and a gradient query must not give two distances for one point."""
    rng = np.random.default_rng(3)
    centers = rng.normal(size=(20000, 3)) * [0.6, 0.4, 0.05]
    weights = rng.normal(scale=0.01, size=len(centers))
    field = DetailField(centers, weights, 0.09, kernel)
    points = np.vstack([centers[:100], centers[:2000] + rng.normal(scale=0.02, size=(2000, 3))])
    value, _ = field.evaluate(points, gradient=True)
    assert (value != 0).mean() > 0.9
    np.testing.assert_array_equal(field.evaluate(points), value)


@pytest.mark.parametrize("kernel", ["quadratic", "wendland-c2"])
def test_detail_matches_brute_force_and_finite_differences(kernel):
    rng = np.random.default_rng(2)
    centers = rng.uniform(-0.5, 0.5, size=(400, 3))
    weights = rng.normal(scale=0.02, size=400)
    sigma = 0.2
    field = DetailField(centers, weights, sigma, kernel)
    points = rng.uniform(-0.7, 0.7, size=(300, 3))
    values, gradients = field.evaluate(points, gradient=True)
    brute = oracle_field(points, centers, weights, sigma, kernel) - (np.linalg.norm(points, axis=1) - SPHERE_RADIUS)
    np.testing.assert_allclose(values, brute, atol=1e-12)
    h = 1e-6
    for axis in range(3):
        step = np.zeros(3)
        step[axis] = h
        numeric = (field.evaluate(points + step) - field.evaluate(points - step)) / (2 * h)
        np.testing.assert_allclose(gradients[:, axis], numeric, atol=1e-6)
    inside = np.linalg.norm(points[:, None] - centers[None], axis=2).min(axis=1) < sigma
    np.testing.assert_array_equal(field.support_mask(points), inside)


@pytest.mark.parametrize("kernel", ["quadratic", "wendland-c2"])
def test_gradient_bound_is_rigorous_and_tighter_than_weight_sum(kernel):
    rng = np.random.default_rng(3)
    centers = rng.uniform(-0.3, 0.3, size=(200, 3))
    weights = rng.normal(scale=0.02, size=200)
    sigma = 0.15
    field = DetailField(centers, weights, sigma, kernel)
    balls = rng.uniform(-0.4, 0.4, size=(40, 3))
    radii = rng.uniform(0.0, 0.1, size=40)
    bound = field.gradient_bound(balls, radii)
    loose = MAX_ABS_DPHI[kernel] / sigma * field.local_weight_sum(balls, sigma + radii)
    assert (bound <= loose + 1e-12).all() and bound.sum() < 0.9 * loose.sum()
    for centre, radius, limit in zip(balls, radii, bound):
        directions = rng.normal(size=(2000, 3))
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        samples = centre + directions * radius * rng.uniform(0, 1, size=(2000, 1)) ** (1 / 3)
        _, gradients = field.evaluate(samples, gradient=True)
        assert np.linalg.norm(gradients, axis=1).max() <= limit + 1e-12


@pytest.mark.parametrize("kernel", ["quadratic", "wendland-c2"])
def test_ball_range_bounds_d_on_every_ball_and_is_exact_for_one_centre(kernel):
    rng = np.random.default_rng(13)
    centers = rng.uniform(-0.3, 0.3, size=(300, 3))
    weights = rng.normal(scale=0.02, size=300)
    grid = DetailField(centers, weights, 0.15, kernel)
    tree = DetailField(centers, weights, 0.15, kernel, index="kdtree")
    balls = np.vstack([centers[:10], rng.uniform(-0.5, 0.5, size=(50, 3))])
    radii = np.concatenate([np.zeros(5), rng.uniform(0.0, 0.2, size=55)])
    lower, upper = grid.ball_range(balls, radii)
    for a, b in zip((lower, upper), tree.ball_range(balls, radii)):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-15)
    for centre, radius, low, high in zip(balls, radii, lower, upper):
        values = grid.evaluate(np.vstack([centre, ball_samples(centre, radius, 2000, rng)]))
        assert low <= values.min() and values.max() <= high
    # no centre within sigma + radius: exactly 0
    far_lower, far_upper = grid.ball_range(np.array([[3.0, 0.0, 0.0]]), 0.5)
    assert far_lower[0] == 0.0 and far_upper[0] == 0.0
    # one centre: the bounds are its values at the ball's nearest and farthest points from it
    single = DetailField(np.zeros((1, 3)), np.array([-0.3]), 0.2, kernel)
    offset, radius = 0.12, 0.05
    low, high = single.ball_range(np.array([[offset, 0.0, 0.0]]), radius)
    at_far, at_near = single.evaluate(np.array([[offset + radius, 0.0, 0.0], [offset - radius, 0.0, 0.0]]))
    assert low[0] == pytest.approx(at_near, abs=1e-9) and high[0] == pytest.approx(at_far, abs=1e-9)


def test_clearance_value_bound_certifies_through_oscillating_weights(tmp_path, executor):
    """Weights alternating in sign on the sphere: the slopes add up, the values cancel."""
    rng = np.random.default_rng(14)
    centers, weights, sigma = oscillating_detail()
    bundle = read_bundle(make_sphere_bundle(tmp_path / "oscillating", center=CENTER, scale=SCALE, centers=centers,
                                            weights=weights, sigma=sigma, kernel="wendland-c2").path)
    model = SdfModel(bundle, executor)
    # spheres whose radius reaches well into the support from outside it
    normal = rng.normal(size=(300, 3))
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    gap = rng.uniform(0.1, 0.16, size=300)
    centres = normal * (SPHERE_RADIUS + gap[:, None])
    radii = gap - rng.uniform(0.01, 0.03, size=300)
    levels = [(sigma, "wendland-c2", len(centers))]
    value = oracle_field(centres, centers, weights, levels=levels)
    _, free = model.clearance(np.column_stack([CENTER + SCALE * centres, SCALE * radii]))
    # what the slope proof alone proves: F(c) > a + Lambda (r - a)
    a = np.maximum(np.linalg.norm(centres[:, None] - centers[None], axis=2).min(axis=1) - sigma, 0.0)
    slope_proof = value > a + (1.0 + model.detail.gradient_bound(centres, radii)) * (radii - a)
    assert slope_proof.mean() < 0.2 and free.mean() > 0.9
    slopes_alone = SdfModel(bundle, executor, EngineConfig(zero_set_cover=False, value_bound=False))
    np.testing.assert_array_equal(slopes_alone.clearance(np.column_stack([CENTER + SCALE * centres,
                                                                           SCALE * radii]))[1], slope_proof)
    for centre, radius in zip(centres[free][:60], radii[free][:60]):
        samples = ball_samples(centre, radius, 1500, rng)
        assert (oracle_field(samples, centers, weights, levels=levels) > 0.0).all()
    # the collision mode gives the same flags, and a margin the value proof backs: B(c, r + margin) holds no zero
    flags, margin = model.collision(np.column_stack([CENTER + SCALE * centres, SCALE * radii]))
    np.testing.assert_array_equal(flags, free)
    by_value = free & ~slope_proof
    assert (margin[by_value] > 0.0).all()
    for centre, radius in zip(centres[by_value][:30], radii[by_value][:30] + margin[by_value][:30] / SCALE):
        samples = ball_samples(centre, radius, 1500, rng)
        assert (oracle_field(samples, centers, weights, levels=levels) > 0.0).all()


def test_empty_detail_field_is_zero():
    field = DetailField(np.zeros((0, 3)), np.zeros(0), 0.1, "quadratic")
    points = np.random.default_rng(0).normal(size=(5, 3))
    values, gradients = field.evaluate(points, gradient=True)
    assert not values.any() and not gradients.any()
    assert not field.support_mask(points).any()
    assert not field.local_weight_sum(points, 1.0).any()
    assert np.isinf(field.nearest_center_distance(points)).all()


def test_detail_field_refuses_bad_input():
    field = DetailField(np.zeros((1, 3)), np.ones(1), 0.1, "quadratic")
    with pytest.raises(ValueError):
        field.evaluate(np.zeros((2, 2)))
    with pytest.raises(ValueError):
        field.evaluate(np.array([[np.nan, 0, 0]]))
    with pytest.raises(ValueError):
        field.local_weight_sum(np.zeros((1, 3)), -1.0)
    with pytest.raises(ValueError):
        DetailField(np.zeros((1, 3)), np.ones(1), 0.0, "quadratic")
    with pytest.raises(ValueError):
        DetailField(np.zeros((1, 3)), np.ones(1), 0.1, "gaussian")


def test_value_only_network_drops_the_gradient_branch():
    import onnxruntime as ort

    full = sphere_network()
    pruned = build_value_only_network(full)
    model = onnx.load_model_from_string(pruned)
    onnx.checker.check_model(model)
    assert [o.name for o in model.graph.output] == ["value"]
    assert len(model.graph.node) < len(onnx.load_model_from_string(full).graph.node)
    points = np.random.default_rng(0).normal(size=(10, 3)).astype(np.float32)
    value_full, _ = ort.InferenceSession(full).run(["value", "gradient"], {"points": points})
    (value_pruned,) = ort.InferenceSession(pruned).run(["value"], {"points": points})
    np.testing.assert_array_equal(value_full, value_pruned)


# ------------------------------------------------------------------ exact sphere

def test_value_and_gradient_exact(plain):
    points = random_points(np.random.default_rng(4), 500)
    offsets = points - CENTER
    norms = np.linalg.norm(offsets, axis=1)
    np.testing.assert_allclose(plain.value(points), norms - WORLD_RADIUS, atol=1e-6)
    distance, gradient = plain.gradient(points)
    np.testing.assert_allclose(distance, norms - WORLD_RADIUS, atol=1e-6)
    np.testing.assert_allclose(gradient, offsets / norms[:, None], atol=1e-6)


def test_closest_point_exact(plain):
    points = random_points(np.random.default_rng(5), 500)
    offsets = points - CENTER
    norms = np.linalg.norm(offsets, axis=1)
    closest, distance, converged = plain.closest_point(points)
    assert converged.all()
    np.testing.assert_allclose(closest, CENTER + WORLD_RADIUS * offsets / norms[:, None], atol=1e-5)
    np.testing.assert_allclose(distance, norms - WORLD_RADIUS, atol=1e-6)


def analytic_ray_sphere(origins, units):
    """First t >= 0 where the ray meets the world sphere (NaN if none)."""
    offset = origins - CENTER
    b = np.einsum("ij,ij->i", offset, units)
    c = np.einsum("ij,ij->i", offset, offset) - WORLD_RADIUS**2
    disc = b * b - c
    root = np.sqrt(np.where(disc >= 0, disc, np.nan))
    near, far = -b - root, -b + root
    return np.where(near >= 0, near, np.where(far >= 0, far, np.nan))


def test_raycast_exact(plain):
    rng = np.random.default_rng(6)
    origins = random_points(rng, 600, spread=3.0)
    targets = CENTER + rng.uniform(-1.2, 1.2, size=(600, 3))
    directions = (targets - origins) * rng.uniform(0.1, 10, size=(600, 1))  # not unit length
    hit, t, points, normals = plain.raycast(origins, directions)
    units = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    expected = analytic_ray_sphere(origins, units)
    grazing = np.abs(np.linalg.norm(np.cross(origins - CENTER, units), axis=1) - WORLD_RADIUS) < 1e-3
    assert hit.sum() > 200 and (~hit).sum() > 50
    np.testing.assert_array_equal(hit[~grazing], np.isfinite(expected)[~grazing])
    # |F| <= tolerance at the hit: along the ray that is tolerance / cos(angle) before the crossing.
    cosine = np.abs(np.einsum("ij,ij->i", units[hit], normals[hit]))
    assert (t[hit] <= expected[hit] + 1e-6).all()
    assert (expected[hit] - t[hit] <= 1e-5 * SCALE / cosine + 1e-6).all()
    np.testing.assert_allclose(points[hit], origins[hit] + t[hit, None] * units[hit], atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(points[hit] - CENTER, axis=1), WORLD_RADIUS, atol=1e-4)
    np.testing.assert_allclose(normals[hit], (points[hit] - CENTER) / WORLD_RADIUS, atol=1e-3)
    assert np.isnan(t[~hit]).all() and np.isnan(points[~hit]).all() and np.isnan(normals[~hit]).all()


def test_raycast_from_inside_and_max_distance(plain):
    origins = np.repeat(CENTER[None], 3, axis=0)
    directions = np.eye(3)
    hit, t, _, _ = plain.raycast(origins, directions)
    assert hit.all()
    np.testing.assert_allclose(t, WORLD_RADIUS, atol=1e-5)
    outside = CENTER + np.array([[5.0, 0, 0]])
    towards = np.array([[-1.0, 0, 0]])
    assert plain.raycast(outside, towards, max_distance=3.9)[0].tolist() == [False]
    hit, t, _, _ = plain.raycast(outside, towards, max_distance=4.1)
    assert hit.tolist() == [True] and abs(t[0] - 4.0) < 1e-5


def test_clearance_exact(plain):
    rng = np.random.default_rng(7)
    centres = random_points(rng, 300, spread=3.0)
    radii = rng.uniform(0, 1.5, size=300)
    clearance, free = plain.clearance(np.column_stack([centres, radii]))
    exact = np.linalg.norm(centres - CENTER, axis=1) - WORLD_RADIUS - radii
    np.testing.assert_allclose(clearance, exact, atol=1e-6)
    np.testing.assert_array_equal(free[np.abs(exact) > 1e-5], exact[np.abs(exact) > 1e-5] > 0)


def test_chunking_does_not_change_results(tmp_path, executor):
    bundle = read_bundle(make_sphere_bundle(tmp_path / "s", center=CENTER, scale=SCALE, centers=bumpy_detail()[0],
                                            weights=bumpy_detail()[1], sigma=bumpy_detail()[2]).path)
    small = SdfModel(bundle, executor, EngineConfig(chunk_points=7, march_chunk_points=7, sphere_chunk_points=7))
    large = SdfModel(bundle, executor, EngineConfig(chunk_points=100_000, march_chunk_points=100_000,
                                                    sphere_chunk_points=100_000))
    rng = np.random.default_rng(8)
    points = random_points(rng, 100)
    directions = rng.normal(size=(100, 3))
    spheres = np.column_stack([points, rng.uniform(0.0, 0.3, size=100)])
    np.testing.assert_array_equal(small.value(points), large.value(points))
    for query in ("clearance", "collision"):
        for a, b in zip(getattr(small, query)(spheres), getattr(large, query)(spheres)):
            np.testing.assert_array_equal(a, b)
    for a, b in zip(small.closest_point(points), large.closest_point(points)):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(small.raycast(points, directions), large.raycast(points, directions)):
        np.testing.assert_array_equal(a, b)


def test_empty_batches(plain):
    empty = np.zeros((0, 3))
    assert plain.value(empty).shape == (0,)
    distance, gradient = plain.gradient([])
    assert distance.shape == (0,) and gradient.shape == (0, 3)
    closest, distance, converged = plain.closest_point(empty)
    assert closest.shape == (0, 3) and converged.dtype == bool
    hit, t, points, normals = plain.raycast(empty, empty)
    assert hit.shape == (0,) and points.shape == (0, 3)
    clearance, free = plain.clearance(np.zeros((0, 4)))
    assert clearance.shape == (0,) and free.shape == (0,)


@pytest.mark.parametrize("call", [
    lambda m: m.value([[0.0, 0.0]]),
    lambda m: m.value([[0.0, np.nan, 0.0]]),
    lambda m: m.value([[0.0, np.inf, 0.0]]),
    lambda m: m.value([["a", 0, 0]]),
    lambda m: m.gradient(np.zeros((2, 3, 1))),
    lambda m: m.raycast([[0, 0, 0]], [[0, 0, 0]]),
    lambda m: m.raycast([[0, 0, 0]], [[1, 0, 0], [1, 0, 0]]),
    lambda m: m.raycast([[0, 0, 0]], [[1, 0, 0]], max_distance=-1.0),
    lambda m: m.raycast([[0, 0, 0]], [[1, 0, 0]], max_distance=float("nan")),
    lambda m: m.clearance([[0, 0, 0, -0.1]]),
    lambda m: m.clearance([[0, 0, 0]]),
    lambda m: m.closest_point([[0, 0, 0]], max_iterations=0),
    lambda m: m.closest_point([[0, 0, 0]], max_iterations=2.5),
    lambda m: m.closest_point([[0, 0, 0]], tolerance=0.0),
    lambda m: m.closest_point([[0, 0, 0]], tolerance="small"),
])
def test_invalid_input(plain, call):
    with pytest.raises(InvalidInput):
        call(plain)


# ------------------------------------------------------------------ with a detail field

def test_detail_values_and_gradients(bumpy):
    model, oracle = bumpy
    points = random_points(np.random.default_rng(9), 400, spread=0.8)
    np.testing.assert_allclose(model.value(points), oracle(points), atol=2e-6)
    distance, gradient = model.gradient(points)
    h = 1e-5
    for axis in range(3):
        step = np.zeros(3)
        step[axis] = h
        numeric = (oracle(points + step) - oracle(points - step)) / (2 * h)
        np.testing.assert_allclose(gradient[:, axis], numeric, atol=1e-4)


def test_detail_closest_points_lie_on_the_surface(bumpy):
    model, oracle = bumpy
    points = random_points(np.random.default_rng(10), 300, spread=1.4)
    closest, distance, converged = model.closest_point(points, tolerance=1e-6)
    assert converged.mean() > 0.99
    assert np.abs(oracle(closest[converged])).max() <= 1.5e-6
    np.testing.assert_allclose(distance, oracle(points), atol=2e-6)
    # No zero of F lies closer than |F| / K, so neither can the projection.
    travelled = np.linalg.norm(closest - points, axis=1)
    assert (travelled >= np.abs(distance) / model.lipschitz_bound - 1e-6).all()


def test_projection_steps_land_on_the_zero_set_with_fewer_bounds_and_gradients(tmp_path, executor):
    """Near the surface Newton-first steps bound the gradient on few points, secant steps also evaluate few gradients;
    all three kinds of steps land on F = 0 as the reference does."""
    rng = np.random.default_rng(12)
    directions = rng.normal(size=(400, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    # within the Newton zone (|F| below the finest sigma, 0.15 normalised here) and outside it
    near = CENTER + SCALE * directions * (SPHERE_RADIUS + rng.uniform(-0.05, 0.05, size=(400, 1)))
    far = CENTER + SCALE * directions[:100] * (SPHERE_RADIUS + 0.4)
    points = np.concatenate([near, far])
    answers, bounded, gradients, values = {}, {}, {}, {}
    for steps in ("bounded", "newton", "secant"):
        # without the cover (its build would count bounds) and from the query: the steps alone
        model, oracle = bumpy_model("wendland-c2", tmp_path / steps, executor, CENTER, SCALE, projection_steps=steps,
                                    zero_set_cover=False, closest_point_search="descent")
        assert model.detail.finest_sigma > 0.05
        counted, evaluated = [], {True: 0, False: 0}
        bound, field = model.zero_free_radius, model.field
        model.zero_free_radius = lambda x, *args, **kwargs: counted.append(len(x)) or bound(x, *args, **kwargs)
        model.field = lambda x, gradient=False: evaluated.__setitem__(gradient, evaluated[gradient] + len(x)) or \
            field(x, gradient)
        closest, distance, converged = model.closest_point(points, tolerance=1e-6)
        assert converged.all()
        assert np.abs(oracle(closest)).max() <= 1.5e-6
        np.testing.assert_allclose(distance, oracle(points), atol=2e-6)
        answers[steps], bounded[steps] = closest, sum(counted)
        gradients[steps], values[steps] = evaluated[True], evaluated[False]
    # the far points need certified steps in every mode; the near ones only in the reference
    for steps in ("newton", "secant"):
        assert bounded[steps] >= 100 and bounded[steps] < 0.5 * bounded["bounded"]
        assert np.linalg.norm(answers[steps] - answers["bounded"], axis=1).max() <= 0.02 * SCALE
    # the secant steps check their progress with values: under half the Newton steps' gradients, and less work
    # counting a value as half a value and gradient (what the network's two graphs cost)
    assert values["newton"] == values["bounded"] == 0
    assert gradients["secant"] < 0.5 * gradients["newton"]
    assert gradients["secant"] + 0.5 * values["secant"] < 0.8 * gradients["newton"]


def test_projection_steps_are_checked(tmp_path, executor):
    bundle = make_sphere_bundle(tmp_path / "sphere", center=CENTER, scale=SCALE)
    with pytest.raises(ValueError, match="projection_steps"):
        SdfModel(bundle, executor, EngineConfig(projection_steps="halley"))
    with pytest.raises(ValueError, match="closest_point_search"):
        SdfModel(bundle, executor, EngineConfig(closest_point_search="nearer"))


def test_certified_free_never_contains_the_model(bumpy):
    """Dense sampling of every certified sphere finds no point with F <= 0."""
    model, oracle = bumpy
    rng = np.random.default_rng(11)
    centres = random_points(rng, 400, spread=1.3)
    value = oracle(centres)
    radii = np.abs(value) * rng.uniform(0.2, 1.2, size=400)
    clearance, free = model.clearance(np.column_stack([centres, radii]))
    np.testing.assert_allclose(clearance, value - radii, atol=2e-6)
    assert 40 < free.sum() < 400
    directions = rng.normal(size=(1500, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    shells = np.concatenate([np.ones(500), rng.uniform(0, 1, size=1000) ** (1 / 3)])
    for centre, radius in zip(centres[free], radii[free]):
        samples = centre + directions * (radius * shells)[:, None]
        assert oracle(samples).min() > 0.0
    # Spheres reaching through the surface are never certified.
    assert not free[value - radii <= 0].any()


def test_raycast_never_passes_the_first_crossing(bumpy):
    model, oracle = bumpy
    rng = np.random.default_rng(12)
    n = 150
    origins = random_points(rng, n, spread=2.0)
    directions = CENTER + rng.uniform(-0.9, 0.9, size=(n, 3)) - origins
    hit, t, points, _ = model.raycast(origins, directions, tolerance=1e-6)
    units = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    samples = np.linspace(0.0, 6.0, 6001)
    agree = 0
    for i in range(n):
        values = oracle(origins[i] + samples[:, None] * units[i])
        changes = np.flatnonzero(np.sign(values[1:]) != np.sign(values[0]))
        first = samples[changes[0] + 1] if changes.size else np.inf
        if hit[i]:
            assert t[i] <= first + 1e-9
            assert abs(oracle(points[i:i + 1])[0]) <= 1.5e-6
        agree += hit[i] == np.isfinite(first)
    assert agree >= n - 2
    assert hit.sum() > n // 2


def bumpy_points(oracle, rng):
    """600 normalised points around the bumpy sphere and F there (normalised units)."""
    x_world = random_points(rng, 600, spread=0.9)
    return (x_world - CENTER) / SCALE, oracle(x_world) / SCALE


def assert_no_sign_change_in_balls(oracle, x, value, radius, rng):
    """Dense samples of every ball B(x, radius), its sphere and inside: F keeps the sign of F(x)."""
    directions = rng.normal(size=(800, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    shells = np.concatenate([np.ones(400), rng.uniform(0, 1, size=400) ** (1 / 3)])
    for point, v, r in zip(x, value, radius):
        samples = point + directions * (r * shells)[:, None]
        assert (np.sign(oracle(CENTER + SCALE * samples)) == np.sign(v)).all()


def test_zero_free_radius_is_rigorous_and_beats_the_global_bound(bumpy):
    """No sign change of F inside any certified ball; near the surface the local bounds beat |F| / K."""
    model, oracle = bumpy
    rng = np.random.default_rng(13)
    x, value = bumpy_points(oracle, rng)
    radius = model.zero_free_radius(x, np.abs(value))
    assert (radius >= np.abs(value) / model.lipschitz_bound - 1e-15).all() and (radius <= np.abs(value) + 1e-15).all()
    assert_no_sign_change_in_balls(oracle, x, value, radius, rng)
    in_support = model.detail.support_mask(x)
    assert in_support.sum() > 100
    assert np.median(radius[in_support] / np.abs(value[in_support])) > 2.0 / model.lipschitz_bound


def test_a_smaller_ball_for_the_slopes_stays_rigorous_and_within_the_cap(bumpy):
    """``ball`` (what the raycast passes: 1.25x its last radius) caps the proof and keeps it sound."""
    model, oracle = bumpy
    rng = np.random.default_rng(17)
    x, value = bumpy_points(oracle, rng)
    full = model.zero_free_radius(x, np.abs(value))
    ball = np.abs(value) * rng.uniform(0.05, 1.5, size=len(x))
    radius = model.zero_free_radius(x, np.abs(value), ball=ball)
    near = np.abs(value) > model.detail.support_distance_lower_bound(x)
    assert (radius[near] <= ball[near] + 1e-15).all() and (radius <= np.abs(value) + 1e-15).all()
    assert_no_sign_change_in_balls(oracle, x, value, radius, rng)
    # a ball below |F| but above the radius the ball of |F| proves reaches fewer centres: the proof only grows
    roomy = near & (ball >= full) & (ball < np.abs(value))
    assert roomy.sum() > 20 and (radius[roomy] >= full[roomy] - 1e-15).all()


def test_step_terms_bound_the_gradient_on_every_smaller_ball():
    rng = np.random.default_rng(14)
    centers = rng.uniform(-0.3, 0.3, size=(200, 3))
    weights = rng.normal(scale=0.02, size=200)
    field = DetailField(centers, weights, 0.15, "wendland-c2")
    tree = DetailField(centers, weights, 0.15, "wendland-c2", index="kdtree")
    balls = rng.uniform(-0.4, 0.4, size=(40, 3))
    radii = rng.uniform(0.0, 0.1, size=40)
    bounds, nearest, terms = field.step_terms(balls, radii)
    tree_bounds, tree_nearest, tree_terms = tree.step_terms(balls, radii)
    np.testing.assert_allclose(terms, tree_terms, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(nearest, tree_nearest, rtol=1e-14)  # the grid's loop may fuse multiply-adds
    exact = np.linalg.norm(balls[:, None] - centers[None], axis=2).min(axis=1)
    np.testing.assert_allclose(nearest[np.isfinite(nearest)], exact[np.isfinite(nearest)])
    assert (exact[~np.isfinite(nearest)] >= 0.15 + radii[~np.isfinite(nearest)]).all()
    _, gradient_at_centre = field.evaluate(balls, gradient=True)
    norm_at_centre = np.linalg.norm(gradient_at_centre, axis=1)
    # |grad d(x)|, rounded up by the slack that covers the sums' order
    assert (terms[:, 1] >= norm_at_centre - 1e-15).all()
    assert (terms[:, 1] <= norm_at_centre + BOUND_SUM_SLACK * terms[:, 0] + 1e-15).all()
    for centre, radius, (slope, norm, hessian) in zip(balls, radii, terms):
        for fraction in (1.0, 0.3, 0.05):
            r = radius * fraction
            directions = rng.normal(size=(1000, 3))
            directions /= np.linalg.norm(directions, axis=1, keepdims=True)
            samples = centre + directions * r * rng.uniform(0, 1, size=(1000, 1)) ** (1 / 3)
            _, gradients = field.evaluate(samples, gradient=True)
            assert np.linalg.norm(gradients, axis=1).max() <= min(slope, norm + hessian * r) + 1e-12


def test_nearest_center_lower_bound_never_exceeds_the_distance():
    rng = np.random.default_rng(15)
    centers = rng.normal(scale=0.3, size=(3000, 3))
    field = DetailField(centers, rng.normal(size=3000), 0.05, "quadratic")
    points = np.vstack([rng.uniform(-1.5, 1.5, size=(20000, 3)), centers[:100]])
    exact = field.nearest_center_distance(points)
    lower = field.nearest_center_lower_bound(points)
    assert (lower <= exact + 1e-12).all() and (lower >= 0).all()
    far = exact > 0.5
    assert np.median(lower[far] / exact[far]) > 0.8  # it is a useful bound, not just zero


# ------------------------------------------------------------------ detail field in levels


def test_levels_add_up_and_their_bounds_hold_on_every_ball():
    from lipsdf.service.core.bundle import Level
    from lipsdf.service.core.multilevel import MultilevelDetail

    centers, weights, levels = two_level_detail()
    field = MultilevelDetail(centers, weights, [Level(*level) for level in levels])
    assert field.count == len(weights) and field.sigma == 0.5 and field.finest_sigma == levels[-1][0]
    rng = np.random.default_rng(17)
    points = rng.uniform(-0.9, 0.9, size=(3000, 3))
    base = np.linalg.norm(points, axis=1) - SPHERE_RADIUS
    np.testing.assert_allclose(field.evaluate(points), oracle_field(points, centers, weights, levels=levels) - base,
                               atol=1e-12)
    to_centres = [np.linalg.norm(points[:, None] - centers[None, a:a + n], axis=2).min(axis=1) - s
                  for (s, _, n), a in zip(levels, np.cumsum([0] + [n for _, _, n in levels]))]
    exact_free = np.maximum(np.minimum(*to_centres), 0.0)
    np.testing.assert_allclose(field.support_distance(points), exact_free, atol=1e-6)
    # within a reach: exact below it, the reach itself (a lower bound) beyond; the same with either index
    tree = MultilevelDetail(centers, weights, [Level(*level) for level in levels], index="kdtree")
    for reach in (0.02, 0.1, rng.uniform(0.0, 0.1, size=len(points))):
        assert (exact_free > reach).any() and (exact_free < reach).any()
        np.testing.assert_allclose(field.support_distance(points, reach), np.minimum(exact_free, reach), atol=1e-6)
        np.testing.assert_allclose(tree.support_distance(points, reach), np.minimum(exact_free, reach), atol=1e-6)
    assert (field.support_distance_lower_bound(points) <= exact_free + 1e-6).all()
    np.testing.assert_array_equal(field.support_mask(points), exact_free == 0.0)
    balls, radii = points[:60], rng.uniform(0.0, 0.2, size=60)
    bounds, support_free, _ = field.step_terms(balls, radii)
    reaches = np.isfinite(support_free)
    np.testing.assert_allclose(support_free[reaches], exact_free[:60][reaches], atol=1e-6)
    assert (exact_free[:60][~reaches] >= radii[~reaches] - 1e-9).all()
    for centre, radius, bound in zip(balls, radii, bounds):
        _, gradients = field.evaluate(ball_samples(centre, radius, 500, rng), gradient=True)
        assert np.linalg.norm(gradients, axis=1).max() <= bound + 1e-12


def test_a_format_1_bundle_is_one_level_and_answers_as_before(tmp_path, executor):
    """A bundle written before levels (format 1: no detail.levels) loads as one level with the same answers."""
    import json

    centers, weights, sigma = bumpy_detail()
    bundle = make_sphere_bundle(tmp_path / "new", center=CENTER, scale=SCALE, centers=centers, weights=weights,
                                sigma=sigma, kernel="wendland-c2")
    old = tmp_path / "old"
    old.mkdir()
    for part in bundle.path.iterdir():
        (old / part.name).write_bytes(part.read_bytes())
    manifest = json.loads((old / "manifest.json").read_text())
    manifest["format_version"] = 1
    del manifest["detail"]["levels"]
    (old / "manifest.json").write_text(json.dumps(manifest))
    legacy = read_bundle(old)
    assert [(level.sigma, level.kernel, level.count) for level in legacy.levels] == [(sigma, "wendland-c2", 200)]
    new_model, old_model = (SdfModel(b, executor) for b in (bundle, legacy))
    rng = np.random.default_rng(18)
    points = random_points(rng, 500, spread=1.2)
    np.testing.assert_array_equal(new_model.value(points), old_model.value(points))
    origins = CENTER + np.array([3.0, 0.3, -0.2]) + rng.normal(scale=0.2, size=(64, 3))
    directions = CENTER - origins + rng.normal(scale=0.4, size=(64, 3))
    for a, b in zip(new_model.raycast(origins, directions), old_model.raycast(origins, directions)):
        np.testing.assert_array_equal(a, b)
    spheres = np.hstack([points[:200], rng.uniform(0.01, 0.3, size=(200, 1))])
    for a, b in zip(new_model.clearance(spheres), old_model.clearance(spheres)):
        np.testing.assert_array_equal(a, b)


def test_taylor_radius_is_where_the_integrated_slope_bound_reaches_the_value():
    from lipsdf.service.core.engine import _taylor_radius
    from lipsdf.service.core.ray_march import _taylor_radius as one_ball

    rng = np.random.default_rng(21)
    free = rng.uniform(0.0, 0.01, 500) * (rng.random(500) < 0.5)
    excess = rng.uniform(0.0, 0.05, 500)
    # |grad d(x)| is 0 where x lies outside the support (free > 0)
    gradient_norm = np.where(free > 0, 0.0, rng.uniform(0.0, 2.0, 500))
    hessian = rng.lognormal(3.0, 2.0, 500)
    radius = _taylor_radius(free, excess, gradient_norm, hessian)
    u = radius - free
    # F can change by free + (1 + |grad d(x)|) u + H u^2 / 2 within r = free + u: exactly |F(x)| at r
    change = free + (1.0 + gradient_norm) * u + 0.5 * hessian * u * u
    np.testing.assert_allclose(change, free + excess, rtol=1e-12, atol=1e-15)
    # at least the radius of the slope bounded by its largest value on the ball: free + excess / (A + H r) = r
    a, b = 1.0 + gradient_norm, 1.0 + gradient_norm - hessian * free
    slope_on_ball = (np.sqrt(b * b + 4.0 * hessian * (a * free + excess)) - b) / (2.0 * hessian)
    np.testing.assert_allclose(free + excess / (a + hessian * slope_on_ball), slope_on_ball, rtol=1e-9)
    assert (radius >= slope_on_ball * (1.0 - 1e-12)).all()
    # where the Hessian term outweighs the slope at x, the integral proves a fifth more or better
    curved = hessian * slope_on_ball > a
    assert curved.sum() > 20 and (u[curved] > 1.2 * (slope_on_ball - free)[curved]).all()
    np.testing.assert_array_equal(_taylor_radius(free, excess, gradient_norm, np.zeros(500)),
                                  free + excess / (1.0 + gradient_norm))
    assert (_taylor_radius(free, excess, gradient_norm, np.full(500, np.inf)) == 0).all()
    # the compiled marcher's copy gives the same numbers, bit for bit
    assert all(one_ball(*row) == r for row, r in zip(zip(free, excess, gradient_norm, hessian), radius))


def test_a_query_of_a_few_chunks_is_cut_to_fill_the_threads(tmp_path, executor):
    from lipsdf.service.core.engine import MIN_SPLIT_ROWS, chunk_bounds

    for n, rows, parallel in [(10_000, 8192, 2), (20_000, 8192, 2), (5_000, 8192, 2), (1_500, 1024, 2),
                              (250_000, 1024, 2), (20_000, 8192, 1), (3_000, 8192, 4), (700, 1024, 2), (0, 64, 2)]:
        bounds = chunk_bounds(n, rows, parallel)
        sizes = np.array([stop - start for start, stop in bounds])
        assert sizes.sum() == n and [start for start, _ in bounds] == list(np.cumsum(sizes) - sizes)
        assert n == 0 or (sizes.max() <= rows and sizes.max() - sizes.min() <= 1)
        if n >= parallel * MIN_SPLIT_ROWS and len(bounds) < 100:
            assert len(bounds) % parallel == 0
    assert [stop - start for start, stop in chunk_bounds(10_000, 8192, 2)] == [5000, 5000]
    assert len(chunk_bounds(700, 1024, 2)) == 1  # too few rows to be worth a second chunk

    class Counting:
        """The executor, recording each chunk's rows."""
        def __init__(self):
            self.rows = []

        def submit(self, fn, *args, **kwargs):
            self.rows.append(len(args[0]))
            return executor.submit(fn, *args, **kwargs)

    bundle = read_bundle(make_sphere_bundle(tmp_path / "s", center=CENTER, scale=SCALE, centers=bumpy_detail()[0],
                                            weights=bumpy_detail()[1], sigma=bumpy_detail()[2]).path)
    counting = Counting()
    split = SdfModel(bundle, counting, EngineConfig(march_chunk_points=8192, parallel_chunks=2))
    whole = SdfModel(bundle, executor, EngineConfig(march_chunk_points=8192))
    rng = np.random.default_rng(9)
    origins = random_points(rng, 3000)
    directions = rng.normal(size=(3000, 3))
    for model in (split, whole):
        model.warm(timeout=None)  # the certificates: the raycast then uses the same cover in both
    counting.rows.clear()
    hits = split.raycast(origins, directions)
    assert counting.rows == [1500, 1500]
    for a, b in zip(hits, whole.raycast(origins, directions)):
        np.testing.assert_array_equal(a, b)
