"""Swept spheres: a sphere moving along a straight segment, certified free of F's zero set or not.

Checking the configurations at both ends of a motion misses an obstacle the
motion passes through (tunnelling). A sweep proves the whole motion instead.
At a point p of the segment with a zero-free radius rho (a ball B(p, rho)
that holds no zero of F, and F > 0 at p, so F > 0 on the whole ball), every
sphere of radius r centred within ``rho - r`` of p lies in that ball. The
march advances along the segment by ``SWEEP_STEP`` x (rho - r): over that
stretch the sphere keeps a clearance of at least ``(1 - SWEEP_STEP)(rho - r)``
to the zero set, which gives the reported lower bound on the smallest
clearance, and a stretch never reaches the ball's edge. It stops where rho <=
r (the sphere may touch: ``t_contact``, the first parameter not proven free),
at the segment's end (certified free), or after ``max_steps`` steps (not
certified; ``t_contact`` is where the proof stopped).

Radii come from the caller (the engine's ``zero_free_radius``, or a certified
leaf of the zero-set cover without evaluating F). Everything is normalised.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

# Share of the certified gap rho - r advanced per step (the rest is the clearance the stretch keeps).
SWEEP_STEP = 0.75
MAX_SWEEP_STEPS = 4096
# A gap below this (normalised) is treated as a possible contact: the march cannot make progress.
MIN_GAP = 1e-9


def sweep_segments(start: np.ndarray, end: np.ndarray, radius: np.ndarray,
                   free_radius: Callable[[np.ndarray, np.ndarray], np.ndarray], *, max_steps: int = MAX_SWEEP_STEPS):
    """March spheres of ``radius`` from ``start`` to ``end``.

    Parameters
    ----------
    start, end : (n, 3) float
      Segment ends, normalised coordinates.
    radius : (n,) float
      Sphere radii, normalised units, >= 0.
    free_radius : callable
      ``free_radius(p, r) -> (m,)``: for (m, 3) points and the radii of the
      spheres there, the radius of a ball around each point on which F > 0 is
      proven (0 where F(p) <= 0 or nothing is proven).

    Returns
    -------
    certified_free : (n,) bool
      True only if every sphere along the whole closed segment lies where F > 0.
    t_contact : (n,) float64
      For the others, the first parameter in [0, 1] not proven free (the
      sphere may touch from there on); NaN where free.
    clearance : (n,) float64
      Where free, a lower bound on the smallest distance from the moving
      sphere to the zero set of F (normalised units, >= 0); NaN elsewhere.
    """
    n = len(start)
    offset = end - start
    length = np.linalg.norm(offset, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        direction = np.where(length[:, None] > 0.0, offset / length[:, None], 0.0)
    s = np.zeros(n)
    lower = np.full(n, np.inf)
    free = np.zeros(n, dtype=bool)
    contact = np.full(n, np.nan)
    active = np.arange(n)

    def parameter(rows):
        return s[rows] / np.where(length[rows] > 0.0, length[rows], 1.0)

    for _ in range(max_steps):
        if active.size == 0:
            break
        p = start[active] + s[active, None] * direction[active]
        gap = free_radius(p, radius[active]) - radius[active]
        touching = gap <= MIN_GAP
        contact[active[touching]] = parameter(active[touching])
        active, gap = active[~touching], gap[~touching]
        remaining = length[active] - s[active]
        stretch = np.minimum(SWEEP_STEP * gap, remaining)
        lower[active] = np.minimum(lower[active], gap - stretch)
        finished = stretch >= remaining
        free[active[finished]] = True
        s[active] += stretch
        active = active[~finished]
    contact[active] = parameter(active)
    clearance = np.where(free, lower, np.nan)
    return free, np.where(free, np.nan, np.clip(contact, 0.0, 1.0)), clearance
