"""Swept spheres against exact oracles: the analytic sphere (closed form) and the bumpy sphere (dense sampling)."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from lipsdf.service.core.engine import EngineConfig, SdfModel
from lipsdf.service.core.errors import InvalidInput
from lipsdf.service.core.sweeps import sweep_segments
from tests.service_fixtures import (SPHERE_RADIUS, ball_samples, bumpy_model, make_sphere_bundle, oracle_field,
                                    oscillating_detail)

CENTER = np.array([1.0, 0.5, -0.5])
SCALE = 2.0
RADIUS = SPHERE_RADIUS * SCALE  # the analytic sphere's world radius


@pytest.fixture(scope="module")
def executor():
    with ThreadPoolExecutor(2) as pool:
        yield pool


@pytest.fixture(scope="module", params=[True, False], ids=["cover", "no cover"])
def sphere(request, tmp_path_factory, executor):
    bundle = make_sphere_bundle(tmp_path_factory.mktemp("sweep") / "sphere", center=CENTER, scale=SCALE)
    return SdfModel(bundle, executor, EngineConfig(chunk_points=256, zero_set_cover=request.param, cover_levels=4))


def segment_distance(start, end, point):
    """Smallest distance from ``point`` to each segment, and the parameter where it is reached."""
    offset = end - start
    length2 = np.einsum("ij,ij->i", offset, offset)
    t = np.clip(np.einsum("ij,ij->i", point - start, offset) / np.where(length2 > 0, length2, 1.0), 0.0, 1.0)
    return np.linalg.norm(start + t[:, None] * offset - point, axis=1), t


def first_touch(start, end, r):
    """Exact first parameter where a sphere of radius r moving from start to end touches the analytic sphere."""
    # |start + t (end - start) - CENTER| = RADIUS + r, smallest root in [0, 1]
    d, offset = start - CENTER, end - start
    a = np.einsum("ij,ij->i", offset, offset)
    b = 2 * np.einsum("ij,ij->i", d, offset)
    c = np.einsum("ij,ij->i", d, d) - (RADIUS + r) ** 2
    root = (-b - np.sqrt(np.maximum(b * b - 4 * a * c, 0.0))) / (2 * a)
    return np.where(c <= 0, 0.0, root)


def random_segments(rng, n, spread=3.0, length=1.5):
    start = CENTER + rng.uniform(-spread, spread, size=(n, 3))
    end = start + rng.normal(size=(n, 3)) * length
    radius = rng.uniform(0.0, 0.4, size=n)
    return start, end, radius


def test_a_sweep_is_free_exactly_when_the_analytic_sphere_is_missed(sphere):
    rng = np.random.default_rng(0)
    start, end, radius = random_segments(rng, 3000)
    free, contact, clearance = sphere.sweep(np.column_stack([start, end, radius]))
    gap = segment_distance(start, end, CENTER)[0] - RADIUS - radius
    assert not free[gap <= 0].any()  # never free when the moving sphere meets the model
    assert (clearance[free] <= gap[free] + 1e-5).all() and (clearance[free] >= 0).all()
    assert np.isnan(clearance[~free]).all() and np.isnan(contact[free]).all()
    # the proof holds wherever there is room: 5% of the radius (and 1e-3 for points) is enough
    roomy = gap > np.maximum(0.05 * radius, 1e-3)
    assert free[roomy].mean() > 0.9
    # a contact is never reported after the true first touch
    touching = gap <= 0
    assert (contact[touching] <= first_touch(start[touching], end[touching], radius[touching]) + 1e-6).all()


def test_a_motion_through_the_model_between_two_free_ends_is_caught(sphere):
    """Tunnelling: both ends are certified free, the straight motion between them is not."""
    start = CENTER + np.array([[-3.0, 0.0, 0.0], [0.0, -3.0, 0.2]])
    end = CENTER + np.array([[3.0, 0.0, 0.0], [0.0, 3.0, 0.2]])
    radius = np.array([0.05, 0.1])
    _, ends_free = sphere.clearance(np.column_stack([np.vstack([start, end]), np.tile(radius, 2)]))
    assert ends_free.all()
    free, contact, _ = sphere.sweep(np.column_stack([start, end, radius]))
    assert not free.any()
    expected = first_touch(start, end, radius)
    assert (contact <= expected + 1e-6).all() and (contact > expected - 0.02).all()


def test_degenerate_and_bad_segments(sphere):
    far = CENTER + np.array([5.0, 0.0, 0.0])
    inside = CENTER.copy()
    free, contact, clearance = sphere.sweep([[*far, *far, 0.5], [*inside, *far, 0.1], [*far, *far, 0.0]])
    assert free.tolist() == [True, False, True]
    assert contact[1] == 0.0
    assert clearance[0] == pytest.approx(5.0 - RADIUS - 0.5, abs=0.25 * (5.0 - RADIUS - 0.5) + 1e-6)
    empty = sphere.sweep(np.zeros((0, 7)))
    assert all(a.shape == (0,) for a in empty)
    with pytest.raises(InvalidInput):
        sphere.sweep([[0, 0, 0, 1, 1, 1, -0.1]])
    with pytest.raises(InvalidInput):
        sphere.sweep([[0, 0, 0, 1, 1, 1]])
    with pytest.raises(InvalidInput):
        sphere.sweep([[0, 0, 0, np.nan, 1, 1, 0.1]])


def test_certified_sweeps_of_the_bumpy_sphere_hold_no_point_of_the_model(tmp_path, executor):
    model, oracle = bumpy_model("wendland-c2", tmp_path, executor, CENTER, SCALE, cover_levels=4)
    rng = np.random.default_rng(1)
    start, end, radius = random_segments(rng, 400, spread=2.0, length=0.6)
    radius *= 0.5
    free, contact, clearance = model.sweep(np.column_stack([start, end, radius]))
    assert 0.2 < free.mean() < 0.95
    directions = rng.normal(size=(120, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    shells = np.concatenate([np.ones(60), rng.uniform(0, 1, size=60) ** (1 / 3)])[:, None]
    for i in np.flatnonzero(free)[:40]:
        along = start[i] + np.linspace(0, 1, 150)[:, None] * (end[i] - start[i])
        # every sphere along the motion, grown by the certified clearance, holds only F > 0
        samples = (along[:, None, :] + (radius[i] + clearance[i]) * shells * directions).reshape(-1, 3)
        assert oracle(samples).min() > 0.0
    moving = np.flatnonzero(~free & (contact > 0))
    assert moving.size > 20
    for i in moving[:40]:
        # before t_contact the motion is proven: the spheres there hold only F > 0
        along = start[i] + np.linspace(0, contact[i], 60)[:-1, None] * (end[i] - start[i])
        samples = (along[:, None, :] + radius[i] * shells * directions).reshape(-1, 3)
        assert oracle(samples).min() > 0.0


def test_the_value_bound_certifies_sweeps_past_oscillating_weights(tmp_path, executor):
    centers, weights, sigma = oscillating_detail()
    levels = [(sigma, "wendland-c2", len(centers))]
    bundle = make_sphere_bundle(tmp_path / "oscillating", center=CENTER, scale=SCALE, centers=centers,
                                weights=weights, sigma=sigma, kernel="wendland-c2")
    model = SdfModel(bundle, executor, EngineConfig(zero_set_cover=False))
    rng = np.random.default_rng(15)
    # short motions 0.1-0.16 outside the sphere, spheres of 0.02-0.04 less than that: free, in the support
    normal = rng.normal(size=(200, 3))
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    gap = rng.uniform(0.1, 0.16, size=200)
    start = normal * (SPHERE_RADIUS + gap[:, None])
    tangent = np.cross(normal, rng.normal(size=(200, 3)))
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    end = start + 0.05 * tangent
    radius = gap - rng.uniform(0.03, 0.05, size=200)
    segments = np.column_stack([CENTER + SCALE * start, CENTER + SCALE * end, SCALE * radius])
    free, _, clearance = model.sweep(segments)
    slopes_alone = SdfModel(bundle, executor, EngineConfig(zero_set_cover=False, value_bound=False))
    free_by_slopes, _, _ = slopes_alone.sweep(segments)
    assert free_by_slopes.mean() < 0.5 and free.mean() > 0.9 and not (free_by_slopes & ~free).any()
    for i in np.flatnonzero(free)[:25]:
        along = start[i] + np.linspace(0, 1, 40)[:, None] * (end[i] - start[i])
        samples = np.concatenate([ball_samples(point, radius[i] + clearance[i] / SCALE, 200, rng)
                                  for point in along])
        assert oracle_field(samples, centers, weights, levels=levels).min() > 0.0


def test_sweep_segments_with_an_exact_radius_function():
    """Unit level: a point obstacle at the origin, free radius = distance to it."""
    start = np.array([[-1.0, 0.1, 0.0], [-1.0, 0.5, 0.0]])
    end = np.array([[1.0, 0.1, 0.0], [1.0, 0.5, 0.0]])
    free, contact, clearance = sweep_segments(start, end, np.array([0.2, 0.2]),
                                              lambda p, r: np.linalg.norm(p, axis=1))
    assert free.tolist() == [False, True]
    assert contact[0] <= (1.0 - np.sqrt(0.2 ** 2 - 0.1 ** 2)) / 2 + 1e-9
    assert 0.0 < clearance[1] <= 0.3 + 1e-12
