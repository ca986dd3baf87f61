"""Projection onto F's zero set: the steps of the closest-point query.

Far from the surface every step is a certified one (the radius of a ball
proved free of zeros, so a step cannot jump over the surface); near it
(``|F|`` within ``NEWTON_ZONE_SIGMAS`` finest sigmas) Newton steps are
tried. Three ways of taking them (``PROJECTION_STEPS``):

``"secant"``
    From a point where F and grad F are known, the search stays on the
    Newton step's line ``x - t sign(F) grad F / |grad F|``: the Newton
    length first, then secant updates of t, each checked with F's value
    alone. Near the surface F is close to a distance, whose gradient lines
    are straight, so the line usually reaches ``|F| <= tol`` without a
    second gradient; a value costs about half a value and gradient (the
    network's gradient graph is 2-3x its value graph). The gradient is
    evaluated again only where the line stops lowering ``|F|``.
``"newton"``
    Every Newton step evaluates F and grad F at its end.
``"bounded"``
    Every step first bounds the gradient (the certified radius) and takes
    the longer of the two steps: the reference.

In every mode a step of the Newton kind that does not lower ``|F|`` is
undone, and the next step from that point is a certified one. With secant
steps a point also stops, unconverged, where ``|F|`` has not halved over
its last ``max(STALL_WINDOW, iterations / STALL_WINDOWS_PER_CAP)``
evaluations. All coordinates are normalised;
``|F|`` and tolerances in normalised units.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

PROJECTION_STEPS = ("secant", "newton", "bounded")
# Newton steps are tried only this close to the surface (in multiples of the
# finest sigma) and never longer than this multiple of |F|.
NEWTON_ZONE_SIGMAS = 1.0
NEWTON_MAX_STEP_FACTOR = 2.0
# A secant update beyond this multiple of |F| / min(|grad F|, 1) at the line's
# start leaves the line. Where |grad F| is well below 1 (beast's and suzanne's
# slow points: 0.13-0.35) the zero lies about |F| / |grad F| away, and a cap of
# 4 |F| alone made those points crawl in capped steps, a gradient every other
# evaluation (bench/results/query.md, session 19).
LINE_MAX_LENGTH_FACTOR = 2.0 * NEWTON_MAX_STEP_FACTOR
# With secant steps, a point whose |F| has not fallen below this share of its
# value STALL_WINDOW evaluations earlier stops there, unconverged: at that pace
# it needs over 100 evaluations to go from 1e-3 to 1e-5, past the default cap
# of 64, and such points (a positive minimum of |F| with no zero in reach, a
# crawl of certified steps) kept whole chunks iterating in tiny batches:
# 4-24% of the projection's time on bunny, beast and suzanne, for 0.005-0.035%
# of points that then converge (bench/results/query.md, session 19).
# A caller who allows more evaluations allows a slower pace: the window is at
# least this share of the cap.
STALL_WINDOW = 16
STALL_WINDOWS_PER_CAP = 4
STALL_FACTOR = 0.5


class _Lines:
    """Per point, the line being searched: start, unit direction, the last two (t, phi) and the best t.

    ``phi(t) = sign(F(start)) F(start + t direction)`` falls from ``|F(start)|``
    at ``t = 0``, with slope ``-|grad F(start)|``, towards the zero. The
    first update after the Newton step fits the parabola through phi(0),
    phi'(0) and phi(t) (on the bunny 66% of the points then reach the
    tolerance at the second value, against 56% with a secant); later ones
    are secant updates.
    """

    def __init__(self, n: int):
        self.on = np.zeros(n, dtype=bool)
        self.direction = np.zeros((n, 3))
        self.sign = np.zeros(n)
        self.t_last = np.zeros(n)
        self.phi_last = np.zeros(n)
        self.t_next = np.zeros(n)
        self.t_best = np.zeros(n)
        self.abs_best = np.zeros(n)
        self.t_cap = np.zeros(n)
        self.slope = np.zeros(n)

    def start(self, idx, value, grad, norm, newton):
        self.on[idx] = True
        self.sign[idx] = np.sign(value)
        self.direction[idx] = -(self.sign[idx] / norm)[:, None] * grad
        self.t_last[idx] = 0.0
        self.phi_last[idx] = np.abs(value)
        self.t_best[idx] = 0.0
        self.abs_best[idx] = np.abs(value)
        self.t_next[idx] = newton
        self.t_cap[idx] = LINE_MAX_LENGTH_FACTOR * np.abs(value) / np.minimum(norm, 1.0)
        self.slope[idx] = norm

    def advance(self, idx, phi):
        """Record phi at t_next for lines ``idx`` that lowered |phi|; returns which of them stay on the line."""
        t, t_last, phi_last = self.t_next[idx], self.t_last[idx], self.phi_last[idx]
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            t_new = t - phi * (t - t_last) / (phi - phi_last)
            first = t_last == 0.0
            slope = self.slope[idx[first]]
            curvature = (phi[first] - phi_last[first] + slope * t[first]) / t[first] ** 2
            discriminant = slope * slope - 4.0 * curvature * phi_last[first]
            parabola = 2.0 * phi_last[first] / (slope + np.sqrt(discriminant))
            t_new[first] = np.where(discriminant >= 0.0, parabola, t_new[first])
        self.t_best[idx] = t
        self.abs_best[idx] = np.abs(phi)
        self.t_last[idx] = t
        self.phi_last[idx] = phi
        stays = np.isfinite(t_new) & (t_new > 0.0) & (t_new <= self.t_cap[idx]) & (t_new != t)
        self.t_next[idx[stays]] = t_new[stays]
        return stays


def project_to_zero_set(field: Callable, zero_free_radius: Callable, newton_zone: float, x0: np.ndarray,
                        iterations: int, tol: float, steps: str = "secant"):
    """Move points onto ``F = 0``, never across it with a certified step.

    Parameters
    ----------
    field : callable
      ``field(x)`` -> (m,) F; ``field(x, gradient=True)`` -> ((m,) F, (m, 3) grad F).
    zero_free_radius : callable
      ``zero_free_radius(x, abs_value)`` -> (m,) radius of a ball around each
      point certified to hold no zero of F.
    newton_zone : float
      ``|F|`` at or below which Newton steps are tried.
    x0 : (n, 3) float
      Start points.
    iterations : int
      Evaluations of F per point at most, after the one at ``x0`` (fewer
      where a point stalls, with secant steps).
    tol : float
      A point has converged when ``|F| <= tol``.
    steps : str
      One of ``PROJECTION_STEPS``.

    Returns
    -------
    x : (n, 3) float64
      The last accepted iterate.
    start_value : (n,) float64
      F at ``x0``.
    converged : (n,) bool
      ``|F(x)| <= tol``.
    normal : (n, 3) float64
      Unit grad F at ``x`` or, where ``x`` was reached along a line of
      value-only steps, at that line's start (the line's direction, up to
      sign); zero where grad F vanished.
    """
    if steps not in PROJECTION_STEPS:
        raise ValueError(f"steps must be one of {PROJECTION_STEPS}, got {steps!r}")
    n = len(x0)
    x = np.array(x0, dtype=np.float64)
    value, grad = field(x, gradient=True)
    start_value = value.copy()
    converged = np.abs(value) <= tol
    active = ~converged
    newton_allowed = np.ones(n, dtype=bool)
    lines = _Lines(n)
    checkpoint = np.abs(value)
    stall_window = max(STALL_WINDOW, iterations // STALL_WINDOWS_PER_CAP)
    for step_count in range(1, iterations + 1):
        # points at which F and grad F are known: a line to search, a Newton step or a certified one
        idx = np.flatnonzero(active & ~lines.on)
        norm = np.linalg.norm(grad[idx], axis=1)
        active[idx[norm == 0.0]] = False
        idx, norm = idx[norm > 0.0], norm[norm > 0.0]
        fa, ga = value[idx], grad[idx]
        abs_f = np.abs(fa)
        newton = np.minimum(abs_f / norm, NEWTON_MAX_STEP_FACTOR * abs_f)
        in_zone = newton_allowed[idx] & (abs_f <= newton_zone)
        safe = np.zeros(len(idx))
        use_newton = np.zeros(len(idx), dtype=bool)
        if steps == "secant":
            lines.start(idx[in_zone], fa[in_zone], ga[in_zone], norm[in_zone], newton[in_zone])
            keep = ~in_zone
            idx, fa, ga, abs_f, norm, newton, safe = (a[keep] for a in (idx, fa, ga, abs_f, norm, newton, safe))
            use_newton = use_newton[keep]
            if idx.size:
                safe = zero_free_radius(x[idx], abs_f)
        elif steps == "newton":
            # a Newton step that lowers |F| is kept whatever the certified radius, so near the surface the
            # gradient bound (a pass as costly as the field) is needed only where Newton is not allowed
            use_newton = in_zone
            if not in_zone.all():
                safe[~in_zone] = zero_free_radius(x[idx[~in_zone]], abs_f[~in_zone])
        elif idx.size:
            safe = zero_free_radius(x[idx], abs_f)
            use_newton = in_zone & (newton > safe)
        step = np.where(use_newton, newton, safe)
        x_step = x[idx] - (np.sign(fa) * step / norm)[:, None] * ga

        # value-only steps along the lines
        on = np.flatnonzero(lines.on)
        left = np.zeros(0, dtype=np.int64)
        if on.size:
            t = lines.t_next[on]
            phi = lines.sign[on] * field(x[on] + t[:, None] * lines.direction[on])
            done = np.abs(phi) <= tol
            finished = on[done]
            x[finished] += t[done, None] * lines.direction[finished]
            value[finished] = lines.sign[finished] * phi[done]
            converged[finished] = True
            active[finished] = False
            lines.on[finished] = False
            better = ~done & (np.abs(phi) < lines.abs_best[on])
            improving = on[better]
            stays = lines.advance(improving, phi[better])
            left = np.concatenate([on[~done & ~better], improving[~stays]])
            lines.on[left] = False
            # a line whose first (Newton) step did not lower |F| is undone: a certified step comes next
            newton_allowed[left[lines.t_best[left] == 0.0]] = False
            left = left[lines.t_best[left] > 0.0]
            x[left] += lines.t_best[left, None] * lines.direction[left]

        # F and grad F at the ends of gradient steps and where a line stopped short of the zero
        at = np.concatenate([x_step, x[left]])
        if len(at):
            f_new, g_new = field(at, gradient=True)
            f_step, g_step = f_new[:len(idx)], g_new[:len(idx)]
            ok = ~(use_newton & ~(np.abs(f_step) < abs_f))
            x[idx[ok]], value[idx[ok]], grad[idx[ok]] = x_step[ok], f_step[ok], g_step[ok]
            newton_allowed[idx] = ok
            value[left], grad[left] = f_new[len(idx):], g_new[len(idx):]
            newton_allowed[left] = True
            touched = np.concatenate([idx, left])
            done = touched[np.abs(value[touched]) <= tol]
            converged[done] = True
            active[done] = False
        if steps == "secant" and step_count % stall_window == 0:
            reached = np.where(lines.on, lines.abs_best, np.abs(value))
            stalled = active & (reached > STALL_FACTOR * checkpoint)
            on_line = np.flatnonzero(stalled & lines.on)
            x[on_line] += lines.t_best[on_line, None] * lines.direction[on_line]
            value[on_line] = lines.sign[on_line] * lines.phi_last[on_line]
            active[stalled] = False
            lines.on[stalled] = False
            checkpoint = reached
        if not active.any():
            break
    norm = np.linalg.norm(grad, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        normal = np.where(norm > 0.0, grad / norm, 0.0)
    return x, start_value, converged, normal
