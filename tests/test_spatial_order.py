"""Rows run in Morton order of their positions: a permutation along the Z-curve that changes no answer."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from lipsdf.service.core import engine as engine_module
from lipsdf.service.core.spatial_order import MORTON_BITS, morton_order
from tests.service_fixtures import bumpy_model

CENTER = np.array([1.0, -2.0, 0.5])
SCALE = 2.0


def morton_code_by_bits(index: np.ndarray) -> int:
    """The Z-curve code of one integer cell, bit by bit (the definition, not the code's magic numbers)."""
    code = 0
    for bit in range(MORTON_BITS):
        for axis in range(3):
            code |= ((int(index[axis]) >> bit) & 1) << (3 * bit + axis)
    return code


def test_morton_order_is_a_permutation_along_the_z_curve():
    rng = np.random.default_rng(0)
    positions = rng.normal(size=(3000, 3)) * [1.0, 5.0, 0.2] + 7.0
    order = morton_order(positions)
    assert np.array_equal(np.sort(order), np.arange(len(positions)))
    lo = positions.min(axis=0)
    cells = (1 << MORTON_BITS) - 1
    index = np.clip((positions - lo) * (cells / (positions.max(axis=0) - lo).max()), 0, cells).astype(np.int64)
    codes = np.array([morton_code_by_bits(row) for row in index[order]])
    assert (np.diff(codes) >= 0).all()
    # neighbours along the order are near in space: far nearer than random pairs
    steps = np.linalg.norm(np.diff(positions[order], axis=0), axis=1)
    assert np.median(steps) < 0.1 * np.median(np.linalg.norm(positions[1:] - positions[:-1], axis=1))
    assert morton_order(np.zeros((0, 3))).shape == (0,)
    assert np.array_equal(morton_order(np.ones((5, 3))), np.arange(5))  # ties keep the input order
    # ...also among many codes, low and high halves of the code both in play (the sort runs in two passes)
    grid_points = rng.integers(0, 1024, size=(20000, 3)).astype(np.float64)
    grid_points[::3] = grid_points[0]
    tied = morton_order(grid_points)
    tied_codes = np.array([morton_code_by_bits(row) for row in grid_points.astype(np.int64)[tied]])
    assert (np.diff(tied_codes) >= 0).all()
    same = np.diff(tied_codes) == 0
    assert same.sum() > 6000 and (np.diff(tied)[same] > 0).all()
    with pytest.raises(ValueError):
        morton_order(np.zeros((4, 2)))


@pytest.mark.parametrize("kind", ["quadratic", "two levels"])
def test_ordered_rows_give_the_callers_answers_in_the_callers_order(tmp_path, kind, monkeypatch):
    rng = np.random.default_rng(1)
    points = CENTER + SCALE * rng.uniform(-1.2, 1.2, size=(3000, 3))
    spheres = np.column_stack([points, rng.uniform(0.01, 0.2, size=len(points))])
    segments = np.column_stack([points[:600], points[:600] + rng.normal(scale=0.2, size=(600, 3)),
                                np.full(600, 0.05)])
    with ThreadPoolExecutor(2) as executor:
        # F itself, to check the values against the oracle; the far field's own rows go through the same chunks
        model, oracle = bumpy_model(kind, tmp_path, executor, CENTER, SCALE, far_field="network")
        model.warm(timeout=None)
        calls = {"value": lambda: model.value(points), "gradient": lambda: model.gradient(points),
                 "closest": lambda: model.closest_point(points[:800]), "clearance": lambda: model.clearance(spheres),
                 "collision": lambda: model.collision(spheres), "sweep": lambda: model.sweep(segments)}
        ordered = {name: call() for name, call in calls.items()}
        monkeypatch.setattr(engine_module, "MIN_ORDERED_ROWS", 10 ** 12)
        plain = {name: call() for name, call in calls.items()}
    np.testing.assert_allclose(ordered["value"], oracle(points), atol=1e-5)  # float32 network; a wrong permutation is O(1) off
    for name in calls:
        left = ordered[name] if isinstance(ordered[name], tuple) else (ordered[name],)
        right = plain[name] if isinstance(plain[name], tuple) else (plain[name],)
        for a, b in zip(left, right):
            np.testing.assert_array_equal(a, b, err_msg=name)
