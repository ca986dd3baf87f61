"""The closest point's search for the nearest point of F = 0: starts from the zero-set cover, tangent steps.

From a point far from the surface, the projection's certified steps follow
-grad F, and far from the surface the 1-Lipschitz network's gradient does not
point at the nearest part of the surface: on the bunny's bundle uniform
queries projected that way land a median 5.9e-3 normalised farther from the
query than the mesh's distance (p99 0.17). F's zero set lies only in the
cover's possibly crossed leaves, so the zero nearest to a query is in, or at
the side of, a crossed leaf no farther than it. :func:`project_from_cover`:

- a query the cover proves farther from the zero set than the Newton zone
  takes one Newton step where ``|grad F|`` is 1 there, as a distance's is; if
  that lands on the zero set it is the answer (on a distance, the nearest
  point). Otherwise it is projected from the nearest point of the nearest
  crossed leaf, and from the query where that does not converge;
- every converged answer that lies farther from the query than its tangent
  plane by over ``TANGENT_EXCESS`` then takes up to ``TANGENT_ROUNDS``
  tangent steps: ``TANGENT_STEP`` of the query's offset within that plane,
  projected back onto the zero set, kept where it lands nearer the query.

Bunny, uniform queries in the padded box: a median 7.2e-4 farther than the
mesh's distance, p99 0.033, 4.7% of answers beyond 0.01 (38% before); the
nearer of the cover's and the query's own landing, tried as well, bought
7.0e-4 / 0.031 / 4.3% for a fifth more time (bench/results/query.md,
session 20).

Everything is in normalised coordinates.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
from scipy.spatial import cKDTree

from .zero_set_cover import ZeroSetCover, cover_leaves

CLOSEST_POINT_SEARCHES = ("nearest", "descent")
# Leaves whose centres are nearest to a query, among which the nearest box is
# looked for first (crossed leaves differ in size where the cover stopped
# splitting early; where these may miss it, every leaf close enough is checked).
CANDIDATE_LEAVES = 8
# Tangent steps per answer, and the share of the tangent offset each takes:
# a full step overshoots where the surface curves away from the query (on a
# sphere it does whenever the query is farther than the radius from the
# surface); on the bunny half steps took the answers beyond 0.01 of the optimum
# from 11% to 5.1% in one round and 3.8% in two, full steps to 8.9% and 8.4%
# (session 20). A step that does not land nearer ends the point's rounds.
TANGENT_ROUNDS = 2
TANGENT_STEP = 0.5
# An answer is taken a tangent step further only where it lies farther from the
# query than its tangent plane by more than this (normalised): where a
# projection from near the surface already went along the normal, the step
# would cost a projection and gain nothing (no gradient is spent on the
# check: the projection reports the normal it last knew).
TANGENT_EXCESS = 1e-4
# Evaluations of F a tangent step's projection may take (it starts near the
# surface; one that needs more is not kept): the few points of a chunk that
# take one otherwise kept it iterating in small, overhead-bound batches. Its
# steps are Newton steps wherever it starts (a step that does not lower |F| is
# still undone): the certified steps protect against crossing the surface,
# and a tangent step's landing is kept only where it is nearer anyway. On
# uniform queries that took beast from 0.66x to 0.76x of the descent's rate
# with the same answers or nearer (bunny 0.58x -> 0.63x); Newton steps from
# the cover's starts as well would reach 1.04x on beast but double its answers
# beyond 0.01 of the optimum (7.4% -> 15.3%: a thin part's other sheet), so
# those stay certified (session 20).
TANGENT_ITERATIONS = 12
# A far query's Newton step is checked for landing on the zero set only where
# |grad F| is within this of 1, as a distance's is.
EIKONAL_SLACK = 1e-3


def crossed_leaves(cover: ZeroSetCover) -> tuple[np.ndarray, np.ndarray]:
    """Lower corners (m, 3) and sides (m,) of the cover's possibly crossed leaves, level by level."""
    nodes, lower, size = cover_leaves(cover)
    crossed = cover.sign[nodes] == 0
    return lower[crossed], size[crossed]


class BoxIndex:
    """Nearest of a set of axis-aligned cubes, per query point.

    Parameters
    ----------
    lower : (m, 3) float
      Lower corners.
    size : (m,) float
      Sides.
    """

    def __init__(self, lower: np.ndarray, size: np.ndarray):
        self.lower = np.asarray(lower, dtype=np.float64).reshape(-1, 3)
        self.size = np.asarray(size, dtype=np.float64).reshape(-1)
        self.upper = self.lower + self.size[:, None]
        self._tree = cKDTree(self.lower + 0.5 * self.size[:, None]) if len(self.size) else None
        self._largest_half_diagonal = 0.5 * np.sqrt(3.0) * float(self.size.max()) if len(self.size) else 0.0

    @property
    def count(self) -> int:
        return int(len(self.size))

    def nearest_points(self, points: np.ndarray) -> np.ndarray:
        """The point of the nearest cube nearest each query; the query itself where there is no cube.

        Parameters
        ----------
        points : (n, 3) float
          Normalised coordinates.

        Returns
        -------
        starts : (n, 3) float64
        """
        x = np.asarray(points, dtype=np.float64)
        if self._tree is None or len(x) == 0:
            return x.copy()
        k = min(CANDIDATE_LEAVES, self.count)
        centre_distance, leaves = self._tree.query(x, k=k)
        centre_distance, leaves = centre_distance.reshape(len(x), k), leaves.reshape(len(x), k)
        clamped = np.clip(x[:, None, :], self.lower[leaves], self.upper[leaves])
        distance = np.linalg.norm(clamped - x[:, None, :], axis=2)
        best = np.argmin(distance, axis=1)
        starts = clamped[np.arange(len(x)), best]
        # a leaf whose box is nearer than the best found has its centre within that distance plus its
        # half-diagonal: where the candidates do not reach that far, look at every leaf that close
        reach = distance[np.arange(len(x)), best] + self._largest_half_diagonal
        unsure = np.flatnonzero(centre_distance[:, -1] < reach)
        for row, nearby in zip(unsure, self._tree.query_ball_point(x[unsure], reach[unsure])):
            nearby = np.asarray(nearby, dtype=np.int64)
            candidates = np.clip(x[row], self.lower[nearby], self.upper[nearby])
            starts[row] = candidates[np.argmin(np.linalg.norm(candidates - x[row], axis=1))]
        return starts


class CrossedLeafIndex(BoxIndex):
    """Nearest possibly crossed leaf of a cover, per query point.

    Parameters
    ----------
    cover : ZeroSetCover
    """

    def __init__(self, cover: ZeroSetCover):
        super().__init__(*crossed_leaves(cover))


def project_from_cover(project: Callable, field: Callable, tol: float, x0: np.ndarray, far: np.ndarray,
                       starts: np.ndarray):
    """Closest points: far queries from the cover's starts (after one Newton step from the query), then tangent steps.

    Parameters
    ----------
    project : callable
      ``project(x, iterations=None, newton_anywhere=False)`` -> ((m, 3)
      landing, (m,) F at x, (m,) bool converged, (m, 3) unit normal at the
      landing), as :func:`.projection.project_to_zero_set`, with at most
      ``iterations`` evaluations a point where given, and Newton steps tried
      wherever ``|F|`` is (not only in the Newton zone) where asked.
    field : callable
      ``field(x, gradient=True)`` -> ((m,) F, (m, 3) grad F).
    tol : float
      A point is on the zero set where ``|F| <= tol``.
    x0 : (n, 3) float
      The queries.
    far : (n,) bool
      Which queries start from the cover.
    starts : (n, 3) float
      The cover's start where ``far``, the query elsewhere.

    Returns
    -------
    x : (n, 3) float64
      A far query whose Newton step lands on the zero set (where F is a
      distance it lands on the nearest point) keeps that landing; the other
      far queries are projected from the cover's start, or from where they
      are where that does not converge. Every converged answer farther from
      the query than its tangent plane by over ``TANGENT_EXCESS`` then takes
      tangent steps while they land nearer.
    value : (n,) float64
      F at the query.
    converged : (n,) bool
    """
    near = np.flatnonzero(~far)
    rows = np.flatnonzero(far)
    x = np.array(starts, dtype=np.float64)
    value = np.zeros(len(x0))
    converged = np.zeros(len(x0), dtype=bool)
    normal = np.zeros((len(x0), 3))
    if near.size:
        x[near], value[near], converged[near], normal[near] = project(x0[near])
    if rows.size:
        value[rows], grad = field(x0[rows], gradient=True)
        norm_squared = np.einsum("ij,ij->i", grad, grad)
        with np.errstate(invalid="ignore", divide="ignore"):
            newton = x0[rows] - (value[rows] / norm_squared)[:, None] * grad
        # only where F may be a distance there: a fitted field's far gradient is shorter (a median 0.71 on the
        # bunny's uniform queries) and its Newton step lands on the zero set for under 0.1% of them
        landed = np.isfinite(newton).all(axis=1) & (np.abs(np.sqrt(norm_squared) - 1.0) <= EIKONAL_SLACK)
        done = np.zeros(0, dtype=np.int64)
        if landed.any():
            f_newton, g_newton = field(newton[landed], gradient=True)
            on_zero = np.abs(f_newton) <= tol
            done = rows[landed][on_zero]
            x[done], converged[done] = newton[landed][on_zero], True
            normal[done] = g_newton[on_zero] / np.linalg.norm(g_newton[on_zero], axis=1, keepdims=True)
        rest = np.setdiff1d(rows, done, assume_unique=True)
        x[rest], _, converged[rest], normal[rest] = project(starts[rest])
        again = rest[~converged[rest]]  # a crossed leaf the zero set does not reach
        if again.size:
            x[again], _, converged[again], normal[again] = project(x0[again])
    rows = np.flatnonzero(converged & np.any(normal != 0.0, axis=1))
    for _ in range(TANGENT_ROUNDS):
        offset = x0[rows] - x[rows]
        along = np.einsum("ij,ij->i", offset, normal[rows])
        distance = np.linalg.norm(offset, axis=1)
        off_plane = distance - np.abs(along) > TANGENT_EXCESS
        rows, offset, along, distance = rows[off_plane], offset[off_plane], along[off_plane], distance[off_plane]
        if not rows.size:
            break
        tangent = offset - along[:, None] * normal[rows]
        moved, _, moved_converged, moved_normal = project(x[rows] + TANGENT_STEP * tangent, TANGENT_ITERATIONS, True)
        better = moved_converged & (np.linalg.norm(moved - x0[rows], axis=1) < distance)
        rows = rows[better]
        x[rows], normal[rows] = moved[better], moved_normal[better]
    return x, value, converged
