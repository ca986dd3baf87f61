"""Slope anchors: off-surface pairs pinned to the exact signed distance where F is flat across the surface.

The oracle is a sphere of radius 0.5 under a deliberately flat network, f = SLOPE (|x| - 0.5): its zero set is
the sphere, so the detail field alone has nothing to correct, and |grad F| = SLOPE on the surface, a field whose
|F| is small while its distance estimate |F| / |grad F| is not.
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from lipsdf.service.core.fit_config import preset
from lipsdf.service.core.mesh_input import NormalisedMesh
from lipsdf.worker.fit import SLOPE_MIN_CLEARANCE, Reporter, _slope_round, fit_detail_field
from lipsdf.worker.sampling import sample_surface

RADIUS = 0.5
SLOPE = 0.3
CONFIG = preset("fast").replace(centers=3000, refine_rounds=0, zero_set_rounds=0, coarse_levels=0,
                                quality_samples=2000, preview=False, threads=1)


def _flat_field(slope: float):
    def field(points):
        points = np.asarray(points, dtype=np.float64)
        norm = np.maximum(np.linalg.norm(points, axis=1), 1e-12)
        return slope * (norm - RADIUS), slope * points / norm[:, None]

    field.values = lambda points: field(points)[0]
    return field


def _mesh(shape: trimesh.Trimesh) -> NormalisedMesh:
    return NormalisedMesh(vertices=np.asarray(shape.vertices), faces=np.asarray(shape.faces), center=np.zeros(3),
                          scale=1.0, source={"file_name": "shape.obj", "faces": len(shape.faces)})


@pytest.fixture(scope="module")
def sphere():
    return _mesh(trimesh.creation.icosphere(subdivisions=5, radius=RADIUS))


def _surface_centers(mesh: NormalisedMesh, count: int = 2000) -> np.ndarray:
    return sample_surface(mesh.trimesh, count, np.random.default_rng(1))


def test_pairs_straddle_a_flat_surface_at_the_exact_signed_distance(sphere):
    centers = _surface_centers(sphere)
    offset = 0.02
    added, rhs, targets, record = _slope_round(sphere, _flat_field(SLOPE), centers, np.zeros(len(centers)), 0.1,
                                               "wendland-c2", CONFIG.replace(slope_anchors=0.7), None, 0.01, 200,
                                               offset, np.random.default_rng(2))
    assert record["flat_share"] == 1.0 and 0 < len(added) <= 400 and len(added) % 2 == 0
    half = len(added) // 2
    radii = np.linalg.norm(added, axis=1)
    # outer anchors first, then their mirror images, each pinned to the mesh's signed distance (negative inside)
    np.testing.assert_allclose(radii[:half], RADIUS + offset, atol=2e-3)
    np.testing.assert_allclose(radii[half:], RADIUS - offset, atol=2e-3)
    np.testing.assert_allclose(targets[:half], offset, atol=2e-3)
    np.testing.assert_allclose(targets[half:], -offset, atol=2e-3)
    np.testing.assert_allclose(rhs, SLOPE * (radii - RADIUS) - targets, atol=1e-9)
    # no two outer anchors closer than the separation
    gaps = np.linalg.norm(added[:half, None] - added[None, :half], axis=2) + np.eye(half)
    assert gaps.min() >= 0.01


def test_a_steep_field_gets_no_anchors(sphere):
    centers = _surface_centers(sphere)
    added, _, _, record = _slope_round(sphere, _flat_field(1.0), centers, np.zeros(len(centers)), 0.1,
                                       "wendland-c2", CONFIG.replace(slope_anchors=0.7), None, 0.01, 200, 0.02,
                                       np.random.default_rng(2))
    assert record["flat_share"] == 0.0 and len(added) == 0 and "not flat anywhere" in record["skipped"]


def test_no_pair_is_placed_across_a_thin_part():
    """A slab thinner than the pair: every inner anchor would cross it or sit by its other face."""
    thickness, offset = 0.02, 0.02
    slab = _mesh(trimesh.creation.box(extents=(0.8, 0.8, thickness)))

    def flat(points):
        points = np.asarray(points, dtype=np.float64)
        gradient = np.zeros_like(points)
        gradient[:, 2] = SLOPE * np.sign(points[:, 2])
        return SLOPE * (np.abs(points[:, 2]) - thickness / 2), gradient

    flat.values = lambda points: flat(points)[0]
    centers = _surface_centers(slab)
    added, _, _, record = _slope_round(slab, flat, centers, np.zeros(len(centers)), 0.1, "wendland-c2",
                                       CONFIG.replace(slope_anchors=0.7), None, 0.005, 500, offset,
                                       np.random.default_rng(3))
    assert thickness / 2 < SLOPE_MIN_CLEARANCE * offset  # the slab's half-thickness is below the clearance
    assert record["flat_share"] > 0.9 and record["clear_pairs"] == 0 and len(added) == 0


def test_the_fit_lifts_the_slope_of_a_flat_field_and_keeps_the_surface(sphere, monkeypatch):
    monkeypatch.setattr("lipsdf.worker.fit.SLOPE_MAX_SHARE", 0.5)  # pairs over the whole flat sphere
    field = _flat_field(SLOPE)
    plain = fit_detail_field(sphere, field, CONFIG, np.random.default_rng(0), Reporter())
    anchored = fit_detail_field(sphere, field, CONFIG.replace(slope_anchors=0.7), np.random.default_rng(0),
                                Reporter())
    assert plain.slope_anchors is None
    added = anchored.slope_anchors["added"][0]
    assert added["centers"] > 0 and anchored.slope_anchors["below_gradient"] == 0.7
    points = sample_surface(sphere.trimesh, 4000, np.random.default_rng(5))

    def slope_and_error(fit):
        values, gradients = fit.detail().evaluate(points.astype(np.float32), gradient=True)
        gradients = gradients + field(points)[1]
        return np.linalg.norm(gradients, axis=1), np.abs(values + field.values(points))

    plain_slope, plain_error = slope_and_error(plain)
    anchored_slope, anchored_error = slope_and_error(anchored)
    assert np.median(plain_slope) < 0.35  # the detail field leaves the network's flat slope alone
    assert np.median(anchored_slope) > 0.8  # the anchors make F climb at the distance's rate
    # the surface is still F's zero set: the distance to it that F implies, |F| / |grad F|, stays far below the
    # centre spacing (about 0.03), though above the plain field's (whose zero set is exactly the sphere's)
    assert (anchored_error / anchored_slope).mean() < 1e-4 and plain_error.mean() < 2e-5


def test_the_option_reaches_the_config_from_the_cli_and_a_job():
    from lipsdf.service.core.fit_config import config_from_options
    from lipsdf.worker.fit_cli import build_parser, config_from_args

    args = build_parser().parse_args(["mesh.obj", "--out", "x", "--slope-anchors", "0.7"])
    assert config_from_args(args).slope_anchors == 0.7
    assert config_from_options({"slope_anchors": 0.5}).slope_anchors == 0.5
    assert config_from_options({"preset": "default"}).slope_anchors == 0.7
    assert config_from_options({"preset": "fast"}).slope_anchors == 0.0
    for bad in (-0.1, 1.5, True, "much"):
        with pytest.raises(ValueError, match="slope_anchors"):
            config_from_options({"slope_anchors": bad})
