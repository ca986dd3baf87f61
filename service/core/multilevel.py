"""A detail field in levels: ``d = d_0 + d_1 + ... + d_{L-1}``, each level a fixed-support RBF sum.

One support radius for every centre lets the worst region of a model set the
cost of the whole field (the paper's sigma = 1.1 x the largest centre distance
to f's zero set). In levels, each level ``l`` is a :class:`DetailField` with
its own ``sigma_l`` and kernel; the coarse levels (large sigma, few centres)
sit only where the network's zero set is far from the surface, and the finest
level (small sigma) covers the whole surface. The worker fits them coarse to
fine, each on the residual of the field so far, so every level's system is
the usual SPD one. A bundle of format 1 is one level.

Every query keeps its guarantee, because each bound adds up over levels:

- ``d`` and ``grad d`` vanish outside the union of the level supports, where
  ``F = f`` is 1-Lipschitz; the distance from a point to that union is
  ``min_l (distance to level l's nearest centre - sigma_l)``;
- ``|grad d| <= sum_l |grad d_l|`` on any ball, and each level's rigorous
  bound (:meth:`DetailField.step_terms`) bounds its own term;
- ``K = 1 + sum_l (K_l - 1)`` bounds ``|grad F|`` everywhere.

Levels of one kernel with radii within :data:`MERGE_RADIUS_RATIO` of each
other, none of them small beside the others, share one lookup (a
:class:`DetailField` with per-centre radii, cells of the largest): the support
classes of the finest level (radii sigma / 2^(c/6), c <= 3) are then one pass
over the grid, not four. Such a lookup bounds the distance to its support with
its largest radius, a lower bound, which keeps every use above safe.

Everything is in normalised coordinates.
"""

from __future__ import annotations

import numpy as np

from .bundle import Level
from .detail import DetailField

# Levels whose radii lie within this factor share one lookup: with the finest level's four support classes (a
# factor 2^(1/2)) as separate lookups, raycasts ran at 0.69-1.04x the one-sigma bundles' rate, merged at
# 0.87-1.16x, and the bunny's values 1.25x faster (bench/results/local-supports.md, session 10), while cells
# sized for the largest radius visit at most 1.5^2 times the centres a surface needs.
MERGE_RADIUS_RATIO = 1.5
# ...and none holds fewer than this share of the group's centres: a small level costs little on its own,
# while joining it makes every centre of the group pay for per-centre radii (the bunny's one-sigma bundle,
# 35 coarse centres beside 300k: 1.22 M values/s a thread apart, 1.05 merged).
MERGE_MIN_SHARE = 0.05


def lookup_groups(levels) -> list[list[int]]:
    """The non-empty levels, in order, grouped into shared lookups.

    Parameters
    ----------
    levels : sequence of Level

    Returns
    -------
    groups : list of list of int
      Indices into ``levels``; consecutive levels of one kernel join a group
      while its largest radius stays within ``MERGE_RADIUS_RATIO`` of its
      smallest and each member holds at least ``MERGE_MIN_SHARE`` of its
      centres.
    """
    groups: list[list[int]] = []
    for index, level in enumerate(levels):
        if not level.count:
            continue
        if groups:
            group = [levels[i] for i in groups[-1]] + [level]
            radii = [member.sigma for member in group]
            total = sum(member.count for member in group)
            if (len({member.kernel for member in group}) == 1 and max(radii) <= MERGE_RADIUS_RATIO * min(radii)
                    and min(member.count for member in group) >= MERGE_MIN_SHARE * total):
                groups[-1].append(index)
                continue
        groups.append([index])
    return groups


class MultilevelDetail:
    """The sum of :class:`DetailField` levels, with the lookups the engine needs.

    Parameters
    ----------
    centers : (N, 3) float
      All centres, level after level (coarse first), normalised coordinates.
    weights : (N,) float
      Their weights, normalised distance units.
    levels : sequence of Level
      One per level, in the same order; their counts add up to N. A level of
      zero centres is allowed (it contributes nothing).
    index : str
      ``"grid"`` or ``"kdtree"`` (see :class:`DetailField`).
    """

    def __init__(self, centers, weights, levels, index: str = "grid"):
        centers = np.asarray(centers)
        weights = np.asarray(weights)
        levels = [Level(float(level.sigma), str(level.kernel), int(level.count)) for level in levels]
        if not levels:
            raise ValueError("a detail field needs at least one level")
        if sum(level.count for level in levels) != centers.shape[0]:
            raise ValueError(f"the levels hold {sum(level.count for level in levels)} centres, "
                             f"the arrays {centers.shape[0]}")
        bounds = np.cumsum([0] + [level.count for level in levels])
        self.levels = levels
        # one lookup per group of merged levels (a level alone keeps its one radius)
        self.fields = []
        for group in lookup_groups(levels):
            rows = np.concatenate([np.arange(bounds[i], bounds[i + 1]) for i in group])
            radii = (levels[group[0]].sigma if len(group) == 1 else
                     np.concatenate([np.full(levels[i].count, levels[i].sigma) for i in group]))
            self.fields.append(DetailField(centers[rows], weights[rows], radii, levels[group[0]].kernel, index=index))
        self.count = int(centers.shape[0])
        # the radius of every support: what a caller that knows only one sigma must assume
        self.sigma = max(level.sigma for level in levels)
        # the finest level's, which sets the cost of a lookup ball
        self.finest_sigma = levels[-1].sigma

    @property
    def centers(self) -> np.ndarray:
        """(N, 3) float64: every centre (in the lookup's order, not the bundle's)."""
        if not self.fields:
            return np.zeros((0, 3))
        return np.concatenate([field.centers for field in self.fields])

    def evaluate(self, points, gradient: bool = False):
        """``d(x)`` (and ``grad d(x)``): the sum over levels; see :meth:`DetailField.evaluate`."""
        points = DetailField._check_points(points)
        if len(self.fields) == 1:
            return self.fields[0].evaluate(points, gradient=gradient)
        values = np.zeros(points.shape[0])
        gradients = np.zeros((points.shape[0], 3)) if gradient else None
        for field in self.fields:
            if gradient:
                value, grad = field.evaluate(points, gradient=True)
                gradients += grad
            else:
                value = field.evaluate(points)
            values += value
        return (values, gradients) if gradient else values

    def support_mask(self, points) -> np.ndarray:
        """(n,) bool: which points lie in some level's support (False: ``d = 0`` and ``grad d = 0`` there)."""
        points = DetailField._check_points(points)
        inside = np.zeros(points.shape[0], dtype=bool)
        for field in self.fields:
            inside |= field.support_mask(points)
        return inside

    def support_distance(self, points, reach=None) -> np.ndarray:
        """Distance from each point to the support, ``min_l max(|x - nearest c in l| - sigma_l, 0)``.

        ``d`` vanishes with its gradient on the open ball of that radius.

        Parameters
        ----------
        points : (n, 3) float
          Normalised coordinates.
        reach : float or (n,) float, optional
          Distances beyond it come back as ``reach`` (a lower bound: the
          support is at least that far), exact below it; far cheaper for
          points far from the surface.

        Returns
        -------
        distances : (n,) float64
          Normalised units, >= 0; inf without centres (and without ``reach``).
        """
        points = DetailField._check_points(points)
        distance = np.full(points.shape[0], np.inf)
        if reach is not None:
            distance[:] = DetailField._check_radii(reach, points.shape[0])
        for field in self.fields:
            nearest = field.nearest_center_distance(points, None if reach is None else field.sigma + reach)
            distance = np.minimum(distance, np.maximum(nearest - field.sigma, 0.0))
        return distance

    def support_distance_lower_bound(self, points) -> np.ndarray:
        """A cheap lower bound on :meth:`support_distance` (from each level's coarse distance grid).

        Returns
        -------
        lower : (n,) float64
          Normalised units, >= 0; inf without centres.
        """
        points = DetailField._check_points(points)
        lower = np.full(points.shape[0], np.inf)
        for field in self.fields:
            lower = np.minimum(lower, field.nearest_center_lower_bound(points) - field.sigma)
        return np.maximum(lower, 0.0)

    def neighbour_count(self, points) -> np.ndarray:
        """(n,) int64: centres, over all levels, whose support holds each point."""
        points = DetailField._check_points(points)
        counts = np.zeros(points.shape[0], dtype=np.int64)
        for field in self.fields:
            counts += field.neighbour_count(points)
        return counts

    def ball_range(self, points, radius) -> tuple[np.ndarray, np.ndarray]:
        """Rigorous bounds of ``d`` on each closed ball ``B(x, radius)``: the sums of the lookups' bounds
        (:meth:`DetailField.ball_range`)."""
        points = DetailField._check_points(points)
        lower = np.zeros(points.shape[0])
        upper = np.zeros(points.shape[0])
        for field in self.fields:
            low, high = field.ball_range(points, radius)
            lower += low
            upper += high
        return lower, upper

    def gradient_bound(self, points, radius) -> np.ndarray:
        """Rigorous upper bound of ``|grad d|`` on each ball ``B(x, radius)``: the sum of the levels' bounds."""
        return self.step_terms(points, radius)[0]

    def step_terms(self, points, radius) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The bound of :meth:`gradient_bound`, the distance to the support and the bound's pieces, in one pass.

        Parameters
        ----------
        points : (n, 3) float
          Ball centres, normalised coordinates.
        radius : float or (n,) float
          Ball radii, normalised units, >= 0.

        Returns
        -------
        bounds : (n,) float64
          Upper bound of ``|grad d|`` on ``B(x, radius)``.
        support_free : (n,) float64
          Distance from x to the support when some level's support comes
          within ``radius`` of x, else inf (the ball misses the support).
        terms : (n, 3) float64
          Slope bound, a bound on ``|grad d(x)|`` and a bound on the Hessian's
          norm on the ball, each summed over levels, so that ``|grad d| <=
          terms[1] + terms[2] r`` on every ``B(x, r)``, r <= radius.
        """
        points = DetailField._check_points(points)
        n = points.shape[0]
        bounds = np.zeros(n)
        support_free = np.full(n, np.inf)
        terms = np.zeros((n, 3))
        for field in self.fields:
            level_bounds, nearest, level_terms = field.step_terms(points, radius)
            bounds += level_bounds
            terms += level_terms
            with np.errstate(invalid="ignore"):
                support_free = np.minimum(support_free, np.where(np.isfinite(nearest),
                                                                 np.maximum(nearest - field.sigma, 0.0), np.inf))
        return bounds, support_free, terms
