"""Contact witnesses: points of negative F that settle collision flags without evaluating F."""

from __future__ import annotations

import dataclasses
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from lipsdf.service.api.app import engine_config
from lipsdf.service.config import Settings
from lipsdf.service.core.engine import EngineConfig, SdfModel
from lipsdf.service.core.zero_set_cover import ROUNDING
from tests.service_fixtures import SPHERE_RADIUS, bumpy_detail, make_sphere_bundle, oracle_field

CENTER = np.array([0.3, -0.2, 1.0])
SCALE = 2.0


@pytest.fixture(scope="module")
def executor():
    with ThreadPoolExecutor(2) as pool:
        yield pool


@pytest.fixture(scope="module")
def bumpy(tmp_path_factory):
    centers, weights, sigma = bumpy_detail()
    bundle = make_sphere_bundle(tmp_path_factory.mktemp("witnesses") / "bumpy", center=CENTER, scale=SCALE,
                                centers=centers, weights=weights, sigma=sigma)
    return bundle, centers, weights, sigma


@pytest.fixture(scope="module")
def models(bumpy, executor):
    """(model with witnesses, the same without them), both warm."""
    config = EngineConfig(chunk_points=256, sphere_chunk_points=512)
    with_witnesses = SdfModel(bumpy[0], executor, config)
    without = SdfModel(bumpy[0], executor, dataclasses.replace(config, contact_witnesses=False))
    with_witnesses.warm(timeout=None)
    without.warm(timeout=None)
    return with_witnesses, without


def near_surface_spheres(count: int, seed: int) -> np.ndarray:
    """World spheres: centres within 0.06 of the (bumpy) sphere, radii 0.005-0.1 (normalised)."""
    rng = np.random.default_rng(seed)
    directions = rng.normal(size=(count, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    x = directions * (SPHERE_RADIUS + rng.uniform(-0.06, 0.06, size=(count, 1)))
    return np.column_stack([CENTER + SCALE * x, SCALE * rng.uniform(0.005, 0.1, size=count)])


def test_every_witness_is_a_point_of_negative_f_by_the_oracle(models, bumpy):
    _, centers, weights, sigma = bumpy
    witnesses = models[0].contact_witnesses()
    points = witnesses.points
    assert len(points) > 100
    exact = oracle_field(points, centers, weights, sigma=sigma)
    assert exact.max() < -ROUNDING


def test_collision_answers_as_without_witnesses_from_fewer_evaluations(models, monkeypatch):
    with_witnesses, without = models
    rng = np.random.default_rng(3)
    spheres = np.vstack([near_surface_spheres(6000, seed=4),
                         np.column_stack([CENTER + SCALE * rng.uniform(-0.8, 0.8, size=(2000, 3)),
                                          SCALE * rng.uniform(0.005, 0.1, size=2000)])])
    evaluated = {}
    for name, model in (("with", with_witnesses), ("without", without)):
        parts = model._field_parts
        counted = []
        monkeypatch.setattr(model, "_field_parts", lambda x, parts=parts, counted=counted: (counted.append(len(x)),
                                                                                            parts(x))[1])
        evaluated[name] = (model.collision(spheres), sum(counted))
    (flags, margin), rows = evaluated["with"]
    (reference_flags, reference_margin), reference_rows = evaluated["without"]
    np.testing.assert_array_equal(flags, reference_flags)
    np.testing.assert_array_equal(margin, reference_margin)
    assert (~flags).sum() > 3000
    # most spheres that reach into the model hold their leaf's witness, so they cost no evaluation of F
    assert rows < 0.5 * reference_rows
    # and clearance, which evaluates every centre, flags the same spheres
    np.testing.assert_array_equal(with_witnesses.clearance(spheres)[1], flags)


def test_a_sphere_holding_a_witness_is_not_free(models, bumpy):
    model = models[0]
    witnesses = model.contact_witnesses()
    points = witnesses.points[:200]
    # spheres just holding each witness on their surface: closed spheres, so not free
    rng = np.random.default_rng(5)
    offsets = rng.normal(size=points.shape)
    offsets *= 0.02 / np.linalg.norm(offsets, axis=1, keepdims=True)
    spheres = np.column_stack([CENTER + SCALE * (points + offsets), np.full(len(points), SCALE * 0.02)])
    flags, margin = model.collision(spheres)
    assert not flags.any() and not margin.any()


def test_collision_answers_the_same_before_the_witnesses_are_built_and_when_their_build_fails(
        bumpy, executor, models, monkeypatch):
    def broken(self):
        raise RuntimeError("no memory left")

    monkeypatch.setattr(SdfModel, "_build_witnesses", broken)
    model = SdfModel(bumpy[0], executor, EngineConfig(chunk_points=256, sphere_chunk_points=512))
    spheres = near_surface_spheres(2000, seed=6)
    before = model.collision(spheres)
    model.warm(timeout=None)
    state = model.certificates()["contact_witnesses"]
    assert state["state"] == "failed" and "no memory left" in state["error"]
    reference = models[1].collision(spheres)
    for a, b in zip(model.collision(spheres), reference):
        np.testing.assert_array_equal(a, b)
    # before the cover is built, nothing is certified free by it: the flags are sound, never freer
    assert not (before[0] & ~reference[0]).any()


def test_witnesses_report_their_size_and_follow_the_settings(models, bumpy, executor):
    state = models[0].certificates()["contact_witnesses"]
    assert state["state"] == "ready"
    assert 0 < state["witnesses"] <= state["lattice_points"] and state["leaves_with_witness"] > 0
    assert state["bytes"] == 12 * models[0].zero_set_cover().nodes
    assert models[1].certificates()["contact_witnesses"] == {"state": "disabled"}
    no_cover = SdfModel(bumpy[0], executor, EngineConfig(zero_set_cover=False))
    assert no_cover.certificates()["contact_witnesses"] == {"state": "disabled"}
    assert no_cover.contact_witnesses() is None
    assert engine_config(Settings(contact_witnesses=False)).contact_witnesses is False
    assert engine_config(Settings(sphere_chunk_points=99)).sphere_chunk_points == 99
