"""The closest point's steps (service/core/projection.py) on analytic fields, where the answer is known."""

from __future__ import annotations

import numpy as np
import pytest

from lipsdf.service.core.projection import PROJECTION_STEPS, STALL_WINDOW, project_to_zero_set

RADIUS = 0.5


class CountedSphere:
    """F = slope (|x| - RADIUS): a sphere's distance scaled by ``slope``; counts its evaluations."""

    def __init__(self, slope: float):
        self.slope = slope
        self.values = self.gradients = self.radii = 0

    def field(self, x, gradient=False):
        norm = np.linalg.norm(x, axis=1)
        value = self.slope * (norm - RADIUS)
        if not gradient:
            self.values += len(x)
            return value
        self.gradients += len(x)
        return value, self.slope * x / norm[:, None]

    def zero_free_radius(self, x, abs_value):
        self.radii += len(x)
        return abs_value / self.slope  # exact for a scaled distance (Lipschitz constant = slope)


def start_points(count: int, seed: int = 3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    directions = rng.normal(size=(count, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    return directions * rng.uniform(RADIUS - 0.2, RADIUS + 0.3, size=(count, 1))


@pytest.mark.parametrize("slope", [1.0, 0.3])
@pytest.mark.parametrize("steps", PROJECTION_STEPS)
def test_every_kind_of_step_lands_on_the_nearest_point_of_a_sphere(steps, slope):
    sphere = CountedSphere(slope)
    x0 = start_points(500)
    closest, start_value, converged, normal = project_to_zero_set(sphere.field, sphere.zero_free_radius, 1.0, x0, 64,
                                                                  1e-9, steps=steps)
    assert converged.all()
    np.testing.assert_allclose(start_value, slope * (np.linalg.norm(x0, axis=1) - RADIUS), rtol=1e-12)
    nearest = RADIUS * x0 / np.linalg.norm(x0, axis=1, keepdims=True)
    np.testing.assert_allclose(closest, nearest, atol=1e-8 / slope)
    np.testing.assert_allclose(normal, nearest / RADIUS, atol=1e-8)  # the outward unit normal there


@pytest.mark.parametrize("slope", [1.0, 0.3])
def test_secant_steps_need_one_gradient_where_the_field_is_a_scaled_distance(slope):
    """Gradient lines of a (scaled) distance are straight: the line search finishes with values alone."""
    sphere = CountedSphere(slope)
    x0 = start_points(500)
    project_to_zero_set(sphere.field, sphere.zero_free_radius, 1.0, x0, 64, 1e-9, steps="secant")
    assert sphere.gradients == len(x0)  # the start only
    assert sphere.radii == 0
    assert sphere.values <= 4 * len(x0)
    newton = CountedSphere(slope)
    project_to_zero_set(newton.field, newton.zero_free_radius, 1.0, x0, 64, 1e-9, steps="newton")
    assert newton.values == 0 and newton.gradients >= 2 * len(x0)  # the start and every step


def test_outside_the_newton_zone_steps_are_certified_and_never_cross():
    """Starts beyond the zone take certified steps (which stop short of the zero) before any Newton step."""
    sphere = CountedSphere(1.0)
    x0 = start_points(200) * 3.0  # |F| 0.5-1.9, zone 0.05
    for steps in PROJECTION_STEPS:
        closest, _, converged, _ = project_to_zero_set(sphere.field, sphere.zero_free_radius, 0.05, x0, 64, 1e-9,
                                                       steps=steps)
        assert converged.all()
        np.testing.assert_allclose(np.linalg.norm(closest, axis=1), RADIUS, atol=1e-8)
    assert sphere.radii >= len(x0)


@pytest.mark.parametrize("steps", PROJECTION_STEPS)
def test_a_field_without_a_zero_is_reported_unconverged(steps):
    """F = |x|^2 + 0.1 has no zero: every point stops unconverged, where |F| is no larger than at its start;
    with secant steps a point stops once |F| no longer halves, long before the cap."""
    evaluations = []

    def field(x, gradient=False):
        evaluations.append(len(x))
        value = np.sum(x * x, axis=1) + 0.1
        return (value, 2.0 * x) if gradient else value

    x0 = start_points(100)
    closest, start_value, converged, _ = project_to_zero_set(field, lambda x, v: v / 10.0, 1.0, x0, 200, 1e-6,
                                                             steps=steps)
    assert not converged.any()
    assert np.all(field(closest) <= start_value + 1e-12)
    assert np.all(np.isfinite(closest))
    per_point = (sum(evaluations) - 2 * len(x0)) / len(x0)  # less the start and the check above
    if steps == "secant":
        # |F| falls to its floor of 0.1 within the first window (a quarter of the cap, 50) and stalls by the
        # second: about an evaluation a point a round, for 100 rounds
        assert per_point < 0.6 * 200
    else:
        assert per_point >= 200


def test_unknown_steps_are_refused():
    sphere = CountedSphere(1.0)
    with pytest.raises(ValueError, match="steps must be one of"):
        project_to_zero_set(sphere.field, sphere.zero_free_radius, 1.0, start_points(3), 8, 1e-6, steps="halley")
