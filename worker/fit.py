"""The fitting pipeline: mesh in, bundle out.

Stages, in order, each reported to an optional :class:`Reporter`: loading,
sampling, labelling, training, exporting, detail field (projection, matrix,
solve, pruning), quality report, writing. The bundle is written atomically at
the very end, so a failed or cancelled fit leaves nothing behind.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree

from lipsdf.service.core.bundle import (ENCODING_FLOAT32, ENCODING_QUANTISED, ONNX_GRADIENT, ONNX_INPUT, ONNX_VALUE,
                                        Bundle, encode_detail, quantise_weights, write_bundle)
from lipsdf.service.core.detail import DetailField
from lipsdf.service.core.engine import build_value_only_network
from lipsdf.service.core.fit_config import FitConfig
from lipsdf.service.core.mesh_input import NormalisedMesh, load_mesh
from lipsdf.service.core.multilevel import MultilevelDetail

from . import detail as detail_fit
from . import local_supports
from .coarse_levels import fit_coarse_levels, levels_detail
from .export import build_onnx, onnx_session, verify_export
from .muon import orthogonalisation_dtype
from .quality import mesh_closest_points, quality_report, signed_mesh_distance
from .sampling import (BOX_PADDING, balance_classes, blue_noise_centers, draw_training_points, sample_surface,
                       separating_surface_points, winding_inside)
from .train import evaluate_network, lambda_phase, resolve_device, train_network

# Share of the overall progress bar each stage takes (for the CPU default preset).
STAGE_WEIGHTS = {
    "loading": 0.01,
    "sampling": 0.01,
    "labelling": 0.01,
    "training": 0.62,
    "exporting": 0.03,
    "detail": 0.22,
    "quality": 0.08,
    "writing": 0.02,
}
STAGES = tuple(STAGE_WEIGHTS)

# Refinement adds no centre closer than this x the median spacing of the
# uniform centres to another: close pairs make A ill-conditioned. With the
# block-Jacobi preconditioner 0.5 costs no more CG iterations than 0.7 did and
# places its centres better (bunny, 150k + 2 x 25k: mean |F| 4.2e-5 vs 4.4e-5;
# without the preconditioner 0.5 had taken 4.6x the iterations).
REFINE_SEPARATION = 0.5
# kernel "auto": Wendland C2 up to this sigma / median spacing. Beyond it (an
# open mesh whose centres lie far from f = 0) its matrix was too ill-conditioned
# for CG (suzanne, 17-27 spacings: no convergence in 1900 preconditioned
# iterations) while the quadratic kernel's ripple is already small.
AUTO_WENDLAND_MAX_SPACINGS = 10.0
# Zero-set refinement: starts projected onto F = 0 per round (half near the
# surface, half anywhere in the box, like the quality report's own, which
# draws its own), the deviation from the mesh worth a centre (normalised), the
# separation of the new centres (x median spacing) and their cap (share of
# `centers`).
ZERO_SET_STARTS = 40_000
ZERO_SET_DEVIATION = 2e-4
ZERO_SET_SEPARATION = 0.5
ZERO_SET_MAX_SHARE = 0.05
# The slope round samples this many x its cap of fresh surface points (see _slope_round)...
SLOPE_CANDIDATES = 4
# ...places its anchors this many median centre spacings off the surface, on both sides...
SLOPE_OFFSET_SPACINGS = 1.0
# ...keeps a pair only where the mesh is at least this share of the offset from both anchors (not across a thin part)...
SLOPE_MIN_CLEARANCE = 0.8
# ...and places at most this share of `centers` pairs. It runs only on a field that is flat somewhere: where
# more than SLOPE_MIN_FLAT_SHARE of the samples have |grad F| below SLOPE_FLAT_GRADIENT (session 15, after the
# first solve of the `default` fits: suzanne 9.5%, the ogre 13.1%, beast 5.4%; the bunny 0.2%, spot 0.0%).
SLOPE_MAX_SHARE = 0.05
SLOPE_FLAT_GRADIENT = 0.3
SLOPE_MIN_FLAT_SHARE = 0.01
# Fresh surface candidates scored per centre a refinement round adds.
REFINE_CANDIDATES = 8
# Local supports: a zero-set point this far from the mesh restores the full support around it...
LOCAL_SUPPORT_STRAY = 1e-3
# ...in at most this many checks. Centres where |grad F| is below LOCAL_SUPPORT_FLAT keep it from the start:
# 83% of the ogre's strays lay next to such centres (21% of all).
LOCAL_SUPPORT_CHECKS = 2
LOCAL_SUPPORT_FLAT = 0.5
# Only centres at most this far from the zero set of f (+ coarse levels) shrink (normalised): off the surface
# the detail field cancels a centre's offset over its support, so over a shorter one F overestimates the
# distance closer to the surface (bunny, 200k box points: 0.085% overestimated with one sigma, 0.112% with
# every centre free to shrink, 0.087% with this limit).
LOCAL_SUPPORT_MAX_OFFSET = 3e-3
# Fresh separating surface samples on which a trained network's mean |f| decides whether a larger one is trained.
NETWORK_CHECK_SAMPLES = 20_000
# Rows per onnxruntime call in the worker: the activations of 4096 rows stay
# in cache (200k points with gradients: 1.18 s, against 1.90 s in 65536-row calls).
FIELD_CHUNK_POINTS = 4096
# Neighbour budget: a second pass only when the first exceeds the budget by more than this factor...
BUDGET_SLACK = 1.05
# ...and its spacing floor never below this many median spacings (where the refinement rounds added no centres
# the support spans fewer of them, and the interpolant ripples more between them): on the ogre 4 spacings left
# mean |F| as it was (3.0e-5) and cut K 771 -> 444, 3.5 gave no fewer neighbours (the coarse levels grew) and its
# zero set's p99 where meaningful 0.63e-3 -> 1.3e-3 (bench/results/fit.md, session 18).
BUDGET_MIN_SPACINGS = 4.0
# Relative residual of the solves between refinement rounds (the last one is
# solved to solver_tolerance): they only rank candidates, and at 1e-4 the
# weights' error moves |F| by ~1e-7, far below the ~1e-5 being ranked.
ROUND_TOLERANCE = 1e-4


class FitCancelled(RuntimeError):
    """The fit was stopped by its caller (job cancellation)."""


class FitError(ValueError):
    """The fit cannot proceed with this input and configuration."""


class Reporter:
    """Receives progress; subclass or pass callbacks. Overall progress never decreases."""

    def __init__(self, on_update: Callable[[str, float, float, str], None] | None = None,
                 should_stop: Callable[[], bool] | None = None,
                 pause_point: Callable[[], None] | None = None) -> None:
        self._on_update = on_update
        self._should_stop = should_stop
        self._pause_point = pause_point
        self.overall = 0.0
        self.stage = None

    def update(self, stage: str, fraction: float, message: str = "") -> None:
        """Report ``fraction`` (0..1) of ``stage`` done; raise FitCancelled if asked to stop."""
        done_before = sum(STAGE_WEIGHTS[s] for s in STAGES[: STAGES.index(stage)])
        self.overall = max(self.overall, min(1.0, done_before + STAGE_WEIGHTS[stage] * min(max(fraction, 0.0), 1.0)))
        self.stage = stage
        if self._on_update is not None:
            self._on_update(stage, fraction, self.overall, message)
        self.pause_point()
        if self._should_stop is not None and self._should_stop():
            raise FitCancelled("fit cancelled")

    def stopping(self) -> bool:
        return bool(self._should_stop and self._should_stop())

    def pause_point(self) -> None:
        """Where the fit may wait for its host's queries (:mod:`lipsdf.service.core.query_activity`)."""
        if self._pause_point is not None:
            self._pause_point()


class _PassReporter:
    """One pass of a stage that may run twice: its fractions map into [start, start + share] of the stage."""

    def __init__(self, inner: Reporter, start: float, share: float, label: str = "") -> None:
        self._inner, self._start, self._share, self._label = inner, start, share, label

    def update(self, stage: str, fraction: float, message: str = "") -> None:
        self._inner.update(stage, self._start + self._share * min(max(fraction, 0.0), 1.0), self._label + message)

    def stopping(self) -> bool:
        return self._inner.stopping()


@dataclass(frozen=True)
class FitResult:
    bundle: Bundle
    summary: dict
    network: "torch.nn.Module"  # the trained LipschitzSDF (CPU), the reference the ONNX graph was checked against


class _Timer:
    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self._stage = None
        self._started = 0.0

    def start(self, stage: str) -> None:
        self.stop()
        self._stage, self._started = stage, time.perf_counter()

    def stop(self) -> None:
        if self._stage is not None:
            self.seconds[self._stage] = self.seconds.get(self._stage, 0.0) + time.perf_counter() - self._started
            self._stage = None


def _round_network_weights(model: "torch.nn.Module", encoding: str) -> str:
    """Round the trained network's W to float16 where ``encoding`` asks for it; return the storage it gets.

    Rounded before the export and the detail field, so that everything after
    training (the export check, the projection, the solve, K, the quality
    report) is computed on the network the bundle stores. A weight beyond
    float16's range keeps the network in float32 (recorded in the manifest).
    """
    if encoding != "float16":
        return "float32"
    try:
        model.round_weights_to_float16()
    except ValueError:
        return "float32"
    return "float16"


def _onnx_field(session, value_session=None) -> detail_fit.FieldFunction:
    """f and grad f from an onnxruntime session, in chunks of FIELD_CHUNK_POINTS rows.

    The returned function also has ``.values(points) -> (n,)``, f alone, from
    ``value_session`` (the network without its gradient sweep, about half the
    work: :func:`lipsdf.service.core.engine.build_value_only_network`) when given.
    """
    def run(session, outputs, points):
        points = np.ascontiguousarray(points, dtype=np.float32)
        results = [np.empty(len(points)), np.empty((len(points), 3))][: len(outputs)]
        for start in range(0, len(points), FIELD_CHUNK_POINTS):
            chunk = session.run(outputs, {ONNX_INPUT: points[start : start + FIELD_CHUNK_POINTS]})
            results[0][start : start + FIELD_CHUNK_POINTS] = chunk[0][:, 0]
            if len(outputs) > 1:
                results[1][start : start + FIELD_CHUNK_POINTS] = chunk[1]
        return results

    def field(points: np.ndarray):
        values, gradients = run(session, [ONNX_VALUE, ONNX_GRADIENT], points)
        return values, gradients

    field.values = lambda points: run(value_session or session, [ONNX_VALUE], points)[0]
    return field


def _step_bound(detail, lipschitz_bound: float, under=None):
    """Lambda(points, radii): the service's rigorous bound on |grad F| over each ball (at most K).

    ``under``: the field ``detail`` is added to, when it is not the 1-Lipschitz
    network (f + coarse levels, with its own ``.step_bound``); K then counts
    only ``detail``'s part, so the cap is dropped.
    """
    inner = getattr(under, "step_bound", None)
    if inner is not None:
        return lambda points, radii: inner(points, radii) + detail.gradient_bound(points, radii)

    def bound(points: np.ndarray, radii: np.ndarray) -> np.ndarray:
        return np.minimum(1.0 + detail.gradient_bound(points, radii), lipschitz_bound)

    return bound


def _median_spacing(centers: np.ndarray) -> float:
    """Median distance from a centre to its nearest other centre, normalised."""
    distance, _ = cKDTree(centers).query(centers, k=2)
    return float(np.median(distance[:, 1]))


def _support_radius(spacing: float, distances: np.ndarray, config: FitConfig) -> tuple[float, str]:
    """sigma = support_scale x max projection distance, floored by the centre spacing.

    Where the network is already close to the surface, 1.1 x the distance can
    fall below the spacing of the centres; the supports would then not
    overlap and the corrected zero set would break into bumps between them.
    """
    from_distance = config.support_scale * float(distances.max())
    from_spacing = config.min_support_spacing * spacing
    if from_spacing > from_distance:
        return from_spacing, f"{config.min_support_spacing:.4g} x median centre spacing"
    rule = f"{config.support_scale} x max centre distance to f=0"
    if from_spacing > 0.0:
        # what set every centre's support: how few centres lie beyond the spacing floor's reach
        beyond = int((config.support_scale * np.asarray(distances) > from_spacing).sum())
        rule += (f", set by {beyond} of {len(distances)} centres beyond the reach of "
                 f"{config.min_support_spacing:.4g} x median centre spacing")
    return from_distance, rule


def _choose_kernel(spacing: float, sigma: float, config: FitConfig) -> tuple[str, str]:
    """The kernel to fit with, and why: ``config.kernel``, or for "auto" one chosen from sigma / median spacing."""
    if config.kernel != "auto":
        return config.kernel, "requested"
    ratio = sigma / spacing
    if ratio <= AUTO_WENDLAND_MAX_SPACINGS:
        return "wendland-c2", f"auto: sigma = {ratio:.1f} median spacings <= {AUTO_WENDLAND_MAX_SPACINGS:g}"
    return "quadratic", f"auto: sigma = {ratio:.1f} median spacings > {AUTO_WENDLAND_MAX_SPACINGS:g}"


def _distance_summary(distances: np.ndarray) -> dict:
    return {"mean": float(distances.mean()), "p50": float(np.median(distances)),
            "p99": float(np.quantile(distances, 0.99)), "p999": float(np.quantile(distances, 0.999)),
            "max": float(distances.max())}


def _threads(config: FitConfig) -> int:
    return config.threads or max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)


@dataclass(frozen=True)
class DetailFit:
    """The fitted detail field and the record of how it was fitted."""

    centers: np.ndarray  # (N, 3) float32, normalised
    weights: np.ndarray  # (N,) float32
    targets: np.ndarray  # (N,) float64: F at each stored centre as fitted (its target where it was placed: 0 on the mesh, the signed distance at anchors; plus the last F's change over the move to the grid)
    sigma: float  # normalised
    sigma_rule: str
    kernel: str  # the kernel used ("auto" resolved)
    kernel_rule: str  # why
    lipschitz_bound: float
    mean_neighbours: float
    projection: detail_fit.Projection
    solve: detail_fit.Solve
    pruning: dict | None
    thinned: dict | None  # centres dropped to respect the matrix memory cap, if any
    refinement: dict | None  # centres added where |F| was largest, per round, if any
    zero_set_refinement: dict | None  # centres added where F's zero set strayed from the mesh, if any
    slope_anchors: dict | None = None  # off-surface anchor pairs placed where F was flat across the surface, if any
    total_iterations: int = 0  # CG iterations of every solve (rounds, final, pruning)
    coarse_levels: list = field(default_factory=list)  # CoarseLevel, coarse first, under the finest level
    fine_distances: np.ndarray | None = None  # the placed centres' distances to the zero set of f + coarse levels
    # the finest level's support classes, largest radius first: (sigma, count, mean neighbours, own K - 1 term);
    # their counts split centers/weights/targets in order. One class of radius sigma without local supports.
    fine_classes: list = field(default_factory=list)
    local_supports: dict | None = None  # how the classes were chosen and solved, if they were tried
    neighbour_budget: dict | None = None  # the first pass's neighbours and the pass kept, under a neighbour budget
    placed_centers: np.ndarray | None = None  # (M, 3) the uniform centres as placed, before thinning and refinement
    center_bits: int | None = None  # bits of the quantised grid the finest level's centres keep (None: float32)

    @property
    def lipschitz_bound_fine(self) -> float:
        return self.lipschitz_bound - sum(level.record["lipschitz_term"] for level in self.coarse_levels)

    def fine_parts(self) -> list[tuple[np.ndarray, np.ndarray, float, str]]:
        """The finest level's classes as (centers, weights, sigma, kernel), largest radius first."""
        if not self.fine_classes:
            return [(self.centers, self.weights, self.sigma, self.kernel)]
        bounds = np.cumsum([0] + [count for _, count, _, _ in self.fine_classes])
        return [(self.centers[a:b], self.weights[a:b], sigma, self.kernel)
                for (sigma, _, _, _), a, b in zip(self.fine_classes, bounds[:-1], bounds[1:])]

    def detail(self) -> MultilevelDetail:
        """Every level as the service evaluates it (float32 arrays), coarse first."""
        return levels_detail(self.coarse_levels, self.fine_parts())


def _within_support_rule(network_field: detail_fit.FieldFunction, points: np.ndarray, max_distance: float,
                         config: FitConfig) -> np.ndarray:
    """Which new centres converge onto f = 0 within ``max_distance``.

    sigma was set from the uniform centres' distances to f = 0: a new centre
    farther than that would need a larger support, so it is left out.
    """
    moved = detail_fit.project_to_zero_set(network_field, points, tolerance=config.solver_tolerance,
                                           max_steps=config.projection_steps,
                                           step_bound=getattr(network_field, "step_bound", None))
    return moved.converged & (moved.distances <= max_distance)


def _refinement_round(mesh: NormalisedMesh, network_field: detail_fit.FieldFunction, centers: np.ndarray,
                      weights: np.ndarray, sigma: float, kernel: str, config: FitConfig, region, separation: float,
                      count: int, max_distance: float, rng: np.random.Generator):
    """New centres where |F| of the current field is largest on fresh surface samples.

    Returns
    -------
    added : (k, 3) float64
      New centres, k <= count.
    network_at_added : (k,) float64
      f at them (the right-hand side of their rows).
    targets : None
      Every new centre lies on the mesh (F pinned to 0).
    record : dict
      ``centers``, ``mean_abs_F_normalised`` (over all candidates: an estimate
      of the current field's mean |F| on the surface), ``min_abs_F_normalised``
      (of the chosen) and ``dropped_far_from_zero_set``.
    """
    detail = DetailField(centers.astype(np.float32), weights.astype(np.float32), sigma, kernel)
    candidates = blue_noise_centers(mesh.trimesh, REFINE_CANDIDATES * count, rng, region=region,
                                    oversampling=1 if region is None else 4)
    values = network_field.values(candidates)
    errors = np.abs(values + detail.evaluate(candidates.astype(np.float32)))
    chosen = detail_fit.select_refinement(candidates, errors, centers, separation, count)
    near = _within_support_rule(network_field, candidates[chosen], max_distance, config)
    chosen = chosen[near]
    return candidates[chosen], values[chosen], None, {
        "centers": int(len(chosen)),
        "mean_abs_F_normalised": float(errors.mean()),
        "min_abs_F_normalised": float(errors[chosen].min()) if len(chosen) else None,
        "dropped_far_from_zero_set": int((~near).sum()),
    }


def _zero_set_points(mesh: NormalisedMesh, network_field: detail_fit.FieldFunction, detail, bound: float,
                     config: FitConfig, rng: np.random.Generator):
    """Points of F's zero set (F = network_field + detail), found by projecting ZERO_SET_STARTS starts onto it.

    Half the starts lie near the surface, half anywhere in the box (those find
    spurious components away from it).

    Returns
    -------
    points : (k, 3) float64
      Where the converged projections landed.
    deviation : (k,) float64
      Their distance to the mesh.
    closest : (k, 3) float64
      The mesh points nearest to them.
    """
    half = ZERO_SET_STARTS // 2
    starts = np.concatenate([
        sample_surface(mesh.trimesh, half, rng) + rng.normal(0.0, config.surface_noise, size=(half, 3)),
        rng.uniform(-1.0 - BOX_PADDING, 1.0 + BOX_PADDING, size=(ZERO_SET_STARTS - half, 3))])
    landed = detail_fit.project_to_zero_set(detail_fit.plus_detail(network_field, detail), starts,
                                            tolerance=config.solver_tolerance, max_steps=120,
                                            step_bound=_step_bound(detail, bound, under=network_field))
    points = landed.points[landed.converged]
    deviation, closest = mesh_closest_points(mesh.trimesh, points)
    return points, deviation, closest


def _zero_set_round(mesh: NormalisedMesh, network_field: detail_fit.FieldFunction, centers: np.ndarray,
                    weights: np.ndarray, sigma: float, kernel: str, config: FitConfig, region, separation: float,
                    count: int, max_distance: float, rng: np.random.Generator):
    """New centres at the mesh points nearest to where F's zero set lies farther than ZERO_SET_DEVIATION.

    Points are projected onto F = 0 with the service's safe steps; where one
    lands away from the mesh (a sharp edge the field rounds, a bubble), the
    mesh point closest to it becomes a centre, so F = 0 is enforced there.
    With ``config.zero_set_anchors`` the stray point itself becomes a centre
    too (an *anchor*), pinned to the mesh's exact signed distance there: a
    surface centre alone cannot lift a spurious zero inside a thin part whose
    two sides are both pinned to 0, an anchor between them can. Anchors keep
    ``separation`` from every centre, so the system stays well conditioned.

    Returns
    -------
    added : (k, 3) float64
    network_at_added : (k,) float64
      The right-hand side's ``f - target`` at them.
    targets : (k,) float64 or None
      The value F is pinned to at each (0 on the mesh, the signed distance
      at anchors); None when every centre lies on the mesh.
    record : dict
      ``centers``, ``anchors``, ``max_deviation_normalised`` and
      ``dropped_far_from_zero_set``.
    """
    c32, w32 = centers.astype(np.float32), weights.astype(np.float32)
    detail = DetailField(c32, w32, sigma, kernel)
    bound = detail_fit.lipschitz_bound(c32, w32, sigma, kernel)
    stray, deviation, closest = _zero_set_points(mesh, network_field, detail, bound, config, rng)
    if region is not None:
        inside = np.all((closest >= region[0]) & (closest <= region[1]), axis=1)
        stray, deviation, closest = stray[inside], deviation[inside], closest[inside]
    chosen = detail_fit.select_refinement(closest, deviation, centers, separation, count)
    chosen = chosen[deviation[chosen] > ZERO_SET_DEVIATION]
    near = _within_support_rule(network_field, closest[chosen], max_distance, config)
    added = closest[chosen][near]
    values = network_field.values(added)
    targets = None
    anchors = np.zeros((0, 3))
    if config.zero_set_anchors and len(added):
        candidates = stray[chosen][near]
        picked = detail_fit.select_refinement(candidates, deviation[chosen][near], np.concatenate([centers, added]),
                                              separation, count)
        anchors = candidates[picked]
        anchor_targets = signed_mesh_distance(mesh.trimesh, anchors)
        targets = np.concatenate([np.zeros(len(added)), anchor_targets])
        values = np.concatenate([values, network_field.values(anchors) - anchor_targets])
        added = np.concatenate([added, anchors])
    return added, values, targets, {
        "centers": int(len(added)),
        "anchors": int(len(anchors)),
        "max_deviation_normalised": float(deviation.max()) if len(deviation) else None,
        "dropped_far_from_zero_set": int((~near).sum()),
    }


def _slope_round(mesh: NormalisedMesh, network_field: detail_fit.FieldFunction, centers: np.ndarray,
                 weights: np.ndarray, sigma: float, kernel: str, config: FitConfig, region, separation: float,
                 count: int, offset: float, rng: np.random.Generator):
    """Pairs of off-surface anchors where F is flat across the surface: |grad F| < ``config.slope_anchors``.

    Surface centres pin only F = 0. Where the network's zero set lies far
    from the mesh, the detail field that moves it there also cancels the
    network's slope (on suzanne 10% of the surface has |grad F| < 0.3, the
    detail's gradient opposite the network's), and a flat F passes for an
    accurate one: |F| is small, the distance to its zero set is not. At the
    flattest of fresh surface samples, two anchors at ``+-offset`` along the
    face normal are pinned to the mesh's exact signed distance (off-surface
    constraints, as in Carr et al. 2001's RBF surfaces), so F climbs at the
    true distance's rate across the surface there. A pair is kept only where
    the winding number puts its anchors on opposite sides and the mesh is at
    least SLOPE_MIN_CLEARANCE x ``offset`` from both (not across a thin part
    or near a hole's rim).

    The round is skipped (nothing added) on a field flat nowhere: where fewer
    than SLOPE_MIN_FLAT_SHARE of the samples have |grad F| below
    SLOPE_FLAT_GRADIENT.

    Returns
    -------
    added : (k, 3) float64
      The anchors (k even: pairs).
    network_at_added : (k,) float64
      ``f - target`` at them.
    targets : (k,) float64
      The exact signed distance at each.
    record : dict
      ``centers``, ``flat_share`` (of the candidates, below ``config.slope_anchors``), ``flattest_share``
      (below SLOPE_FLAT_GRADIENT), ``clear_pairs``, ``skipped`` (why, when it is) and
      ``dropped_far_from_zero_set`` (0: anchors need no projection).
    """
    c32, w32 = centers.astype(np.float32), weights.astype(np.float32)
    detail = DetailField(c32, w32, sigma, kernel)
    points, faces = trimesh.sample.sample_surface(mesh.trimesh, SLOPE_CANDIDATES * count, seed=rng)
    points = np.asarray(points, dtype=np.float64)
    normals = np.asarray(mesh.trimesh.face_normals[faces], dtype=np.float64)
    if region is not None:
        inside = np.all((points >= region[0]) & (points <= region[1]), axis=1)
        points, normals = points[inside], normals[inside]
    gradients = network_field(points)[1] + detail.evaluate(points.astype(np.float32), gradient=True)[1]
    slope = np.linalg.norm(gradients, axis=1)
    flattest_share = float((slope < SLOPE_FLAT_GRADIENT).mean()) if len(slope) else 0.0
    if flattest_share < SLOPE_MIN_FLAT_SHARE:
        return np.zeros((0, 3)), np.zeros(0), np.zeros(0), {
            "centers": 0, "flat_share": float((slope < config.slope_anchors).mean()) if len(slope) else 0.0,
            "flattest_share": flattest_share, "clear_pairs": 0,
            "skipped": f"{flattest_share:.2%} of the surface has |grad F| < {SLOPE_FLAT_GRADIENT} "
                       f"(< {SLOPE_MIN_FLAT_SHARE:.0%}): not flat anywhere",
            "dropped_far_from_zero_set": 0}
    flat = np.flatnonzero(slope < config.slope_anchors)
    outer = points[flat] + offset * normals[flat]
    inner = points[flat] - offset * normals[flat]
    outer_target = signed_mesh_distance(mesh.trimesh, outer)
    inner_target = signed_mesh_distance(mesh.trimesh, inner)
    # the face normal may point inward on a mesh with flipped faces: the sides are the winding number's
    kept = np.flatnonzero((np.sign(outer_target) == -np.sign(inner_target))
                          & (np.minimum(np.abs(outer_target), np.abs(inner_target)) >= SLOPE_MIN_CLEARANCE * offset))
    # flattest first; the outer anchors keep ``separation`` from the centres and from each other (the inner ones
    # mirror them)
    chosen = kept[detail_fit.select_refinement(outer[kept], config.slope_anchors - slope[flat][kept], centers,
                                               separation, count)]
    added = np.concatenate([outer[chosen], inner[chosen]])
    targets = np.concatenate([outer_target[chosen], inner_target[chosen]])
    return added, network_field.values(added) - targets, targets, {
        "centers": int(len(added)),
        "flat_share": float(len(flat) / max(len(points), 1)),
        "flattest_share": flattest_share,
        "clear_pairs": int(len(kept)),
        "dropped_far_from_zero_set": 0,
    }


def _class_detail(centers: np.ndarray, weights: np.ndarray, plan: local_supports.SupportClasses, kernel: str):
    """The support classes as one MultilevelDetail (float32, largest radius first) and their joint K."""
    order = np.argsort(plan.classes, kind="stable")
    c32, w32, classes = centers[order].astype(np.float32), weights[order].astype(np.float32), plan.classes[order]
    parts = [(c32[classes == number], w32[classes == number], class_sigma, kernel)
             for number, class_sigma in enumerate(plan.sigmas)]
    return levels_detail([], parts), 1.0 + local_supports.joint_lipschitz_term(c32, w32, classes, plan.sigmas, kernel)


def _local_supports(mesh: NormalisedMesh, network_field: detail_fit.FieldFunction, centers: np.ndarray,
                    network_at_centers: np.ndarray, weights: np.ndarray, sigma: float, kernel: str,
                    config: FitConfig, distances: np.ndarray, keep_full: np.ndarray, rng: np.random.Generator,
                    reporter: Reporter):
    """The finest level in support classes (:mod:`local_supports`), solved and checked on F's zero set.

    Smaller supports can leave a spurious zero of F where a wider one had
    lifted it (measured on the ogre: zero set p99 9.7e-4 -> 5.5e-3, the strays
    next to the most shrunk classes, where F is flat). Centres where the
    one-sigma field's gradient is below LOCAL_SUPPORT_FLAT keep sigma, and
    after each solve F's zero set is searched as the zero-set rounds search
    it: centres within sigma of a
    point farther than LOCAL_SUPPORT_STRAY from the mesh whose projection onto
    the one-sigma field's zero set lands near the mesh (a stray the shrinking
    made, not one both fields share) take the full radius again, and the
    system is solved again, up to LOCAL_SUPPORT_CHECKS times.

    Returns
    -------
    (plan, system, solve) or None
      None when no centre's support shrinks or the solve does not converge
      (the one-sigma solve is then kept, and the record says why).
    record : dict
    """
    c32, w32 = centers.astype(np.float32), weights.astype(np.float32)
    one_sigma = DetailField(c32, w32, sigma, kernel)
    one_sigma_bound = detail_fit.lipschitz_bound(c32, w32, sigma, kernel)
    # where F is flat (an open mesh's ambiguous parts) its zero set moves far for a small change of F
    gradient = network_field(c32)[1] + one_sigma.evaluate(c32, gradient=True)[1]
    flat = np.linalg.norm(gradient, axis=1) < LOCAL_SUPPORT_FLAT
    full = np.asarray(keep_full, dtype=bool) | flat
    checks, iterations = [], 0
    for check in range(LOCAL_SUPPORT_CHECKS + 1):
        plan = local_supports.support_classes(centers, sigma, kernel, config.fine_neighbours, distances,
                                              config.support_scale, keep_full=full,
                                              max_offset=LOCAL_SUPPORT_MAX_OFFSET)
        record = plan.record | {"checks": checks, "flat": int(flat.sum())}
        if plan.sigmas == [sigma]:
            return None, record
        system = local_supports.LocalSupportSystem(centers, plan, kernel)
        try:
            solve = system.solve(-network_at_centers, tolerance=config.solver_tolerance, initial=weights,
                                 on_iteration=lambda f, m: reporter.update("detail", 0.92 + 0.03 * f, m))
        except detail_fit.SolverError as error:
            return None, record | {"kept_one_sigma": f"{error}: the one-sigma solve is kept"}
        iterations += solve.iterations
        record |= {"method": "BiCGSTAB", "iterations": solve.iterations, "total_iterations": iterations,
                   "relative_residual": solve.relative_residual}
        if check == LOCAL_SUPPORT_CHECKS:
            break
        detail, bound = _class_detail(centers, solve.weights, plan, kernel)
        points, deviation, _ = _zero_set_points(mesh, network_field, detail, bound, config, rng)
        far = deviation > LOCAL_SUPPORT_STRAY
        # only the strays the one-sigma field does not share: projected onto its zero set, they land near the mesh
        # (|F| alone cannot tell: where the field is flat, a small |F| can lie far from its zero set)
        stray = np.zeros((0, 3))
        if far.any():
            landed = detail_fit.project_to_zero_set(detail_fit.plus_detail(network_field, one_sigma), points[far],
                                                    tolerance=config.solver_tolerance, max_steps=120,
                                                    step_bound=_step_bound(one_sigma, one_sigma_bound,
                                                                           under=network_field))
            one_sigma_deviation = mesh_closest_points(mesh.trimesh, landed.points)[0]
            stray = points[far][landed.converged & (one_sigma_deviation <= LOCAL_SUPPORT_STRAY)]
        near = np.zeros(len(centers), dtype=bool)
        if len(stray):
            near[np.concatenate(cKDTree(centers).query_ball_point(stray, sigma)).astype(np.int64)] = True
        restored = near & ~full & (plan.classes > 0)
        checks.append({"zero_set_points": int(len(points)), "stray_points": int(far.sum()),
                       "not_in_one_sigma_field": int(len(stray)), "restored_full_support": int(restored.sum())})
        if not restored.any():
            break
        full |= restored
        weights = solve.weights
    return (plan, system, solve), record


def fit_detail_field(mesh: NormalisedMesh, network_field: detail_fit.FieldFunction, config: FitConfig,
                     rng: np.random.Generator, reporter: Reporter) -> DetailFit:
    """Place centres, project them onto f's zero set, choose sigma, solve (and prune) the weights, bound K.

    With ``config.neighbour_budget``, a finest level whose centres hold more
    neighbours than that (the refinement rounds add centres under a support
    sized for the uniform ones) is fitted again with the spacing floor scaled
    by sqrt(budget / neighbours), down to ``BUDGET_MIN_SPACINGS``: a query
    near the surface then sums about that many terms. The second pass keeps
    every rule of the first (the distance rule, coarse levels for the centres
    its smaller support cannot reach) and reuses its uniform centres and their
    projection onto f's zero set.

    Parameters
    ----------
    network_field : callable
      f and grad f of the exported network: (n, 3) float32 -> ((n,), (n, 3)).

    Raises
    ------
    FitError
      The region box holds no surface, or pruning removes every centre.
    detail.SolverError
      Conjugate gradients did not converge.
    """
    budget = config.neighbour_budget
    # under a budget the stage may run twice: each pass reports half of it, so its fraction never goes back
    first = _fit_detail_pass(mesh, network_field, config, rng,
                             _PassReporter(reporter, 0.0, 0.5) if budget > 0.0 else reporter)
    if budget <= 0.0 or first.fine_classes or first.mean_neighbours <= budget * BUDGET_SLACK:
        return first
    spacings = max(BUDGET_MIN_SPACINGS, config.min_support_spacing * math.sqrt(budget / first.mean_neighbours))
    record = {"budget": budget, "first_pass": {
        "mean_neighbours": first.mean_neighbours, "sigma_normalised": first.sigma, "centres": int(len(first.weights)),
        "coarse_levels": len(first.coarse_levels), "min_support_spacing": config.min_support_spacing}}
    set_by_distance = first.sigma <= config.support_scale * float(first.fine_distances.max())
    if spacings >= config.min_support_spacing or set_by_distance:
        record["kept"] = "first pass: its sigma is not set by the spacing floor, or the floor is at its minimum"
        return dataclasses.replace(first, neighbour_budget=record)
    reporter.update("detail", 0.5, f"{first.mean_neighbours:.0f} neighbours a centre over the budget {budget:g}: "
                                   f"fitting again at {spacings:.2f} spacings")
    # the uniform centres and their projection onto f's zero set do not depend on the support: reused
    second = _fit_detail_pass(mesh, network_field, config.replace(min_support_spacing=spacings), rng,
                              _PassReporter(reporter, 0.5, 0.5, "second pass: "),
                              placed=(first.placed_centers, first.projection))
    record["kept"] = "second pass"
    record["min_support_spacing"] = spacings
    return dataclasses.replace(second, neighbour_budget=record)


def _fit_detail_pass(mesh: NormalisedMesh, network_field: detail_fit.FieldFunction, config: FitConfig,
                     rng: np.random.Generator, reporter: Reporter,
                     placed: tuple[np.ndarray, detail_fit.Projection] | None = None) -> DetailFit:
    """One pass of :func:`fit_detail_field` (same parameters and errors), under ``config`` as it is.

    ``placed``: the uniform centres and their projection onto f's zero set from an earlier pass (they do not
    depend on the support), reused instead of placed and projected again.
    """
    tm = mesh.trimesh
    region = None
    if config.region_box is not None:
        box = np.asarray(config.region_box, dtype=np.float64)
        region = ((box[:3] - mesh.center) / mesh.scale, (box[3:] - mesh.center) / mesh.scale)
    refining = config.refine_rounds > 0 and config.refine_fraction > 0.0
    if placed is None:
        uniform_count = int(round(config.centers * (1.0 - config.refine_fraction))) if refining else config.centers
        reporter.update("detail", 0.0, f"placing {uniform_count} centres")
        centers = blue_noise_centers(tm, uniform_count, rng, region=region,
                                     oversampling=4 if config.blue_noise else 1)
        if len(centers) < 2:
            raise FitError("the region box holds (almost) no surface: no detail centres could be placed")
        projection = detail_fit.project_to_zero_set(
            network_field, centers, tolerance=config.solver_tolerance, max_steps=config.projection_steps,
            on_step=lambda fraction, message: reporter.update("detail", 0.2 * fraction, f"projection: {message}"))
    else:
        centers, projection = placed
    spacing = _median_spacing(centers)
    # centres too far from f's zero set for the finest support get coarse levels first; the finest
    # level is then fitted on the residual field they leave, f + d_coarse
    coarse = fit_coarse_levels(tm, network_field, centers, projection.distances, spacing, config, _choose_kernel,
                               progress=lambda message: reporter.update("detail", 0.2, message))
    network_field = coarse.field
    distances = coarse.distances
    sigma, sigma_rule = _support_radius(spacing, distances, config)
    kernel, kernel_rule = _choose_kernel(spacing, sigma, config)
    max_distance = float(distances.max())
    thinned = None
    placed_entries = detail_fit.estimate_matrix_entries(centers, sigma, rng)
    # A's non-zeros grow with the square of the centre count at fixed sigma: the most centres that fit the cap
    memory_max = max(2, int(len(centers) * np.sqrt(config.max_matrix_entries / max(placed_entries, 1.0))))
    planned_count = config.centers * (config.refine_cap if refining and config.refine_target > 0.0 else 1.0)
    if refining and planned_count > memory_max:
        # the budget binds: fewer centres where they are least needed. Uniform centres
        # are thinned to leave the refinement its share; the rounds, which place
        # centres where |F| is largest, then stop at the budget
        keep = min(len(centers), max(2, int(memory_max * (1.0 - config.refine_fraction))))
    else:
        keep = min(len(centers), memory_max)
    placed_centers, placed_distances = centers, distances
    if keep < len(centers) or planned_count > memory_max:
        chosen = np.sort(rng.choice(len(centers), size=keep, replace=False))
        thinned = {"placed": int(len(centers)), "kept": keep, "max_centers": memory_max,
                   "planned_centers": int(planned_count),
                   "estimated_entries": placed_entries * (planned_count / max(len(centers), 1)) ** 2,
                   "reason": f"sigma {sigma:.3g} with {int(planned_count)} centres would give about "
                             f"{placed_entries * (planned_count / max(len(centers), 1)) ** 2:.3g} matrix entries "
                             f"(cap max_matrix_entries = {config.max_matrix_entries}): at most {memory_max} centres, "
                             f"{int(planned_count) - memory_max} fewer than planned, uniform ones first"}
        centers = centers[chosen]
    network_at_centers = network_field.values(centers)
    # the value F is pinned to at each centre: 0 on the mesh, the exact signed distance at zero-set anchors
    targets = np.zeros(len(centers))
    reporter.update("detail", 0.25, f"sparse matrix, sigma {sigma:.4g}")

    rounds = config.refine_rounds if refining else 0
    per_round = max(1, int(round((config.centers - len(centers)) / rounds))) if rounds else 0
    targeting = rounds > 0 and config.refine_target > 0.0
    cap = min(int(round(config.refine_cap * config.centers)) if targeting else config.centers, memory_max)
    extra_rounds = max(0, math.ceil((cap - config.centers) / per_round)) if targeting else 0
    zero_set_rounds = config.zero_set_rounds
    planned = rounds + extra_rounds + zero_set_rounds + (1 if config.slope_anchors > 0.0 else 0)
    # A round's solve only scores the field to place the next centres, so it
    # stops at a looser residual (at 300k centres 117 instead of 315 CG
    # iterations); the last system is then solved to solver_tolerance.
    round_tolerance = max(config.solver_tolerance, ROUND_TOLERANCE) if planned else config.solver_tolerance
    system = solve = None
    total_iterations = 0

    # the zero-set rounds' centres and anchors are interpolated exactly: each exists to pin F at one point where
    # its zero set strayed, the one constraint a regularised solve would loosen
    exact_from = None

    def regularisation() -> np.ndarray:
        shift = np.full(len(centers), float(config.solver_regularisation))
        if exact_from is not None:
            shift[exact_from:] = 0.0
        return shift

    def solve_for(tolerance: float, initial: np.ndarray | None, start: float, share: float) -> None:
        nonlocal system, solve, total_iterations
        system = detail_fit.RbfSystem(centers, sigma, kernel, regularisation())
        solve = system.solve(-network_at_centers, tolerance=tolerance, initial=initial,
                             on_iteration=lambda f, m: reporter.update("detail", start + share * f, m))
        total_iterations += solve.iterations

    def progress(number: int) -> tuple[float, float]:
        return 0.3 + 0.55 * (number + 1) / (planned + 1), 0.55 / (planned + 1)

    solve_for(round_tolerance, None, 0.3, 0.55 / (planned + 1))
    done = 0

    def add_rounds(propose, count: int, record: dict, *, keep_going=None, limit: int | None = None) -> dict:
        """Rounds of ``propose(centers, weights) -> (added, f - target at added, targets, round record)``, re-solving after each.

        ``count`` rounds; then, with ``keep_going(round record) -> bool``, more
        while it says so and the centres stay within ``limit``.
        """
        nonlocal centers, network_at_centers, targets, done
        number = 0
        while True:
            extra = number >= count
            if extra and (keep_going is None or len(centers) >= limit):
                if keep_going is not None:
                    record["stopped"] = f"centre cap {limit} reached"
                break
            start, share = progress(done)
            reporter.update("detail", start, f"{record['kind']} {number + 1}")
            added, added_values, added_targets, round_record = propose(centers, solve.weights)
            if added_targets is None:
                added_targets = np.zeros(len(added))
            record["dropped_far_from_zero_set"] += round_record.pop("dropped_far_from_zero_set")
            if extra and not keep_going(round_record):
                record["stopped"] = "target met"
                record["final_estimate"] = round_record
                break
            if limit is not None and len(centers) + len(added) > limit:
                room = limit - len(centers)
                added, added_values, added_targets = added[:room], added_values[:room], added_targets[:room]
                round_record["centers"] = int(len(added))
            record["added"].append(round_record)
            if len(added) == 0:
                break
            centers = np.concatenate([centers, added])
            network_at_centers = np.concatenate([network_at_centers, added_values])
            targets = np.concatenate([targets, added_targets])
            solve_for(round_tolerance, np.concatenate([solve.weights, np.zeros(len(added))]), start, share)
            round_record["iterations"] = solve.iterations
            number += 1
            done += 1
        return record

    slope = None
    if config.slope_anchors > 0.0:
        offset = SLOPE_OFFSET_SPACINGS * spacing
        separation = ZERO_SET_SEPARATION * spacing
        slope_rng = rng.spawn(1)[0]
        slope = add_rounds(
            # its own generator, spawned: where it is skipped, the fit draws exactly what it would without it
            lambda c, w: _slope_round(mesh, network_field, c, w, sigma, kernel, config, region, separation,
                                      max(1, int(SLOPE_MAX_SHARE * config.centers)), offset, slope_rng),
            1,
            {"kind": "slope anchors", "rounds": 1, "added": [], "dropped_far_from_zero_set": 0,
             "below_gradient": config.slope_anchors, "offset_normalised": offset},
            limit=max(memory_max, len(centers)))
    refinement = None
    if rounds:
        separation = REFINE_SEPARATION * spacing
        refinement = add_rounds(
            lambda c, w: _refinement_round(mesh, network_field, c, w, sigma, kernel, config, region, separation,
                                           per_round, max_distance, rng),
            rounds,
            {"kind": "refinement", "rounds": rounds, "uniform_centers": int(len(centers)), "added": [],
             "dropped_far_from_zero_set": 0, "separation_normalised": separation,
             "target_mean_abs_F_normalised": config.refine_target if targeting else None,
             "max_centers": cap if targeting else None},
            keep_going=(lambda record: record["mean_abs_F_normalised"] > config.refine_target) if targeting else None,
            limit=cap)
    zero_set = None
    before_zero_set = exact_from = len(centers)
    if zero_set_rounds:
        separation = ZERO_SET_SEPARATION * spacing
        share_cap = max(1, int(ZERO_SET_MAX_SHARE * config.centers))
        zero_set = add_rounds(
            lambda c, w: _zero_set_round(mesh, network_field, c, w, sigma, kernel, config, region, separation,
                                         share_cap, max_distance, rng),
            zero_set_rounds,
            {"kind": "zero-set refinement", "rounds": zero_set_rounds, "added": [],
             "dropped_far_from_zero_set": 0, "deviation_normalised": ZERO_SET_DEVIATION,
             "separation_normalised": separation},
            limit=max(memory_max, len(centers)))
    neighbours = system.mean_neighbours
    quantised = config.detail_encoding == ENCODING_QUANTISED
    center_bits = None
    if quantised:
        # The final system is solved at the centres the bundle stores, up to half a grid step a coordinate from
        # where they were placed. Pinning F itself to its target at the stored point would ask d for f's whole
        # slope across that offset (11% of spot's mean |F| at 16 bits, more on coarser grids); instead each centre
        # carries what d took where it was placed plus the last solve's own change of d over the move, so the
        # final d is the last solve's d, sampled where the bundle stores it.
        center_bits = detail_fit.center_grid_bits(config.center_bits, spacing)
        stored = detail_fit.stored_centers(centers, center_bits)
        distinct = detail_fit.first_of_equal_rows(stored)
        if not distinct.all():
            before_zero_set = int(distinct[:before_zero_set].sum())
            exact_from = int(distinct[:exact_from].sum())
        placed_detail = DetailField(centers, solve.weights, sigma, kernel)
        stored = stored[distinct]
        moved = placed_detail.evaluate(stored) - placed_detail.evaluate(centers[distinct])
        network_at_centers = network_at_centers[distinct] - moved
        # F at each stored centre as fitted: its target plus the last solve's change of F over the move
        targets = network_field.values(stored) - network_at_centers
        centers = stored
        system = detail_fit.RbfSystem(centers, sigma, kernel, regularisation())
        if not distinct.all():
            solve = dataclasses.replace(solve, weights=solve.weights[distinct])
    if round_tolerance > config.solver_tolerance or quantised:
        reporter.update("detail", 0.85, f"final solve, {len(centers)} centres")
        solve = system.solve(-network_at_centers, tolerance=config.solver_tolerance, initial=solve.weights,
                             on_iteration=lambda f, m: reporter.update("detail", 0.85 + 0.05 * f, m))
        total_iterations += solve.iterations
    weights = solve.weights
    # the zero-set rounds' centres and anchors lift spurious zeros across thin parts: they keep the full support
    from_zero_set = np.arange(len(centers)) >= before_zero_set
    pruning = None
    if config.prune > 0.0:
        keep = detail_fit.prune_mask(centers, weights, sigma, config.prune)
        if keep.sum() < 2:
            raise FitError(f"pruning threshold {config.prune} removes (almost) every centre")
        centers, network_at_centers, targets = centers[keep], network_at_centers[keep], targets[keep]
        from_zero_set = from_zero_set[keep]
        reporter.update("detail", 0.9, f"re-solving with {len(centers)} centres")
        pruned = detail_fit.RbfSystem(centers, sigma, kernel,
                                      np.where(from_zero_set, 0.0, float(config.solver_regularisation)))
        resolve = pruned.solve(-network_at_centers, tolerance=config.solver_tolerance, initial=weights[keep],
                               on_iteration=lambda f, m: reporter.update("detail", 0.9 + 0.05 * f, m))
        pruned_neighbours = pruned.mean_neighbours
        total_iterations += resolve.iterations
        pruning = {"threshold": config.prune, "kept": int(keep.sum()), "dropped": int((~keep).sum()),
                   "iterations": resolve.iterations, "relative_residual": resolve.relative_residual,
                   "mean_neighbours": pruned_neighbours}
        weights = resolve.weights
    fine_classes, supports_record = [], None
    if config.fine_neighbours > 0.0:
        reporter.update("detail", 0.92, "local supports")
        local, supports_record = _local_supports(
            mesh, network_field, centers, network_at_centers, weights, sigma, kernel, config,
            local_supports.distances_of(centers, placed_centers, placed_distances), from_zero_set, rng, reporter)
        if local is not None:
            plan, local_system, local_solve = local
            total_iterations += supports_record["total_iterations"]
            supports_record["mean_neighbours_one_sigma"] = neighbours
            order = np.argsort(plan.classes, kind="stable")
            centers, network_at_centers, targets = centers[order], network_at_centers[order], targets[order]
            weights, solve, neighbours = local_solve.weights[order], local_solve, local_system.mean_neighbours
            column_counts = np.bincount(local_system.matrix.indices, minlength=len(centers))
            class_of_row = plan.classes[local_system.order]
            fine_classes = [(class_sigma, int((plan.classes == number).sum()),
                             float(column_counts[class_of_row == number].mean() - 1.0), 0.0)
                            for number, class_sigma in enumerate(plan.sigmas)]
    reporter.update("detail", 0.95, "Lipschitz bound")
    # Bound the field the service evaluates: the stored (float32 or quantised) one.
    centers32 = centers.astype(np.float32)
    class_counts = [count for _, count, _, _ in fine_classes] or [len(weights)]
    weights32 = quantise_weights(weights, class_counts) if quantised else weights.astype(np.float32)
    if fine_classes:
        classes = np.repeat(np.arange(len(fine_classes)), class_counts)
        sigmas = [class_sigma for class_sigma, _, _, _ in fine_classes]
        bound = 1.0 + local_supports.joint_lipschitz_term(centers32, weights32, classes, sigmas, kernel)
        fine_classes = [(class_sigma, count, mean, detail_fit.lipschitz_bound(
                            centers32[classes == number], weights32[classes == number], class_sigma, kernel) - 1.0)
                        for number, (class_sigma, count, mean, _) in enumerate(fine_classes)]
        supports_record["lipschitz_term_joint"] = bound - 1.0
    else:
        bound = detail_fit.lipschitz_bound(centers32, weights32, sigma, kernel)
    bound += sum(level.record["lipschitz_term"] for level in coarse.levels)

    return DetailFit(centers=centers32, weights=weights32, targets=targets, sigma=sigma, sigma_rule=sigma_rule,
                     kernel=kernel,
                     kernel_rule=kernel_rule,
                     lipschitz_bound=bound, mean_neighbours=neighbours, projection=projection, solve=solve,
                     pruning=pruning, thinned=thinned, refinement=refinement, zero_set_refinement=zero_set,
                     slope_anchors=slope,
                     total_iterations=total_iterations, coarse_levels=coarse.levels,
                     fine_distances=distances, fine_classes=fine_classes, local_supports=supports_record,
                     placed_centers=placed_centers, center_bits=center_bits)


def _train_sized_network(tm, points: np.ndarray, labels: np.ndarray, surface: np.ndarray | None,
                         surface_normals: np.ndarray | None, config: FitConfig, device, rng: np.random.Generator, reporter: Reporter):
    """Train the configured network, then each of ``config.network_fallback`` in turn while the last one's
    mean |f| on fresh separating surface samples exceeds ``config.network_fallback_above``.

    A smaller network answers every query several times faster (bench/results/network-default.md), and
    on most meshes the detail field makes up the difference; where the network is far off the surface
    (a scan's fine detail, thin parts), a larger one is what keeps the zero set and |F| / |grad F| within
    the goals. The criterion is measured before the detail field, the costly part after training.

    Returns
    -------
    model, history
      The network kept and its training history.
    trained : FitConfig
      ``config`` with that network's width and layers.
    choice : dict
      For the manifest: the rule, every network trained (size, seconds, the criterion) and the one kept.
    """
    sizes = [(config.width, config.layers), *config.network_fallback]
    tried = []
    for number, (width, layers) in enumerate(sizes):
        trained = config.replace(width=width, layers=layers)
        label = f"{layers} x {width}: " if len(sizes) > 1 else ""

        def on_epoch(epoch: int, loss: float) -> None:
            # the loss steps up when lambda does: say which phase it is in, so a jump does not read as divergence
            phase = lambda_phase(config, epoch)
            reporter.update("training", (number + (epoch + 1) / config.epochs) / len(sizes),
                            f"{label}epoch {epoch + 1}/{config.epochs} loss {loss:.5f} "
                            f"(lambda {config.lambdas[phase]:g}, phase {phase + 1}/{len(config.lambdas)})")

        started = time.perf_counter()
        model, history = train_network(points, labels, trained, device=device, surface=surface,
                                       surface_normals=surface_normals, on_epoch=on_epoch,
                                       should_stop=reporter.stopping, pause_point=reporter.pause_point)
        if reporter.stopping():
            raise FitCancelled("fit cancelled")
        record = {"width": width, "layers": layers, "training_s": round(time.perf_counter() - started, 3)}
        tried.append(record)
        if len(sizes) == 1:
            break
        check = separating_surface_points(tm, NETWORK_CHECK_SAMPLES, rng)
        values, _ = evaluate_network(model, check)
        record["surface_abs_f_mean"] = float(np.abs(values).mean())
        if record["surface_abs_f_mean"] <= config.network_fallback_above or number == len(sizes) - 1:
            break
        reporter.update("training", (number + 1) / len(sizes),
                        f"{layers} x {width}: mean |f| on the surface {record['surface_abs_f_mean']:.2g} > "
                        f"{config.network_fallback_above:g}; training {sizes[number + 1][1]} x {sizes[number + 1][0]}")
    rule = (f"{config.layers} x {config.width} (layers x width)" if len(sizes) == 1 else
            f"{config.layers} x {config.width}, then " + ", ".join(f"{l} x {w}" for w, l in config.network_fallback)
            + f" (layers x width) while the mean |f| on the separating surface exceeds "
              f"{config.network_fallback_above:g} (normalised)")
    return model, history, trained, {"rule": rule, "tried": tried,
                                     "kept": {"width": trained.width, "layers": trained.layers}}


def bundle_levels(detail_result: DetailFit) -> tuple[np.ndarray, np.ndarray, list[dict]]:
    """Every level's centres and weights, coarse first, in the bundle's order, and the manifest's level records.

    Returns
    -------
    centers : (N, 3) float32
    weights : (N,) float32
    levels : list of dict
      One manifest record per level (``sigma_normalised``, ``kernel``, ``count``, ``mean_neighbours``,
      ``lipschitz_term``, ``role``); the finest level's support classes, if any, largest radius first.
    """
    centers = np.concatenate([level.centers for level in detail_result.coarse_levels] + [detail_result.centers])
    weights = np.concatenate([level.weights for level in detail_result.coarse_levels] + [detail_result.weights])
    levels = [{key: level.record[key] for key in ("sigma_normalised", "kernel", "count", "mean_neighbours",
                                                   "lipschitz_term")} | {"role": "coarse"}
              for level in detail_result.coarse_levels]
    if detail_result.fine_classes:
        # K is bounded jointly over the classes
        levels += [{"sigma_normalised": class_sigma, "kernel": detail_result.kernel, "count": count,
                    "mean_neighbours": mean, "lipschitz_term": term, "role": "fine"}
                   for class_sigma, count, mean, term in detail_result.fine_classes]
    else:
        levels.append({"sigma_normalised": detail_result.sigma, "kernel": detail_result.kernel,
                       "count": int(len(detail_result.weights)), "mean_neighbours": detail_result.mean_neighbours,
                       "lipschitz_term": detail_result.lipschitz_bound_fine - 1.0, "role": "fine"})
    return centers, weights, levels


def fit_mesh(mesh: NormalisedMesh, destination: str | Path, config: FitConfig, *,
             name: str | None = None, reporter: Reporter | None = None,
             timings: dict[str, float] | None = None) -> FitResult:
    """Fit ``mesh`` and write the bundle to ``destination`` (atomically).

    Parameters
    ----------
    mesh : NormalisedMesh
      From :func:`lipsdf.service.core.mesh_input.load_mesh`.
    destination : path
      Bundle directory; created or replaced as a whole at the end.
    config : FitConfig
      Validated here.
    name : str, optional
      Model name for the manifest (default: the destination's name).
    timings : dict, optional
      Seconds of earlier stages (loading) to record with this fit's.

    Raises
    ------
    FitError, FitCancelled, detail.SolverError, export.ExportError
    """
    config.validate()
    reporter = reporter or Reporter()
    destination = Path(destination)
    timer = _Timer()
    timer.seconds.update(timings or {})
    rng = np.random.default_rng(config.seed)
    threads = _threads(config)
    torch.set_num_threads(threads)
    device = resolve_device(config.device)
    tm = mesh.trimesh

    timer.start("sampling")
    reporter.update("sampling", 0.0, f"{config.samples} training points")
    points = draw_training_points(tm, config.samples, rng, uniform_fraction=config.uniform_fraction,
                                  noise=config.surface_noise)
    timer.start("labelling")
    reporter.update("labelling", 0.0, "generalized winding numbers")
    inside = winding_inside(tm, points)
    points, inside = balance_classes(tm, points, inside, rng, config.surface_noise)
    order = rng.permutation(len(points))
    points = points[order].astype(np.float32)
    labels = np.where(inside[order], -1.0, 1.0).astype(np.float32)
    inside_fraction = float((labels < 0).mean())
    if inside_fraction == 0.0:
        raise FitError("no training point is inside the mesh (is it a flat or inside-out surface?)")

    timer.start("training")
    reporter.update("training", 0.0, f"{config.epochs} epochs on {device.type}")
    # drawn only when used, so that a fit without the surface term keeps its random stream
    surface, surface_normals = (separating_surface_points(tm, config.samples, rng, normals=True)
                                if config.surface_weight > 0.0 else (None, None))
    model, history, trained, network_choice = _train_sized_network(tm, points, labels, surface, surface_normals,
                                                                   config, device, rng, reporter)
    network_weights = _round_network_weights(model, config.network_encoding)
    surface_check = sample_surface(tm, 20_000, rng)
    _, surface_gradients = evaluate_network(model, surface_check)
    surface_grad_norm = np.linalg.norm(surface_gradients, axis=1)

    timer.start("exporting")
    reporter.update("exporting", 0.0, "ONNX with explicit gradient")
    network = build_onnx(model.export_arrays(), weights=network_weights)
    export_check = verify_export(model, network, rng)
    network_field = _onnx_field(onnx_session(network, threads=threads),
                                onnx_session(build_value_only_network(network), threads=threads))

    timer.start("detail")
    detail_result = fit_detail_field(mesh, network_field, config, rng, reporter)
    centers32, weights32, sigma = detail_result.centers, detail_result.weights, detail_result.sigma
    projection, solve = detail_result.projection, detail_result.solve
    distances = projection.distances

    timer.start("quality")
    reporter.update("quality", 0.0, "against the input mesh")
    detail = detail_result.detail()
    full_field = detail_fit.plus_detail(network_field, detail)
    step_bound = _step_bound(detail, detail_result.lipschitz_bound)
    quality = quality_report(tm, full_field, network_field, detail, step_bound, rng,
                             samples=config.quality_samples, tolerance=config.solver_tolerance)
    residual_at_centers = np.abs(full_field(centers32)[0] - detail_result.targets)
    all_centers, all_weights, levels = bundle_levels(detail_result)
    largest_sigma = max(level["sigma_normalised"] for level in levels)

    reporter.update("writing", 0.0, "bundle")
    timer.stop()
    level_counts = [level["count"] for level in levels]
    encoding = config.detail_encoding
    try:
        detail_bytes = len(encode_detail(all_centers, all_weights, encoding, level_counts))
    except ValueError:  # a centre beyond the quantised grid's range: the same field, stored in float32
        encoding = ENCODING_FLOAT32
        detail_bytes = len(encode_detail(all_centers, all_weights))
    bundle_bytes = len(network) + detail_bytes
    quality["bundle_bytes"] = bundle_bytes
    quality["mesh_bytes"] = mesh.source["bytes"]
    quality["compression_ratio"] = mesh.source["bytes"] / bundle_bytes
    manifest = {
        "name": name or destination.name,
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "units": "world = the input mesh's own units; normalised = longest bbox side spans 2",
        "source": {k: v for k, v in mesh.source.items() if k != "bounds_world"},
        "bounds_world": mesh.source["bounds_world"],
        "normalisation": {"center": mesh.center.tolist(), "scale": float(mesh.scale),
                          "convention": "world = center + scale * normalised"},
        "network": {
            "input": ONNX_INPUT, "outputs": [ONNX_VALUE, ONNX_GRADIENT],
            "architecture": "SLL", "layers": trained.layers, "width": trained.width, "groupsort": config.groupsort,
            "choice": network_choice,
            "parameters": int(sum(p.numel() for p in model.parameters())),
            "lipschitz": 1.0,
            "weights": network_weights,
            "weights_requested": config.network_encoding,
            "export_check": export_check,
        },
        "detail": {
            "kernel": detail_result.kernel,
            "kernel_rule": detail_result.kernel_rule,
            "sigma_normalised": largest_sigma,
            "sigma_world": largest_sigma * mesh.scale,
            "fine_sigma_normalised": sigma,
            "levels": levels,
            "support_scale": config.support_scale,
            "sigma_rule": detail_result.sigma_rule,
            "region_box_world": None if config.region_box is None else list(config.region_box),
            "mean_neighbours": detail_result.mean_neighbours,
            "encoding_requested": config.detail_encoding,
            "bytes_per_center": detail_bytes / max(len(all_weights), 1),
            # the finest level's centre grid (coarse levels record their own)
            "center_bits": detail_result.center_bits if encoding == ENCODING_QUANTISED else None,
            "center_bits_requested": config.center_bits,
        },
        "lipschitz_bound": detail_result.lipschitz_bound,
        "fit": {
            "config": config.to_dict(),
            "device": device.type,
            "threads": threads,
            "torch": torch.__version__,
            "timings_s": {k: round(v, 3) for k, v in timer.seconds.items()},
            "training": {
                "samples": int(len(points)), "inside_fraction": inside_fraction,
                "newton_schulz_dtype": str(orthogonalisation_dtype(device)).removeprefix("torch."),
                "steps": history.steps, "final_loss": history.epoch_loss[-1] if history.epoch_loss else None,
                "surface_grad_norm": {"mean": float(surface_grad_norm.mean()), "min": float(surface_grad_norm.min()),
                                      "p01": float(np.quantile(surface_grad_norm, 0.01))},
            },
            "projection": {
                "steps": projection.steps,
                "converged_fraction": float(projection.converged.mean()),
                "max_residual_normalised": float(projection.residual.max()),
                "distance_normalised": _distance_summary(distances),
                "distance_after_coarse_levels_normalised": _distance_summary(detail_result.fine_distances),
            },
            "coarse_levels": [level.record for level in detail_result.coarse_levels],
            "local_supports": detail_result.local_supports,
            "neighbour_budget": detail_result.neighbour_budget,
            "solver": {"method": "conjugate gradients", "iterations": solve.iterations,
                       "total_iterations": detail_result.total_iterations,
                       "relative_residual": solve.relative_residual, "tolerance": config.solver_tolerance,
                       "regularisation": config.solver_regularisation},
            "pruning": detail_result.pruning,
            "thinned_for_memory": detail_result.thinned,
            "refinement": detail_result.refinement,
            "zero_set_refinement": detail_result.zero_set_refinement,
            "slope_anchors": detail_result.slope_anchors,
            "centers_placed": int(len(projection.points)),
            "max_abs_F_at_centers_normalised": float(residual_at_centers.max()),
        },
        "quality": quality,
    }
    timer.start("writing")
    extra_files = {}
    if config.preview:
        reporter.update("writing", 0.2, "preview picture")
        from lipsdf.service.core.bundle import PREVIEW_FILE
        from lipsdf.service.core.preview import render_preview_png

        in_memory = Bundle(None, json.loads(json.dumps(manifest)), network, all_centers, all_weights)
        extra_files[PREVIEW_FILE] = render_preview_png(in_memory, model_id=manifest["name"])
    bundle = write_bundle(destination, manifest, network, all_centers, all_weights, extra_files=extra_files,
                          encoding=encoding)
    timer.stop()
    reporter.update("writing", 1.0, "done")
    return FitResult(bundle=bundle, summary={"timings_s": {k: round(v, 3) for k, v in timer.seconds.items()}},
                     network=model)


def fit_file(path: str | Path, destination: str | Path, config: FitConfig, *,
             name: str | None = None, reporter: Reporter | None = None) -> FitResult:
    """Load a mesh file and fit it; see :func:`fit_mesh`."""
    reporter = reporter or Reporter()
    started = time.perf_counter()
    reporter.update("loading", 0.0, str(path))
    mesh = load_mesh(path)
    loading = time.perf_counter() - started
    return fit_mesh(mesh, destination, config, name=name, reporter=reporter, timings={"loading": loading})
