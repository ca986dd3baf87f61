"""Supports that follow local need: a sphere with one thin spike, under an exact sphere network.

The network (|x| - 0.5, exact and 1-Lipschitz) misses the spike entirely, so the spike's centres lie up to
its length from f's zero set while every other centre lies on it. With coarse levels the large support is
confined to the spike and the rest of the surface keeps the finest level's small one; with the paper's single
sigma, the spike sets the support of every centre.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
import trimesh

from lipsdf.service.core.engine import SdfModel
from lipsdf.service.core.fit_config import preset
from lipsdf.service.core.mesh_input import NormalisedMesh
from lipsdf.worker import coarse_levels
from lipsdf.worker.coarse_levels import (OFFSET, REGION_SPACINGS, SPACINGS_PER_SIGMA, STRAGGLER_LEVELS,
                                         STRAGGLER_SHARE)
from lipsdf.worker.export import onnx_session
from lipsdf.worker.fit import Reporter, _onnx_field, fit_detail_field
from lipsdf.worker.sampling import sample_surface
from tests.service_fixtures import SPHERE_RADIUS, ball_samples, make_sphere_bundle, oracle_field, sphere_network

SPIKE_HALF_ANGLE = 0.22  # radians around +z
SPIKE_LENGTH = 0.42  # normalised units beyond the sphere
CONFIG = preset("fast").replace(centers=6000, refine_rounds=0, zero_set_rounds=0, quality_samples=2000,
                                preview=False, threads=1)


def _spiked_sphere(spike_length: float = SPIKE_LENGTH) -> NormalisedMesh:
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=SPHERE_RADIUS)
    vertices = sphere.vertices.copy()
    angle = np.arccos(np.clip(vertices[:, 2] / SPHERE_RADIUS, -1.0, 1.0))
    lift = spike_length * np.clip(1.0 - angle / SPIKE_HALF_ANGLE, 0.0, None) ** 1.5
    vertices *= ((SPHERE_RADIUS + lift) / SPHERE_RADIUS)[:, None]
    return NormalisedMesh(vertices=vertices, faces=np.asarray(sphere.faces), center=np.zeros(3), scale=1.0,
                          source={"file_name": "spiked.obj", "faces": len(sphere.faces)})


def _on_spike(points: np.ndarray, margin: float = 0.0) -> np.ndarray:
    return np.arccos(np.clip(points[:, 2] / np.linalg.norm(points, axis=1), -1, 1)) < SPIKE_HALF_ANGLE + margin


@pytest.fixture(scope="module")
def mesh():
    return _spiked_sphere()


@pytest.fixture(scope="module")
def network_field():
    network = sphere_network()
    return _onnx_field(onnx_session(network, threads=1), onnx_session(network, threads=1))


@pytest.fixture(scope="module")
def fits(mesh, network_field):
    adaptive = fit_detail_field(mesh, network_field, CONFIG, np.random.default_rng(0), Reporter())
    single = fit_detail_field(mesh, network_field, CONFIG.replace(coarse_levels=0), np.random.default_rng(0),
                              Reporter())
    return adaptive, single


@pytest.fixture(scope="module")
def plain_fit(network_field):
    """The same fit of the sphere without its spike."""
    return fit_detail_field(_spiked_sphere(spike_length=0.0), network_field, CONFIG, np.random.default_rng(0),
                            Reporter())


def test_the_large_support_is_confined_to_the_spike(fits, mesh):
    adaptive, single = fits
    assert adaptive.coarse_levels, "the spike's centres are far from f = 0: a coarse level is needed"
    spike = sample_surface(mesh.trimesh, 50_000, np.random.default_rng(3))
    spike = spike[_on_spike(spike)]
    for level in adaptive.coarse_levels:
        # every centre of a large support lies on the spike or within the level's margin of it (its surface
        # centres within REGION_SPACINGS of its spacing, the off-surface ones OFFSET x sigma from those)
        distance_to_spike = np.linalg.norm(level.centers[:, None] - spike[None, ::5], axis=2).min(axis=1)
        margin = REGION_SPACINGS * level.sigma / SPACINGS_PER_SIGMA + OFFSET * level.sigma
        assert distance_to_spike.max() <= margin + 0.01
        assert level.record["surface_centers"] < len(level.weights) <= 3 * level.record["surface_centers"]
        assert level.sigma > adaptive.sigma
    assert adaptive.coarse_levels[0].sigma > 3 * adaptive.sigma
    # the finest level keeps the support the centre spacing asks for, not the spike's
    assert "distance" not in adaptive.sigma_rule and "distance" in single.sigma_rule
    assert adaptive.sigma < 0.25 * single.sigma
    assert adaptive.mean_neighbours < 0.2 * single.mean_neighbours
    assert max(level.sigma for level in adaptive.coarse_levels) <= single.sigma * 1.0001
    assert adaptive.fine_distances.max() * CONFIG.support_scale <= adaptive.sigma * 1.0001


def test_accuracy_on_the_thick_part_matches_a_fit_without_the_spike(fits, plain_fit, mesh, network_field):
    adaptive, _ = fits
    assert not plain_fit.coarse_levels
    surface = sample_surface(mesh.trimesh, 20_000, np.random.default_rng(1))
    # the two meshes share every vertex away from the spike
    thick = surface[~_on_spike(surface, margin=0.6)]
    spike = surface[_on_spike(surface)]

    def abs_field(fit, points):
        points = points.astype(np.float32)
        return np.abs(network_field.values(points) + fit.detail().evaluate(points))

    adaptive_error, plain_error = abs_field(adaptive, thick), abs_field(plain_fit, thick)
    assert adaptive_error.mean() <= 1.25 * plain_error.mean() + 1e-6
    assert np.quantile(adaptive_error, 0.99) <= 2.0 * np.quantile(plain_error, 0.99) + 1e-6
    # the wide level's tail reaches the sphere around the spike's base: the largest error may double there
    assert adaptive_error.max() <= 3.0 * plain_error.max()
    # the spike is restored too: f is 0.1-0.4 off there
    assert abs_field(adaptive, spike).mean() < 0.01 * SPIKE_LENGTH


def test_stragglers_past_the_level_cap_get_a_level_of_their_own(mesh, network_field, monkeypatch):
    capped = CONFIG.replace(coarse_levels=1)
    fit = fit_detail_field(mesh, network_field, capped, np.random.default_rng(0), Reporter())
    monkeypatch.setattr(coarse_levels, "STRAGGLER_SHARE", 0.0)
    cliff = fit_detail_field(mesh, network_field, capped, np.random.default_rng(0), Reporter())
    # one level leaves a few of the spike's centres beyond the finest support's reach; without a level of their
    # own, the paper's rule lets those few set the support of every centre
    assert len(cliff.coarse_levels) == 1
    beyond = cliff.coarse_levels[0].record["far_after"]
    assert 0 < beyond <= STRAGGLER_SHARE * len(cliff.fine_distances)
    assert "distance" in cliff.sigma_rule and f"set by {beyond} of {len(cliff.fine_distances)} centres" in cliff.sigma_rule
    # with one: the cap's level as before, then a small level for the stragglers only
    assert 2 <= len(fit.coarse_levels) <= 1 + STRAGGLER_LEVELS
    assert [level.record["stragglers"] for level in fit.coarse_levels] == [False] + [True] * (len(fit.coarse_levels) - 1)
    assert fit.coarse_levels[0].sigma == pytest.approx(cliff.coarse_levels[0].sigma)
    straggler_level = fit.coarse_levels[1]
    assert straggler_level.record["far_centers"] == beyond
    assert len(straggler_level.weights) < 0.05 * len(fit.weights)
    # the finest support is the spacing floor again, every centre within its reach, and fewer neighbours
    assert "distance" not in fit.sigma_rule and fit.sigma < cliff.sigma / 1.05
    assert fit.fine_distances.max() * CONFIG.support_scale <= fit.sigma * 1.0001
    assert fit.mean_neighbours < 0.9 * cliff.mean_neighbours
    surface = sample_surface(mesh.trimesh, 20_000, np.random.default_rng(5)).astype(np.float32)
    errors = [np.abs(network_field.values(surface) + each.detail().evaluate(surface)) for each in (fit, cliff)]
    assert errors[0].mean() <= 1.25 * errors[1].mean() + 1e-6
    assert errors[0].max() <= 2.0 * errors[1].max()


def test_every_bound_holds_under_dense_sampling(fits, tmp_path):
    adaptive, _ = fits
    detail = adaptive.detail()
    centers = np.concatenate([level.centers for level in adaptive.coarse_levels] + [adaptive.centers])
    weights = np.concatenate([level.weights for level in adaptive.coarse_levels] + [adaptive.weights])
    levels = [(level.sigma, level.kernel, len(level.weights)) for level in adaptive.coarse_levels]
    # the finest level's support classes (local supports), in the order of adaptive.centers
    levels += [(sigma, kernel, len(part)) for part, _, sigma, kernel in adaptive.fine_parts()]
    rng = np.random.default_rng(2)
    # |grad F| below the stored K on random points of the support, and below the local bounds on random balls
    points = np.concatenate([centers[rng.integers(len(centers), size=4000)] + rng.normal(scale=0.02, size=(4000, 3)),
                             rng.uniform(-1, 1, size=(4000, 3))])
    inside = detail.support_mask(points)
    assert inside.sum() > 3000
    _, grad_d = detail.evaluate(points, gradient=True)
    grad_f = points / np.linalg.norm(points, axis=1, keepdims=True)
    assert np.linalg.norm(grad_f + grad_d, axis=1).max() <= adaptive.lipschitz_bound
    balls, radii = points[inside][:80], rng.uniform(0.0, 0.05, size=80)
    bounds = detail.gradient_bound(balls, radii)
    for centre, radius, bound in zip(balls, radii, bounds):
        gradients = detail.evaluate(ball_samples(centre, radius, 400, rng), gradient=True)[1]
        assert np.linalg.norm(gradients, axis=1).max() <= bound + 1e-9
    # no sign change of F inside any ball the engine certifies zero-free
    bundle = make_sphere_bundle(tmp_path / "spiked", centers=centers, weights=weights, levels=levels)
    with ThreadPoolExecutor(1) as pool:
        model = SdfModel(bundle, pool)
        x = np.concatenate([centers[rng.integers(len(centers), size=150)] + rng.normal(scale=0.05, size=(150, 3)),
                            rng.uniform(-1, 1, size=(150, 3))])
        value = oracle_field(x, centers, weights, levels=levels)
        radius = model.zero_free_radius(x, np.abs(value))
    assert (radius > 0).mean() > 0.9
    for point, v, r in zip(x, value, radius):
        samples = ball_samples(point, r, 300, rng)
        assert (np.sign(oracle_field(samples, centers, weights, levels=levels)) == np.sign(v)).all()


SHORT_SPIKE_LENGTH = 0.15  # beyond the finest support's reach, under half the long spike's length


def _two_spiked_sphere() -> NormalisedMesh:
    """The spiked sphere with a second, shorter spike at the opposite pole (-z)."""
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=SPHERE_RADIUS)
    vertices = sphere.vertices.copy()
    cosine = np.clip(vertices[:, 2] / SPHERE_RADIUS, -1.0, 1.0)
    lift = (SPIKE_LENGTH * np.clip(1.0 - np.arccos(cosine) / SPIKE_HALF_ANGLE, 0.0, None) ** 1.5
            + SHORT_SPIKE_LENGTH * np.clip(1.0 - np.arccos(-cosine) / SPIKE_HALF_ANGLE, 0.0, None) ** 1.5)
    vertices *= ((SPHERE_RADIUS + lift) / SPHERE_RADIUS)[:, None]
    return NormalisedMesh(vertices=vertices, faces=np.asarray(sphere.faces), center=np.zeros(3), scale=1.0,
                          source={"file_name": "two-spikes.obj", "faces": len(sphere.faces)})


@pytest.fixture(scope="module")
def two_spike_fits(network_field):
    mesh = _two_spiked_sphere()
    ladder = fit_detail_field(mesh, network_field, CONFIG.replace(coarse_level_ratio=2.0),
                              np.random.default_rng(0), Reporter())
    at_once = fit_detail_field(mesh, network_field, CONFIG.replace(coarse_level_ratio=0.0),
                               np.random.default_rng(0), Reporter())
    surface = sample_surface(mesh.trimesh, 40_000, np.random.default_rng(4))
    return ladder, at_once, surface, surface[_on_spike(-surface)], surface[_on_spike(surface)]


def test_a_level_ladder_gives_the_short_spike_a_support_of_its_own(two_spike_fits, network_field):
    ladder, at_once, surface, short_spike, long_spike = two_spike_fits

    def nearest(level, points):
        return np.linalg.norm(level.centers[:, None] - points[None, ::7], axis=2).min(axis=1)

    # all at once, the long spike's support covers the short spike too
    assert nearest(at_once.coarse_levels[0], short_spike).min() < 0.02
    # as a ladder, the widest level stays at the long spike; a level of at most half its radius serves the short one
    widest = ladder.coarse_levels[0]
    assert widest.sigma == pytest.approx(at_once.coarse_levels[0].sigma)
    assert widest.record["served_centers"] < widest.record["far_centers"]
    assert nearest(widest, short_spike).min() > widest.sigma
    serving_short = [level for level in ladder.coarse_levels if nearest(level, short_spike).min() < 0.02]
    assert serving_short and all(level.sigma <= 0.5 * widest.sigma for level in serving_short)
    assert serving_short[0].sigma >= CONFIG.support_scale * SHORT_SPIKE_LENGTH * 0.9
    # the wide support no longer spreads over the sphere around the short spike: fewer centres in reach of a
    # surface point on average (59.8 -> 46.6 when written), both spikes restored, the finest support unchanged
    assert ladder.detail().neighbour_count(surface).mean() < 0.9 * at_once.detail().neighbour_count(surface).mean()
    for fit in (ladder, at_once):
        for spike, length in ((short_spike, SHORT_SPIKE_LENGTH), (long_spike, SPIKE_LENGTH)):
            points = spike.astype(np.float32)
            error = np.abs(network_field.values(points) + fit.detail().evaluate(points))
            assert error.mean() < 0.01 * length
    assert ladder.sigma == pytest.approx(at_once.sigma)
    assert ladder.fine_distances.max() * CONFIG.support_scale <= ladder.sigma * 1.0001
