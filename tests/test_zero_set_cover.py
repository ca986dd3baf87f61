"""The zero-set cover: certificates against dense sampling, and the queries that use it against the reference ones."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from lipsdf.service.core.zero_set_cover import ZeroSetCover, build_cover
from tests.service_fixtures import BUMPY_KINDS, bumpy_model

CENTER = np.array([0.5, 1.0, -1.5])
SCALE = 1.5


@pytest.fixture(scope="module")
def executor():
    with ThreadPoolExecutor(2) as pool:
        yield pool


@pytest.fixture(scope="module", params=BUMPY_KINDS)
def models(request, tmp_path_factory, executor):
    """(model with the cover, the same bundle without it, oracle)."""
    directory = tmp_path_factory.mktemp("cover")
    with_cover, oracle = bumpy_model(request.param, directory, executor, CENTER, SCALE, cover_levels=4)
    without, _ = bumpy_model(request.param, tmp_path_factory.mktemp("reference"), executor, CENTER, SCALE,
                             zero_set_cover=False)
    return with_cover, without, oracle


def to_world(x):
    return CENTER + SCALE * np.asarray(x)


def leaf_boxes(cover: ZeroSetCover, nodes: np.ndarray):
    """Corners of the given leaves, found back by locating their centres' descent (brute force over the tree)."""
    dims = np.array(cover.root_nodes.shape)
    lower = np.zeros((cover.nodes, 3))
    size = np.zeros(cover.nodes)
    grid = np.stack(np.meshgrid(*[np.arange(n) for n in dims], indexing="ij"), axis=-1).reshape(-1, 3)
    roots = cover.root_nodes.reshape(-1)
    lower[roots] = cover.lo + grid * cover.root_cell
    size[roots] = cover.root_cell
    for node in range(cover.nodes):  # breadth first: a parent comes before its children
        child = cover.first_child[node]
        if child >= 0:
            for octant in range(8):
                bits = np.array([(octant >> axis) & 1 for axis in range(3)])
                lower[child + octant] = lower[node] + bits * size[node] / 2
                size[child + octant] = size[node] / 2
    return lower[nodes], size[nodes]


def test_free_leaves_keep_their_sign_and_their_distance_bound(models):
    """No point of a certified-free leaf, nor within its bound of it, has the other sign or is a zero."""
    model, _, oracle = models
    cover = model.zero_set_cover()
    rng = np.random.default_rng(0)
    leaves = np.flatnonzero((cover.first_child < 0) & (cover.sign != 0))
    assert leaves.size > 100
    finest = cover.root_cell / 2 ** (cover.levels - 1)
    lower, size = leaf_boxes(cover, leaves)
    # the smallest leaves lie nearest the zero set: test all of those and a random share of the rest
    small = np.flatnonzero(size <= 2 * finest + 1e-12)
    picks = np.concatenate([rng.choice(small, min(400, small.size), replace=False),
                            rng.choice(leaves.size, 200, replace=False)])
    for i in picks:
        node, corner, side = leaves[i], lower[i], size[i]
        inner = corner + side * rng.uniform(0, 1, size=(150, 3))
        corners = corner + side * np.array([[(k >> a) & 1 for a in range(3)] for k in range(8)])
        points = np.vstack([inner, corners])
        directions = rng.normal(size=(len(points), 3))
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        reach = float(cover.bound[node]) * rng.uniform(0, 1, size=(len(points), 1)) ** (1 / 3)
        samples = np.vstack([points, points + directions * reach])
        assert (np.sign(oracle(to_world(samples))) == cover.sign[node]).all()
    # a point's located leaf is the one whose box holds it
    x = rng.uniform(cover.lo, cover.lo + np.array(cover.root_nodes.shape) * cover.root_cell, size=(5000, 3))
    found = cover.locate(x)
    assert (found.lower <= x + 1e-12).all() and (x < found.upper + 1e-12).all()
    assert (cover.first_child[found.node] < 0).all()


def test_the_cover_certifies_most_of_space_in_little_memory(models):
    model, _, _ = models
    cover = model.zero_set_cover()
    info = cover.describe()
    assert info["leaves"] == info["free_leaves"] + info["crossed_leaves"]
    assert info["nodes"] == cover.root_nodes.size + 8 * int((cover.first_child >= 0).sum())
    rng = np.random.default_rng(1)
    x = rng.uniform(model._domain_lo, model._domain_hi, size=(20000, 3))
    assert cover.locate(x).free.mean() > 0.8
    assert info["bytes"] < 16 * info["nodes"] + cover.root_nodes.nbytes
    # points outside the cover's box are never reported free
    outside = cover.locate(np.array([[50.0, 0, 0], [0, -50.0, 0]]))
    assert not outside.free.any() and (outside.node == -1).all()


def test_raycast_with_the_cover_finds_the_reference_hits(models):
    model, reference, oracle = models
    rng = np.random.default_rng(2)
    n = 400
    origins = to_world(rng.normal(size=(n, 3)) * 1.2)
    directions = to_world(rng.uniform(-0.6, 0.6, size=(n, 3))) - origins
    ours = model.raycast(origins, directions, tolerance=1e-7)
    theirs = reference.raycast(origins, directions, tolerance=1e-7)
    assert (ours[0] == theirs[0]).all() and ours[0].sum() > n // 3
    np.testing.assert_allclose(ours[1][ours[0]], theirs[1][ours[0]], atol=1e-6)
    # no overshoot: nothing of the other sign between the origin and the hit
    units = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    for i in np.flatnonzero(ours[0])[:100]:
        along = origins[i] + np.linspace(0, ours[1][i], 400)[:-1, None] * units[i]
        values = oracle(along)
        assert (np.sign(values) == np.sign(values[0])).all()


def test_clearance_with_the_cover_proves_more_and_never_a_colliding_sphere(models):
    model, reference, oracle = models
    rng = np.random.default_rng(3)
    n = 3000
    centres = np.vstack([to_world(rng.uniform(-1.3, 1.3, size=(n // 2, 3))),
                         to_world(0.5 * rng.normal(size=(n - n // 2, 3)))])
    radii = SCALE * rng.uniform(0.01, 0.3, size=n)
    spheres = np.column_stack([centres, radii])
    clearance, free = model.clearance(spheres)
    ref_clearance, ref_free = reference.clearance(spheres)
    np.testing.assert_array_equal(clearance, ref_clearance)
    # with an exact network F(c) is the distance outside the support, so the cover can add proofs only inside it
    assert (free >= ref_free).all()
    flags, margin = model.collision(spheres)
    np.testing.assert_array_equal(flags, free)
    assert (margin >= 0).all() and (margin[~flags] == 0).all() and (margin[flags] > 0).mean() > 0.8
    directions = rng.normal(size=(800, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    shells = rng.uniform(0, 1, size=(800, 1)) ** (1 / 3)
    for i in rng.choice(np.flatnonzero(flags), 300, replace=False):
        # the sphere grown by its margin holds only F > 0
        samples = centres[i] + directions * (radii[i] + margin[i]) * np.vstack([np.ones((100, 1)), shells[100:]])
        assert oracle(samples).min() > 0.0
    reference_flags, reference_margin = reference.collision(spheres)
    np.testing.assert_array_equal(reference_flags, ref_free)
    assert (reference_margin[reference_flags] >= 0).all()


def test_collision_settles_free_space_without_the_network(models):
    model, _, _ = models
    model.zero_set_cover()
    model.contact_witnesses()  # built (evaluating F) before the query's own evaluations are counted
    rows = []
    original = model.field

    def counting(x, gradient=False):
        rows.append(len(x))
        return original(x, gradient)

    model.field = counting
    try:
        rng = np.random.default_rng(4)
        # within the cover's box (the model's domain), clear of the detail band
        x = rng.uniform(model._domain_lo, model._domain_hi, size=(4000, 3))
        far = to_world(x[np.linalg.norm(x, axis=1) > 0.65])
        flags, _ = model.collision(np.column_stack([far, np.full(len(far), 0.02 * SCALE)]))
    finally:
        del model.field
    assert flags.mean() > 0.95
    assert sum(rows) < 0.1 * len(far)


def test_build_cover_on_an_exact_sphere_certifies_all_but_a_shell():
    """With F = |x| - 0.5 and the 1-Lipschitz radius, only cells within a half-diagonal of the sphere stay crossed."""
    def value(x):
        return np.linalg.norm(x, axis=1) - 0.5

    cover = build_cover(-np.ones(3), np.ones(3), value, lambda x, margin, v: margin, root_cells=8, levels=4)
    rng = np.random.default_rng(5)
    x = rng.uniform(-1, 1, size=(50000, 3))
    leaves = cover.locate(x)
    exact = value(x)
    finest_half_diagonal = np.sqrt(3) / 2 * cover.root_cell / 8
    assert (np.sign(exact[leaves.free]) == leaves.sign[leaves.free]).all()
    assert (np.abs(exact[leaves.free]) >= leaves.bound[leaves.free]).all()
    # every point farther than two finest diagonals (plus the rounding allowance) from the sphere is certified
    assert leaves.free[np.abs(exact) > 4 * finest_half_diagonal + 1e-4].all()
    with pytest.raises(ValueError):
        build_cover(-np.ones(3), np.ones(3), value, lambda x, margin, v: margin, levels=0)


def test_queries_arriving_during_the_build_run_without_the_cover_instead_of_waiting(tmp_path, executor,
                                                                                    monkeypatch):
    """The first query starts the cover's build in the background; neither it nor one arriving meanwhile waits,
    and both answer as the reference does."""
    import threading

    from lipsdf.service.core import engine as engine_module

    model, _ = bumpy_model("quadratic", tmp_path / "m", executor, CENTER, SCALE, cover_levels=3)
    reference, _ = bumpy_model("quadratic", tmp_path / "r", executor, CENTER, SCALE, zero_set_cover=False)
    started, release = threading.Event(), threading.Event()
    real_build = engine_module.build_cover

    def slow_build(*args, **kwargs):
        started.set()
        assert release.wait(30)
        return real_build(*args, **kwargs)

    monkeypatch.setattr(engine_module, "build_cover", slow_build)
    rng = np.random.default_rng(6)
    spheres = np.column_stack([to_world(rng.uniform(-1, 1, size=(500, 3))), np.full(500, 0.05)])
    first = threading.Thread(target=model.clearance, args=(spheres,))
    first.start()
    assert started.wait(30)
    # the build is held: this call must not wait for it, and it answers as the reference does
    clearance, free = model.clearance(spheres)
    ref_clearance, ref_free = reference.clearance(spheres)
    np.testing.assert_allclose(clearance, ref_clearance, rtol=1e-12)
    np.testing.assert_array_equal(free, ref_free)
    assert model.zero_set_cover(wait=False) is None
    assert model.certificates()["zero_set_cover"]["state"] == "building"
    # the query that started the build did not wait for it either
    first.join(30)
    assert not first.is_alive()
    release.set()
    assert model.zero_set_cover(wait=True) is not None
    state = model.certificates()["zero_set_cover"]
    assert state["state"] == "ready" and state["nodes"] > 0 and state["seconds"] > 0


def test_a_failed_build_is_reported_and_queries_go_on_without_the_cover(tmp_path, executor, monkeypatch):
    from lipsdf.service.core import engine as engine_module

    model, _ = bumpy_model("quadratic", tmp_path / "m", executor, CENTER, SCALE, cover_levels=3)
    reference, _ = bumpy_model("quadratic", tmp_path / "r", executor, CENTER, SCALE, zero_set_cover=False)

    def failing_build(*args, **kwargs):
        raise MemoryError("no room for the cover")

    monkeypatch.setattr(engine_module, "build_cover", failing_build)
    assert model.certificates()["zero_set_cover"] == {"state": "not started"}
    states = model.warm(timeout=30)
    assert states["zero_set_cover"]["state"] == "failed"
    assert "MemoryError: no room for the cover" in states["zero_set_cover"]["error"]
    assert states["far_field_bound"]["state"] == "ready"
    assert model.zero_set_cover(wait=False) is None
    with pytest.raises(MemoryError):
        model.zero_set_cover(wait=True)
    rng = np.random.default_rng(8)
    spheres = np.column_stack([to_world(rng.uniform(-1, 1, size=(300, 3))), np.full(300, 0.05)])
    clearance, free = model.clearance(spheres)
    ref_clearance, ref_free = reference.clearance(spheres)
    np.testing.assert_allclose(clearance, ref_clearance, rtol=1e-12)
    np.testing.assert_array_equal(free, ref_free)
    assert reference.certificates()["zero_set_cover"] == {"state": "disabled"}
