"""The compiled ray march against the reference marcher (numpy steps): the same answers, bit for bit."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from lipsdf.service.core import zero_set_cover
from lipsdf.service.core.engine import EngineConfig, SdfModel
from tests.service_fixtures import BUMPY_KINDS, bumpy_model, make_sphere_bundle

CENTER = np.array([0.25, -0.5, 1.0])
SCALE = 1.25


@pytest.fixture(scope="module")
def executor():
    with ThreadPoolExecutor(2) as pool:
        yield pool


@pytest.fixture(scope="module", params=[(kind, cover) for kind in BUMPY_KINDS for cover in (True, False)],
                ids=lambda p: f"{p[0]}-{'cover' if p[1] else 'no cover'}")
def pair(request, tmp_path_factory, executor):
    """(compiled, reference, oracle) on one bumpy bundle, both with or both without the zero-set cover."""
    kind, cover = request.param
    compiled, oracle = bumpy_model(kind, tmp_path_factory.mktemp("compiled"), executor, CENTER, SCALE,
                                   zero_set_cover=cover)
    reference, _ = bumpy_model(kind, tmp_path_factory.mktemp("reference"), executor, CENTER, SCALE,
                               zero_set_cover=cover, compiled_march=False)
    compiled.warm(timeout=None)
    reference.warm(timeout=None)
    return compiled, reference, oracle


def ray_set(rng, n):
    """Rays of every kind: towards the sphere, past it (grazing and missing), from inside, along axes."""
    origins = CENTER + SCALE * rng.normal(size=(n, 3)) * 1.5
    targets = CENTER + SCALE * rng.uniform(-1.1, 1.1, size=(n, 3))
    directions = targets - origins
    inside = n // 8
    origins[:inside] = CENTER + SCALE * rng.uniform(-0.3, 0.3, size=(inside, 3))
    axis = rng.integers(0, 3, size=n // 8)
    directions[inside:inside + n // 8] = 0.0
    directions[inside + np.arange(n // 8), axis] = rng.choice([-1.0, 1.0], size=n // 8)
    return origins, directions


def assert_same_answers(ours, theirs):
    for name, a, b in zip(("hit", "t", "points", "normals"), ours, theirs):
        assert np.array_equal(a, b, equal_nan=True), name


@pytest.mark.parametrize("n", [1, 7, 300, 1500])
def test_compiled_march_gives_the_reference_answers_bit_for_bit(pair, n):
    compiled, reference, _ = pair
    origins, directions = ray_set(np.random.default_rng(n), n)
    ours = compiled.raycast(origins, directions, tolerance=1e-7)
    assert_same_answers(ours, reference.raycast(origins, directions, tolerance=1e-7))
    if n >= 300:  # the rows are taken in Morton order from 256 on: that path too
        assert 0 < ours[0].sum() < n


def test_compiled_march_keeps_max_distance_and_tolerance(pair):
    compiled, reference, oracle = pair
    origins, directions = ray_set(np.random.default_rng(5), 400)
    for options in ({"max_distance": 0.8 * SCALE}, {"tolerance": 1e-4 * SCALE}):
        ours = compiled.raycast(origins, directions, **options)
        assert_same_answers(ours, reference.raycast(origins, directions, **options))
    hit, t, points, _ = compiled.raycast(origins, directions, tolerance=1e-6)
    assert np.abs(oracle(points[hit])).max() <= 1.5e-6
    units = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    for i in np.flatnonzero(hit)[:60]:  # no overshoot: F keeps its sign from the origin to the hit
        values = oracle(origins[i] + np.linspace(0.0, t[i], 300)[:-1, None] * units[i])
        assert (np.sign(values) == np.sign(values[0])).all()


def test_rays_that_round_across_a_crossing_are_bisected_alike(tmp_path, executor, monkeypatch):
    """Where a certified step lands on the other side (float rounding), both marchers bisect the same bracket."""
    from lipsdf.service.core import engine

    monkeypatch.setattr(engine, "RAY_OVERRELAXATION", 1.0)  # plain certified steps only
    centers = np.array([[0.5, 0.0, 0.0], [0.0, 0.5, 0.0]], np.float32)
    bundle = make_sphere_bundle(tmp_path / "b", centers=centers, weights=np.array([0.01, -0.01], np.float32),
                                sigma=0.2, kernel="wendland-c2")
    bisected = []
    bisect = SdfModel._bisect_crossing
    monkeypatch.setattr(SdfModel, "_bisect_crossing", lambda self, o, *rest: bisected.append(len(o)) or bisect(
        self, o, *rest))
    models = [SdfModel(bundle, executor, EngineConfig(zero_set_cover=False, compiled_march=compiled))
              for compiled in (True, False)]
    origins = np.tile([[-2.0, 0.0, 0.0]], (64, 1)) + np.random.default_rng(3).normal(scale=0.05, size=(64, 3))
    directions = np.tile([[1.0, 0.0, 0.0]], (64, 1))
    # a tolerance below the rounding of F makes the last certified steps overshoot by rounding
    answers = [model.raycast(origins, directions, tolerance=1e-300) for model in models]
    assert_same_answers(*answers)
    assert answers[0][0].all() and sum(bisected) == 2 * 64  # every ray, in both, ended by bisection


def test_a_kdtree_field_marches_the_reference_way(tmp_path, executor):
    model, oracle = bumpy_model("wendland-c2", tmp_path, executor, CENTER, SCALE, detail_index="kdtree")
    grid, _ = bumpy_model("wendland-c2", tmp_path / "grid", executor, CENTER, SCALE)
    origins, directions = ray_set(np.random.default_rng(9), 200)
    hit, t, points, _ = model.raycast(origins, directions, tolerance=1e-7)
    grid_hit, grid_t, _, _ = grid.raycast(origins, directions, tolerance=1e-7)
    assert (hit == grid_hit).all() and hit.sum() > 50
    np.testing.assert_allclose(t[hit], grid_t[hit], atol=1e-6)
    assert np.abs(oracle(points[hit])).max() <= 1.5e-7


@pytest.mark.parametrize("kind", BUMPY_KINDS)
def test_leaf_skipping_stays_in_free_leaves_and_stops_at_crossed_ones(kind, tmp_path, executor):
    compiled, oracle = bumpy_model(kind, tmp_path, executor, CENTER, SCALE)
    cover = compiled.zero_set_cover()
    rng = np.random.default_rng(4)
    n = 500
    o = rng.normal(size=(n, 3)) * 1.5
    u = rng.uniform(-0.8, 0.8, size=(n, 3)) - o
    u[:40, 1] = 0.0
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    t, t_exit = compiled._ray_domain(o, u, np.inf)
    start = t.copy()
    moved = zero_set_cover.skip_free_leaves(cover, o, u, t, t_exit, np.arange(n))
    assert moved.any() and (t >= start).all() and ((t > start) == moved).all()
    for i in np.flatnonzero(moved)[:80]:
        # the skipped stretch keeps F's sign and lies farther than zero from the zero set
        along = o[i] + np.linspace(start[i], min(t[i], t_exit[i]), 200)[:, None] * u[i]
        values = oracle(CENTER + SCALE * along)
        assert (np.sign(values) == np.sign(values[0])).all()
    stopped = moved & (t <= t_exit)
    leaves = cover.locate(o[stopped] + t[stopped, None] * u[stopped])
    assert stopped.any() and not leaves.free.any()  # a ray in the domain stops only at a possibly crossed leaf
