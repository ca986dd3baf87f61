"""The raycast's march steps as compiled loops: the same certified sphere tracing, a few calls a step.

:meth:`SdfModel._raycast_normalised` (the reference) runs each step as numpy calls on the rays still
marching: about 150 calls whatever their number, so a request of a few rays paid for the calls, not the
arithmetic (100 rays: 116 steps; bench/results/load.md, session 15), and held the interpreter lock while
doing so. Here a step is one compiled pass that picks the candidates, one network evaluation, the detail
field's compiled loops per lookup (value, nearest-centre lower bound, the step's bound terms) and compiled
passes that turn them into zero-free radii (bound again on the ball of |F| where the step's smaller ball,
``RAY_BALL_GROWTH`` x the last radius, capped the proof) and accept or reject each candidate. The arithmetic
is the reference's, operation for operation (NaN and division by zero as numpy has them), so the hits are
the reference's bit for bit (tests/test_ray_march.py); only grid-indexed fields have the loops, others
take the reference.

Everything is normalised; F is negative inside.
"""

from __future__ import annotations

from collections.abc import Callable

import numba
import numpy as np

from .detail import GridLookup
from .spatial_order import morton_order

NUMPY_FLOATS = {"error_model": "numpy"}  # x / 0 gives inf or NaN as in numpy, not an exception


@numba.njit(cache=True, nogil=True, **NUMPY_FLOATS)
def _nan_max(a, b):
    """``np.maximum`` of two floats (NaN wins)."""
    if a != a or b != b:
        return np.nan
    return a if a >= b else b


@numba.njit(cache=True, nogil=True, **NUMPY_FLOATS)
def _nan_min(a, b):
    """``np.minimum`` of two floats (NaN wins)."""
    if a != a or b != b:
        return np.nan
    return a if a <= b else b


@numba.njit(cache=True, nogil=True, **NUMPY_FLOATS)
def _sign(a):
    """``np.sign``."""
    if a > 0.0:
        return 1.0
    if a < 0.0:
        return -1.0
    return a  # 0.0, -0.0 or NaN, as numpy gives them


@numba.njit(cache=True, nogil=True, **NUMPY_FLOATS)
def _candidates(active, t, t_exit, radius, relax, o, u):
    """Rays still marching: drop those whose certified ball reaches past the exit, step the rest.

    Returns (rows, length, candidate, points) of the rays that step.
    """
    count = 0
    for i in range(active.shape[0]):
        if active[i]:
            if radius[i] > t_exit[i] - t[i]:
                active[i] = False  # nothing before the exit
            else:
                count += 1
    rows = np.empty(count, dtype=np.int64)
    length = np.empty(count)
    candidate = np.empty(count)
    points = np.empty((count, 3))
    k = 0
    for i in range(active.shape[0]):
        if active[i]:
            step = _nan_min(relax[i] * radius[i], t_exit[i] - t[i])
            rows[k] = i
            length[k] = step
            candidate[k] = t[i] + step
            for axis in range(3):
                points[k, axis] = o[i, axis] + candidate[k] * u[i, axis]
            k += 1
    return rows, length, candidate, points


@numba.njit(cache=True, nogil=True, **NUMPY_FLOATS)
def _near_rows(network, detail_values, nearest_lower, sigmas, reach, rows, radius, ball_growth):
    """F at the candidates and the rows whose zero-free radius needs the step terms.

    ``nearest_lower`` (lookups, m): each lookup's lower bound on the nearest centre; a row needs the
    terms where ``|F|`` exceeds the support's lower bound (``SdfModel.zero_free_radius``), on a ball of at
    most ``ball_growth`` x the ray's last radius. Returns (F, free_lower, near rows, their ball radii).
    """
    m = network.shape[0]
    value = np.empty(m)
    free_lower = np.empty(m)
    count = 0
    for q in range(m):
        d = detail_values[0, q]
        for level in range(1, detail_values.shape[0]):
            d += detail_values[level, q]
        value[q] = network[q] + d
        lower = np.inf
        for level in range(nearest_lower.shape[0]):
            lower = _nan_min(lower, nearest_lower[level, q] - sigmas[level])
        free_lower[q] = _nan_max(lower, 0.0)
        if abs(value[q]) > free_lower[q]:
            count += 1
    near = np.empty(count, dtype=np.int64)
    rho = np.empty(count)
    k = 0
    for q in range(m):
        if abs(value[q]) > free_lower[q]:
            near[k] = q
            rho[k] = _nan_min(_nan_min(abs(value[q]), free_lower[q] + reach), ball_growth * radius[rows[q]])
            k += 1
    return value, free_lower, near, rho


@numba.njit(cache=True, nogil=True, **NUMPY_FLOATS)
def _taylor_radius(free, excess, gradient_norm, hessian):
    """``engine._taylor_radius`` for one ball."""
    a = 1.0 + gradient_norm
    r = free + 2.0 * excess / (a + np.sqrt(a * a + 2.0 * hessian * excess))
    if np.isfinite(hessian) and np.isfinite(r):
        return r
    return 0.0


@numba.njit(cache=True, nogil=True, **NUMPY_FLOATS)
def _radii(abs_value, rho, nearest, terms, sigmas, lipschitz_bound):
    """``SdfModel.zero_free_radius`` of the near rows from their step terms on the balls ``B(x, rho)``.

    ``nearest`` (lookups, k) and ``terms`` (lookups, k, 3) are the rows' step terms per lookup.
    """
    radius = np.empty(abs_value.shape[0])
    for k in range(abs_value.shape[0]):
        support_free = np.inf
        slope = 0.0
        gradient_norm = 0.0
        hessian = 0.0
        for level in range(nearest.shape[0]):
            if np.isfinite(nearest[level, k]):
                support_free = _nan_min(support_free, _nan_max(nearest[level, k] - sigmas[level], 0.0))
            slope += terms[level, k, 0]
            gradient_norm += terms[level, k, 1]
            hessian += terms[level, k, 2]
        free = support_free if np.isfinite(support_free) else rho[k]
        excess = _nan_max(abs_value[k] - free, 0.0)
        by_slope = _nan_min(free + excess / _nan_min(1.0 + slope, lipschitz_bound), rho[k])
        radius[k] = _nan_max(by_slope, _nan_min(_taylor_radius(free, excess, gradient_norm, hessian), rho[k]))
    return radius


@numba.njit(cache=True, nogil=True, **NUMPY_FLOATS)
def _capped(near, new_radius, value_new, free_lower, reach, rows, radius, ball_growth):
    """Near rows whose radius reached the cap of their ball (``ball_growth`` x the last radius, below |F|), and
    the ball the reference bounds there instead: ``min(|F|, free_lower + reach)``."""
    count = 0
    for k in range(near.shape[0]):
        q = near[k]
        ball = ball_growth * radius[rows[q]]
        if new_radius[q] >= ball and ball < abs(value_new[q]):
            count += 1
    capped = np.empty(count, dtype=np.int64)
    rho = np.empty(count)
    j = 0
    for k in range(near.shape[0]):
        q = near[k]
        ball = ball_growth * radius[rows[q]]
        if new_radius[q] >= ball and ball < abs(value_new[q]):
            capped[j] = q
            rho[j] = _nan_min(abs(value_new[q]), free_lower[q] + reach)
            j += 1
    return capped, rho


@numba.njit(cache=True, nogil=True, **NUMPY_FLOATS)
def _accept(rows, length, candidate, value_new, new_radius, tol, relax_max, relax_margin, t, value, radius, relax,
            start_sign, hit, active):
    """Each step kept, refused or bracketed, from the zero-free radii at the candidates; state updated in place.

    Returns (rays, far ends) of the steps whose certified stretch rounding carried across a sign change,
    for bisection.
    """
    m = rows.shape[0]
    crossed_count = 0
    crossed_rows = np.empty(m, dtype=np.int64)
    crossed_far = np.empty(m)
    for q in range(m):
        i = rows[q]
        same = _sign(value_new[q]) == start_sign[i]
        within = length[q] <= radius[i]
        certified = within or (radius[i] + new_radius[q] >= length[q])
        accept = certified and same
        crossed = within and not same
        # the next factor from the observed rate at which |F| falls along the ray (SdfModel._raycast_normalised)
        rate = (abs(value[i]) - abs(value_new[q])) / length[q]
        fitted = relax_margin * 2.0 / (1.0 + _nan_max(rate, 0.0) * new_radius[q] / abs(value_new[q]))
        if not np.isfinite(fitted):
            fitted = 1.0
        fitted = min(max(fitted, 1.0), relax_max)
        relax[i] = fitted if (accept or crossed) else 1.0
        if crossed:
            crossed_rows[crossed_count] = i
            crossed_far[crossed_count] = candidate[q]
            crossed_count += 1
        if accept:
            t[i] = candidate[q]
            value[i] = value_new[q]
            radius[i] = new_radius[q]
            if abs(value_new[q]) <= tol:
                hit[i] = True
                active[i] = False
    return crossed_rows[:crossed_count], crossed_far[:crossed_count]


def march(o: np.ndarray, u: np.ndarray, t: np.ndarray, t_exit: np.ndarray, state: dict, *,
          network: Callable[[np.ndarray], np.ndarray], lookups: list[GridLookup], lipschitz_bound: float,
          reach: float, tol: float, max_steps: int, relax_max: float, relax_margin: float, ball_growth: float,
          ordered_rows: int, bisect: Callable) -> None:
    """Run the march steps of :meth:`SdfModel._raycast_normalised` from its state, in place.

    Parameters
    ----------
    o, u : (n, 3) float64
      Origins and unit directions, normalised, C-contiguous.
    t, t_exit : (n,) float64
      Each ray's parameter (updated) and where it leaves the domain.
    state : dict
      ``value, radius, relax, start_sign`` (n,) float64 and ``hit, active`` (n,) bool, as the reference
      leaves them after the first evaluation; updated.
    network : callable
      f at (m, 3) points, (m,) float64.
    lookups : list of GridLookup
      The detail field's lookups, in :class:`MultilevelDetail` order.
    lipschitz_bound, reach, tol : float
      K, the bound's reach beyond the support (BOUND_REACH_SIGMAS x the finest sigma), the hit tolerance.
    ball_growth : float
      A step's bound is taken on a ball of at most this times the ray's last radius (RAY_BALL_GROWTH).
    bisect : callable
      ``bisect(o, u, t_near, t_far, start_sign)`` -> near ends, for steps that rounding carried across.
    """
    value, radius, relax, start_sign = state["value"], state["radius"], state["relax"], state["start_sign"]
    hit, active = state["hit"], state["active"]
    sigmas = np.array([lookup.sigma for lookup in lookups])
    levels = len(lookups)

    def radii(points, abs_value, rho):
        points = np.ascontiguousarray(points)
        nearest = np.empty((levels, points.shape[0]))
        terms = np.empty((levels, points.shape[0], 3))
        for level, lookup in enumerate(lookups):
            lookup.step_terms_into(points, rho, nearest[level], terms[level])
        return _radii(abs_value, rho, nearest, terms, sigmas, lipschitz_bound)
    for _ in range(max_steps):
        rows, length, candidate, points = _candidates(active, t, t_exit, radius, relax, o, u)
        m = rows.shape[0]
        if m == 0:
            break
        if m >= ordered_rows:
            order = morton_order(points)
            rows, length, candidate, points = rows[order], length[order], candidate[order], points[order]
        f = network(points)
        detail_values = np.empty((levels, m))
        nearest_lower = np.empty((levels, m))
        for level, lookup in enumerate(lookups):
            lookup.value_into(points, detail_values[level])
            lookup.nearest_lower_bound_into(points, nearest_lower[level])
        value_new, free_lower, near, rho = _near_rows(f, detail_values, nearest_lower, sigmas, reach, rows, radius,
                                             ball_growth)
        new_radius = np.abs(value_new)
        new_radius[near] = radii(points[near], new_radius[near], rho)
        # where the small ball capped the proof, the reference's ball of |F| may prove more
        capped, full_rho = _capped(near, new_radius, value_new, free_lower, reach, rows, radius, ball_growth)
        if capped.size:
            new_radius[capped] = np.maximum(new_radius[capped], radii(points[capped], np.abs(value_new[capped]), full_rho))
        crossed, far = _accept(rows, length, candidate, value_new, new_radius, tol, relax_max, relax_margin, t,
                               value, radius, relax, start_sign, hit, active)
        if crossed.size:
            t[crossed] = bisect(o[crossed], u[crossed], t[crossed], far, start_sign[crossed])
            hit[crossed] = True
            active[crossed] = False
