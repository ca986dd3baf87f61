"""Coarse levels of the detail field: large supports only where the network's zero set is far from the surface.

The paper sets one support radius for every centre, sigma = 1.1 x the largest
distance from a centre to f's zero set, so the single worst region of a model
sets the size of the matrix, the solve, K and the cost of every query. Here
the finest level keeps the small support the centre spacing asks for
(``min_support_spacing`` spacings), and the centres it cannot reach, those
farther than ``min_support_spacing x spacing / support_scale`` from the zero
set, get coarse levels first:

1. sigma_l = ``support_scale`` x the largest distance among those far centres
   (the paper's rule, applied to them only); with ``coarse_level_ratio`` > 0,
   a level other than the last serves only the far centres within that factor
   of the largest distance (a ladder of sigmas: the rest wait for a level whose
   smaller sigma suits them, rather than the worst centre's support spreading
   over every region that is merely a little too far);
2. the level's surface centres are the fine centres within REGION_SPACINGS
   of its spacing of a served one, thinned to one per cell of that spacing,
   sigma_l / SPACINGS_PER_SIGMA, so they stay where the need is; each also
   gets two off-surface centres, at +-OFFSET x sigma_l along the mesh normal;
3. its weights solve the usual SPD system on the residual of the field so far,
   ``A_l w_l = t_i - (f + d_0 + ... + d_{l-1})(x_i)``, where t_i is 0 at the
   surface centres and 0.8 x the exact signed distance to the mesh at the
   off-surface ones (below it, so that the interpolant's error between
   centres does not make F overestimate the distance). Pinning only
   the surface, a level this wide would bend F anywhere in its support and
   could put zeros of F away from the mesh (the paper's "bubbles", measured on
   the ogre: zero set p99 1.2e-2); with the off-surface values F keeps the
   sign and about the size of the distance across the band it changes;
4. the fine centres whose projection can meet the new support are projected
   again onto the zero set of the corrected field (safe steps with the levels'
   rigorous gradient bounds), and the loop goes on while some are still far,
   up to ``coarse_levels`` levels;
5. past that cap, a few stragglers (at most STRAGGLER_SHARE of the centres)
   still beyond reach get up to STRAGGLER_LEVELS more levels of their own.
   Without them the paper's rule would let those few set the finest sigma of
   every centre: the cliff the cap alone leaves (the ogre's float16 network
   with 3 levels: 4 of 298k centres raised the finest sigma 0.0204 -> 0.0237,
   neighbours 140 -> 180, K 771 -> 1117). Their levels are small (the
   stragglers' region only), so they cost little of the time the cap bounds.

The finest level is then fitted (by :func:`lipsdf.worker.fit.fit_detail_field`)
on the residual field these levels leave, exactly as the single level was.

Everything is in normalised coordinates.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from lipsdf.service.core.bundle import ENCODING_QUANTISED, Level, quantise_weights
from lipsdf.service.core.fit_config import FitConfig
from lipsdf.service.core.multilevel import MultilevelDetail

from . import detail as detail_fit
from .quality import mesh_closest_faces, signed_mesh_distance
from .sampling import thin_to_cells

# A coarse level's centres reach this many of its spacings beyond the far centres, so that its
# correction tapers off over the surface around them rather than at their edge.
REGION_SPACINGS = 2.0
# Its surface centres are sigma / this apart (three layers of centres, so sparser than the finest level's
# sigma / min_support_spacing: about as many centres within sigma of a query point).
SPACINGS_PER_SIGMA = 3.5
# Its off-surface centres sit this share of sigma from the surface, on both sides...
OFFSET = 0.5
# ...where the mesh is at least this share of that offset away from them (not across a thin part).
MIN_CLEARANCE = 0.8
# Their target is the exact signed distance shrunk by this share.
UNDERSHOOT = 0.2
# Past the cap, centres still beyond the finest support's reach get levels of their own while they are at
# most this share of the centres (the cliff's stragglers: 4 of 298k on the ogre), ...
STRAGGLER_SHARE = 1e-3
# ...at most this many such levels.
STRAGGLER_LEVELS = 2


@dataclass(frozen=True)
class CoarseLevel:
    """One fitted coarse level and the record of how it was fitted."""

    centers: np.ndarray  # (n, 3) float32, normalised
    weights: np.ndarray  # (n,) float32
    sigma: float  # normalised
    kernel: str
    record: dict


@dataclass(frozen=True)
class CoarseLevels:
    """The coarse levels, the field they leave for the finest level, and the fine centres' distances to it."""

    levels: list[CoarseLevel]
    field: detail_fit.FieldFunction  # f + the levels (with .values, and .step_bound when levels exist)
    distances: np.ndarray  # (N,) the fine centres' distances to that field's zero set


def residual_field(network_field: detail_fit.FieldFunction, levels: list[CoarseLevel]) -> detail_fit.FieldFunction:
    """``f + d_0 + ... `` as a field function, with ``.values`` and ``.step_bound``.

    ``.step_bound(points, radii)`` bounds ``|grad|`` on each ball (1 for f plus
    the levels' rigorous bounds), for safe projection steps. Without levels it
    is the network's field itself.
    """
    if not levels:
        return network_field
    detail = levels_detail(levels)
    field = detail_fit.plus_detail(network_field, detail)
    field.values = lambda points: network_field.values(points) + detail.evaluate(points)
    field.step_bound = lambda points, radii: 1.0 + detail.gradient_bound(points, radii)
    return field


def levels_detail(levels: list[CoarseLevel], finest: list[tuple[np.ndarray, np.ndarray, float, str]] | None = None
                  ) -> MultilevelDetail:
    """The levels (and optionally the finest level's parts: centers, weights, sigma, kernel) as one MultilevelDetail."""
    parts = [(level.centers, level.weights, level.sigma, level.kernel) for level in levels]
    parts += finest or []
    return MultilevelDetail(np.concatenate([np.asarray(c, np.float32).reshape(-1, 3) for c, _, _, _ in parts]),
                            np.concatenate([np.asarray(w, np.float32).reshape(-1) for _, w, _, _ in parts]),
                            [Level(sigma, kernel, len(w)) for _, w, sigma, kernel in parts])


def fit_coarse_levels(mesh: trimesh.Trimesh, network_field: detail_fit.FieldFunction, centers: np.ndarray,
                      distances: np.ndarray, spacing: float, config: FitConfig,
                      choose_kernel: Callable[[float, float, FitConfig], tuple[str, str]],
                      progress: Callable[[str], None] | None = None) -> CoarseLevels:
    """Coarse levels for the fine centres that are too far from f's zero set for the finest support.

    Parameters
    ----------
    mesh : trimesh.Trimesh
      The normalised mesh (normals and the exact signed distance of the off-surface centres).
    network_field : callable
      f and grad f, with ``.values``.
    centers : (N, 3) float
      The finest level's centres, on the surface.
    distances : (N,) float
      Their distances to f's zero set (projection).
    spacing : float
      Their median spacing.
    choose_kernel : callable
      (spacing, sigma, config) -> (kernel, why).

    Returns
    -------
    CoarseLevels
      No level when ``config.coarse_levels`` is 0, there is no spacing floor,
      or every centre is within reach.
    """
    centers = np.asarray(centers, dtype=np.float64)
    distances = np.asarray(distances, dtype=np.float64).copy()
    reach = config.min_support_spacing * spacing / config.support_scale
    levels: list[CoarseLevel] = []
    field = network_field
    if config.min_support_spacing <= 0.0:
        return CoarseLevels(levels, field, distances)
    for number in range(config.coarse_levels + STRAGGLER_LEVELS if config.coarse_levels else 0):
        far = distances > reach
        if not far.any():
            break
        straggling = number >= config.coarse_levels
        if straggling and far.sum() > STRAGGLER_SHARE * len(distances):
            break
        farthest = float(distances[far].max())
        served = far
        if config.coarse_level_ratio > 0.0 and number < config.coarse_levels - 1:
            served = distances > max(reach, farthest / config.coarse_level_ratio)
        sigma = config.support_scale * farthest
        cell = sigma / SPACINGS_PER_SIGMA
        near_far = np.isfinite(cKDTree(centers[served]).query(centers, distance_upper_bound=REGION_SPACINGS * cell)[0])
        candidates = centers[near_far]
        on_surface = candidates[thin_to_cells(candidates, cell)]
        if len(on_surface) < 2:
            break
        _, faces, _ = mesh_closest_faces(mesh, on_surface)
        normals = mesh.face_normals[faces]
        offset = OFFSET * sigma
        off_surface = np.concatenate([on_surface + offset * normals, on_surface - offset * normals])
        off_surface = off_surface[thin_to_cells(off_surface, cell)]
        signed = signed_mesh_distance(mesh, off_surface)
        # where the mesh is thinner than the offset (or folds back), an offset point lands near another part
        # of the surface: its value would contradict its neighbours' and blow the weights up, so it is left out
        clear = np.abs(signed) >= MIN_CLEARANCE * offset
        level_centers = np.concatenate([on_surface, off_surface[clear]])
        # aim below the distance off the surface, so that the interpolant's error between centres does not
        # make F overestimate it (a safe field may underestimate the distance, never overestimate it)
        target = np.concatenate([np.zeros(len(on_surface)), (1.0 - UNDERSHOOT) * signed[clear]])
        level_spacing = float(np.median(cKDTree(level_centers).query(level_centers, k=2)[0][:, 1]))
        kernel, kernel_rule = choose_kernel(level_spacing, sigma, config)
        if progress is not None:
            progress(f"coarse level {number + 1}: {len(level_centers)} centres, sigma {sigma:.4g}")
        center_bits = None
        if config.detail_encoding == ENCODING_QUANTISED:
            # solved where the bundle will put them, on the full 16-bit grid whatever ``center_bits`` says for
            # the finest level: a coarse level holds 0.1-2% of the centres, and its d is steep where it serves
            # far centres, so a coarser grid would move its values by |grad d| x the offset (tests/test_coarse_levels.py)
            center_bits = 16
            level_centers = detail_fit.stored_centers(level_centers, center_bits)
        system = detail_fit.RbfSystem(level_centers, sigma, kernel)
        solve = system.solve(target - field.values(level_centers), tolerance=config.solver_tolerance)
        centers32 = level_centers.astype(np.float32)
        weights32 = (quantise_weights(solve.weights, [len(centers32)])
                     if config.detail_encoding == ENCODING_QUANTISED else solve.weights.astype(np.float32))
        record = {
            "sigma_normalised": sigma, "kernel": kernel, "kernel_rule": kernel_rule, "count": int(len(level_centers)),
            "surface_centers": int(len(on_surface)), "offset_normalised": offset,
            "offsets_left_out": int((~clear).sum()),
            "spacing_normalised": level_spacing, "center_bits": center_bits,
            "far_centers": int(far.sum()), "served_centers": int(served.sum()),
            "stragglers": straggling,
            "region_centers": int(near_far.sum()), "reach_normalised": reach,
            "max_distance_before_normalised": float(distances.max()),
            "mean_neighbours": system.mean_neighbours, "iterations": solve.iterations,
            "relative_residual": solve.relative_residual,
            "lipschitz_term": detail_fit.lipschitz_bound(centers32, weights32, sigma, kernel) - 1.0,
        }
        levels.append(CoarseLevel(centers32, weights32, sigma, kernel, record))
        field = residual_field(network_field, levels)
        # a projection path of length D from x stays in B(x, D): it can only change
        # where that ball meets the new level's support
        to_level = cKDTree(centers32).query(centers, k=1)[0]
        affected = np.flatnonzero(to_level < sigma + distances)
        moved = detail_fit.project_to_zero_set(field, centers[affected], tolerance=config.solver_tolerance,
                                               max_steps=config.projection_steps, step_bound=field.step_bound)
        distances[affected] = moved.distances
        record["reprojected"] = int(len(affected))
        record["max_distance_after_normalised"] = float(distances.max())
        record["far_after"] = int((distances > reach).sum())
    return CoarseLevels(levels, field, distances)
