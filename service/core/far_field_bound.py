"""A far-field bound: a certified lower bound on F outside a model's domain box, without evaluating the network.

Beyond the domain box (the mesh bounds and every detail centre, padded by more
than the largest support radius) the detail field vanishes, so ``F = f``, the
1-Lipschitz network. A cell of centre c and half-diagonal h then gives, for
every point x of the cell that lies outside the box,

    F(x) = f(x) >= f(c) - |x - c| >= f(c) - h,

with f evaluated once per cell when the bound is built (c itself may lie inside
the box: f is 1-Lipschitz everywhere). Scenes use it to skip the objects a
query point is far from: an object whose lower bound at the point exceeds the
smallest F found so far cannot be the union's minimum, and the ball of radius
``min(lower bound, distance to the box)`` around the point holds F > 0, which
certifies spheres and swept spheres against that object.

The cells form nested cubes (a clipmap): level l is a grid of ``LEVEL_CELLS``
cells per side over the cube of half-side ``R_0 2^l`` around the box's centre,
``R_0`` half the box's longest side, up to the engine's query reach; a point
takes the finest level whose cube holds it, so cells grow with the distance
and the bound stays within a fixed fraction of it. About 86k network
evaluations and 350 KB per model.

The network computes in float32: each cell's bound is lowered by
``ROUNDING + RELATIVE_ROUNDING (|f(c)| + h)``, which covers the rounding of
f(c) and of F evaluated at any point of the cell, so a bound above a computed
F value proves the computed F at the point larger too.

Everything is in normalised coordinates.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numba
import numpy as np

LEVEL_CELLS = 16
# float32 rounding of the network: an absolute part near unit coordinates and a
# relative part (about 80 float32 ulps) for the far levels, where f is large
ROUNDING = 1e-5
RELATIVE_ROUNDING = 1e-5
# Cells are evaluated in batches of this many centres (bounded memory).
BUILD_BATCH = 65_536


@dataclass(frozen=True)
class FarFieldBound:
    """The bound's arrays; build with :func:`build_far_field_bound`.

    Attributes
    ----------
    box_lo, box_hi : (3,) float64
      The domain box: the bound holds only outside it.
    center : (3,) float64
      Centre of the nested cubes (the box's).
    base_half : float
      Half-side ``R_0`` of level 0's cube.
    lower : (levels, G, G, G) float32
      Per cell, a lower bound on F at every point of the cell outside the box.
    build_seconds : float
    """

    box_lo: np.ndarray
    box_hi: np.ndarray
    center: np.ndarray
    base_half: float
    lower: np.ndarray
    build_seconds: float = 0.0

    @property
    def levels(self) -> int:
        return int(self.lower.shape[0])

    @property
    def nbytes(self) -> int:
        return int(self.lower.nbytes)

    def lower_bound(self, points) -> np.ndarray:
        """A lower bound on F at each point; -inf inside the box and beyond the last level.

        Parameters
        ----------
        points : (n, 3) float
          Normalised coordinates.

        Returns
        -------
        lower : (n,) float64
          ``lower <= F(x)`` (as computed) wherever it is finite.
        """
        return self.bounds(points)[0]

    def free_radius(self, points) -> np.ndarray:
        """Radius of a ball around each point on which F > 0 is proven (0 where none).

        ``min(lower bound, distance to the box)``: the ball misses the box, so
        F is the 1-Lipschitz network on it, and stays above ``lower - |y - x|``.

        Parameters
        ----------
        points : (n, 3) float
          Normalised coordinates.

        Returns
        -------
        radius : (n,) float64
          Normalised units, >= 0.
        """
        return self.bounds(points)[1]

    def bounds(self, points) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`lower_bound` and :meth:`free_radius` from one lookup.

        Parameters
        ----------
        points : (n, 3) float
          Normalised coordinates.

        Returns
        -------
        lower, radius : (n,) float64
          Normalised units.
        """
        x = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
        lower = np.empty(len(x))
        radius = np.empty(len(x))
        _bounds(x, self.box_lo, self.box_hi, self.center, float(self.base_half), self.lower, lower, radius)
        return lower, radius

    def describe(self) -> dict:
        """Levels, cells, reach (normalised), bytes and build seconds, for reports."""
        return {"levels": self.levels, "cells": int(self.lower.size), "bytes": self.nbytes,
                "reach": self.base_half * 2 ** (self.levels - 1), "build_seconds": self.build_seconds}


@numba.njit(cache=True, nogil=True)
def _bounds(x, box_lo, box_hi, center, base_half, table, lower_out, radius_out):
    """Per point: the cell's lower bound (-inf inside the box or beyond the last level) and the free radius."""
    levels = table.shape[0]
    for q in range(x.shape[0]):
        reach = 0.0
        outside = False
        gap2 = 0.0
        for axis in range(3):
            value = x[q, axis]
            reach = max(reach, abs(value - center[axis]))
            outside = outside or value < box_lo[axis] or value > box_hi[axis]
            gap = max(box_lo[axis] - value, value - box_hi[axis], 0.0)
            gap2 += gap * gap
        reach /= base_half
        # the finest level whose cube holds the point: half-side R_0 2^l > reach R_0
        level = 0 if reach < 1.0 else int(math.floor(math.log2(reach))) + 1
        lower = -math.inf
        if outside and level < levels:
            half = base_half * 2.0 ** level
            cells = table.shape[1]
            i = min(max(int(math.floor((x[q, 0] - center[0] + half) / (2.0 * half) * cells)), 0), cells - 1)
            j = min(max(int(math.floor((x[q, 1] - center[1] + half) / (2.0 * half) * cells)), 0), cells - 1)
            k = min(max(int(math.floor((x[q, 2] - center[2] + half) / (2.0 * half) * cells)), 0), cells - 1)
            lower = float(table[level, i, j, k])
        lower_out[q] = lower
        radius_out[q] = max(min(lower, math.sqrt(gap2)), 0.0)


def cell_lower_bound(values: np.ndarray, half_diagonal: float) -> np.ndarray:
    """A lower bound on the network f over cells, from f at their centres (the float32 rounding allowed for).

    Parameters
    ----------
    values : (m,) float
      f at the cells' centres, normalised units.
    half_diagonal : float
      The cells' half-diagonal.

    Returns
    -------
    lower : (m,) float64
    """
    return values - half_diagonal - ROUNDING - RELATIVE_ROUNDING * (np.abs(values) + half_diagonal)


def build_far_field_bound(lo, hi, network_value: Callable[[np.ndarray], np.ndarray], reach: float) -> FarFieldBound:
    """Evaluate the network at every cell centre of the nested cubes around the domain box.

    Parameters
    ----------
    lo, hi : (3,) float
      The domain box, normalised: F is the network alone outside it.
    network_value : callable
      ``(m, 3) float -> (m,) float``: the 1-Lipschitz network f (not F).
    reach : float
      Normalised half-side the outermost level must reach.

    Returns
    -------
    FarFieldBound
    """
    started = time.perf_counter()
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    center = 0.5 * (lo + hi)
    base_half = 0.5 * float((hi - lo).max())
    levels = max(1, math.ceil(math.log2(max(reach / base_half, 1.0))) + 1)
    unit = (np.arange(LEVEL_CELLS) + 0.5) / LEVEL_CELLS * 2.0 - 1.0  # cell centres of [-1, 1]
    grid = np.stack(np.meshgrid(unit, unit, unit, indexing="ij"), axis=-1).reshape(-1, 3)
    lower = np.empty((levels, LEVEL_CELLS, LEVEL_CELLS, LEVEL_CELLS), dtype=np.float32)
    for level in range(levels):
        half = base_half * 2.0 ** level
        centers = center + half * grid
        values = np.concatenate([network_value(centers[start:start + BUILD_BATCH])
                                 for start in range(0, len(centers), BUILD_BATCH)])
        bound = cell_lower_bound(values, math.sqrt(3.0) * half / LEVEL_CELLS)
        # rounded down to float32, so that the stored bound never exceeds the exact one
        stored = bound.astype(np.float32)
        stored = np.where(stored.astype(np.float64) > bound, np.nextafter(stored, np.float32(-np.inf)), stored)
        lower[level] = stored.reshape(LEVEL_CELLS, LEVEL_CELLS, LEVEL_CELLS)
    return FarFieldBound(lo, hi, center, base_half, lower, time.perf_counter() - started)
