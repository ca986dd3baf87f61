"""The far field: F raised to the distance from the zero-set cover's possibly crossed leaves.

Far from the surface the 1-Lipschitz network underestimates the distance (a
median quarter on the bunny where the mesh is more than 0.1 away): safe, but
a planner then rejects free space. F's zero set lies only in the cover's
possibly crossed leaves (inside the cover's box) and, outside the domain box,
where F is the network alone, only in cells the far-field bound does not
prove positive. The distance from x to the union of those boxes is therefore
a lower bound on the distance from x to F's zero set; with ``D(x)`` a lower
bound on it (below),

    G(x) = sign(F(x)) max(|F(x)|, D(x))

keeps F's zero set and sign, never exceeds the distance to that zero set
where ``|F|`` does not, and is continuous (``D = 0`` on the crossed leaves,
which hold every zero). Where F is 1-Lipschitz so is G, up to D's
interpolation (its slope at most 1.005 on a sphere: tests/test_far_field.py).
Its gradient is F's where ``|F| >= D`` and ``sign(F) grad D`` where D is
larger.

D is looked up, not searched: the crossed leaves are cells of the cover's
finest grid, and from a corner of that grid the nearest point of such a cell
is one of its corners, so a Euclidean distance transform of the corners the
crossed leaves occupy (scipy.ndimage) gives D exactly at every corner
(float32, rounded down; at most 129^3 corners, 8.6 MB). Between corners D is
bounded from below by the trilinear interpolant I of the corner values less
a correction that keeps it a bound and continuous, the larger of

- ``I - sum_i w_i |x - n_i|`` (D is 1-Lipschitz: each corner's value less
  its distance), and
- ``I - s^2 sum_a t_a (1 - t_a) / (2 rho)`` with ``rho = I - 1.5 sqrt(3) s``
  where positive: a distance to a set is semiconcave, ``D - |x|^2 / (2 rho)``
  is concave on a cell where D >= rho, so it lies above its own
  interpolant; ``rho`` is at most the least D on the cell. Far from the
  surface this correction is a few thousandths of D;

and outside the grid's box, with p the nearest point of the box,
``D(x) >= sqrt(|x - p|^2 + D(p)^2)`` (every crossed leaf lies in the box,
which is convex). The gradient is that of the bound. A lookup is a few tens
of nanoseconds; a k-d tree search of the leaves took 20-30 us a point.

The far-field bound's cells are coarse next to the domain box (a level-1 cell
is a quarter of the box wide), so there its lower bound ``f(c) - h`` is often
not positive though f is; :func:`unproven_outer_cells` splits such cells,
evaluating the network at the children's centres, until they are proven or
``OUTER_SPLITS`` splits deep. Whatever stays unproven counts as possibly
crossed.

Everything is in normalised coordinates.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numba
import numpy as np
from scipy import ndimage

from .far_field_bound import LEVEL_CELLS, FarFieldBound, cell_lower_bound
from .nearest_point_search import BoxIndex, crossed_leaves
from .zero_set_cover import ZeroSetCover

FAR_FIELDS = ("cover", "network")
# Splits of a far-field cell next to the domain box whose lower bound is not
# positive, before it counts as possibly crossed (each halves the cell).
OUTER_SPLITS = 4

_OCTANTS = np.array([[(o >> axis) & 1 for axis in range(3)] for o in range(8)], dtype=np.float64)


def unproven_outer_cells(bound: FarFieldBound, network_value: Callable[[np.ndarray], np.ndarray],
                         splits: int = OUTER_SPLITS) -> tuple[np.ndarray, np.ndarray]:
    """Cubes outside the domain box where F may vanish: far-field cells not proven positive, split ``splits`` deep.

    Parameters
    ----------
    bound : FarFieldBound
    network_value : callable
      ``(m, 3) float -> (m,) float``: the 1-Lipschitz network f (F outside the domain box).
    splits : int

    Returns
    -------
    lower : (m, 3) float64
      Lower corners of the cubes.
    size : (m,) float64
      Their sides.
    """
    found_lower, found_size = [], []
    unit = np.arange(LEVEL_CELLS, dtype=np.float64)
    grid = np.stack(np.meshgrid(unit, unit, unit, indexing="ij"), axis=-1).reshape(-1, 3)
    for level in range(bound.levels):
        half = bound.base_half * 2.0 ** level
        side = 2.0 * half / LEVEL_CELLS
        lower = bound.center - half + side * grid
        # the level answers for its cube outside the previous level's cube and outside the box
        inner_half = 0.5 * half if level else 0.0
        governs = ~np.all((lower >= bound.center - inner_half) & (lower + side <= bound.center + inner_half), axis=1)
        outside = ~np.all((lower >= bound.box_lo) & (lower + side <= bound.box_hi), axis=1)
        unproven = governs & outside & ~(bound.lower[level].reshape(-1) > 0.0)
        cells, size = lower[unproven], side
        for _ in range(splits):
            if not len(cells):
                break
            size *= 0.5
            cells = (cells[:, None, :] + size * _OCTANTS).reshape(-1, 3)
            cells = cells[~np.all((cells >= bound.box_lo) & (cells + size <= bound.box_hi), axis=1)]
            proven = cell_lower_bound(network_value(cells + 0.5 * size), 0.5 * math.sqrt(3.0) * size) > 0.0
            cells = cells[~proven]
        found_lower.append(cells)
        found_size.append(np.full(len(cells), size))
    return np.concatenate(found_lower), np.concatenate(found_size)


def corner_distances(cover: ZeroSetCover) -> np.ndarray:
    """D at every corner of the cover's finest grid: the distance to the nearest corner of a crossed leaf.

    Returns
    -------
    distance : (nx + 1, ny + 1, nz + 1) float32
      Normalised units, rounded down; all 0 where the cover has no crossed leaf (nothing to tighten by).
    """
    cell = cover.root_cell / 2 ** (cover.levels - 1)
    cells = np.array(cover.root_nodes.shape) * 2 ** (cover.levels - 1)
    occupied = np.zeros(tuple(cells + 1), dtype=bool)
    lower, size = crossed_leaves(cover)
    if not len(size):
        return np.zeros(occupied.shape, dtype=np.float32)
    first = np.rint((lower - cover.lo) / cell).astype(np.int64)
    span = np.rint(size / cell).astype(np.int64)
    for width in np.unique(span):  # the finest level's leaves, and any coarser crossed leaf
        rows = first[span == width]
        for offset in np.stack(np.meshgrid(*[np.arange(width + 1)] * 3, indexing="ij"), axis=-1).reshape(-1, 3):
            corner = rows + offset
            occupied[corner[:, 0], corner[:, 1], corner[:, 2]] = True
    exact = ndimage.distance_transform_edt(~occupied, sampling=cell)
    stored = exact.astype(np.float32)
    return np.where(stored.astype(np.float64) > exact, np.nextafter(stored, np.float32(-np.inf)), stored)


@numba.njit(cache=True, nogil=True)
def _grid_distance(x, lo, cell, table, with_gradient, out_distance, out_gradient):
    """The lower bound on D of the module docstring (and its gradient, ``with_gradient``) at each point."""
    nx, ny, nz = table.shape[0] - 1, table.shape[1] - 1, table.shape[2] - 1
    kappa = 1.5 * math.sqrt(3.0) * cell
    for q in range(x.shape[0]):
        px = min(max(x[q, 0], lo[0]), lo[0] + cell * nx)
        py = min(max(x[q, 1], lo[1]), lo[1] + cell * ny)
        pz = min(max(x[q, 2], lo[2]), lo[2] + cell * nz)
        ox, oy, oz = x[q, 0] - px, x[q, 1] - py, x[q, 2] - pz
        outside2 = ox * ox + oy * oy + oz * oz
        ux, uy, uz = (px - lo[0]) / cell, (py - lo[1]) / cell, (pz - lo[2]) / cell
        i = min(max(int(math.floor(ux)), 0), nx - 1)
        j = min(max(int(math.floor(uy)), 0), ny - 1)
        k = min(max(int(math.floor(uz)), 0), nz - 1)
        tx, ty, tz = ux - i, uy - j, uz - k
        interpolated = spread = 0.0
        ix = iy = iz = sx = sy = sz = 0.0  # gradients of the interpolant and of the spread
        for corner in range(8):
            bx, by, bz = corner & 1, (corner >> 1) & 1, (corner >> 2) & 1
            wx = tx if bx else 1.0 - tx
            wy = ty if by else 1.0 - ty
            wz = tz if bz else 1.0 - tz
            w = wx * wy * wz
            value = float(table[i + bx, j + by, k + bz])
            dx, dy, dz = (tx - bx) * cell, (ty - by) * cell, (tz - bz) * cell
            r = math.sqrt(dx * dx + dy * dy + dz * dz)
            interpolated += w * value
            spread += w * r
            if with_gradient:
                gx = (1.0 if bx else -1.0) * wy * wz / cell
                gy = (1.0 if by else -1.0) * wx * wz / cell
                gz = (1.0 if bz else -1.0) * wx * wy / cell
                ix += gx * value
                iy += gy * value
                iz += gz * value
                sx += gx * r + (w * dx / r if r > 0.0 else 0.0)
                sy += gy * r + (w * dy / r if r > 0.0 else 0.0)
                sz += gz * r + (w * dz / r if r > 0.0 else 0.0)
        best = 0.0
        bgx = bgy = bgz = 0.0
        if interpolated - spread > best:
            best = interpolated - spread
            bgx, bgy, bgz = ix - sx, iy - sy, iz - sz
        rho = interpolated - kappa
        if rho > 0.0:
            curvature = cell * cell * (tx * (1.0 - tx) + ty * (1.0 - ty) + tz * (1.0 - tz))
            concave = interpolated - curvature / (2.0 * rho)
            if concave > best:
                best = concave
                if with_gradient:
                    lift = 1.0 + curvature / (2.0 * rho * rho)
                    bgx = ix * lift - cell * (1.0 - 2.0 * tx) / (2.0 * rho)
                    bgy = iy * lift - cell * (1.0 - 2.0 * ty) / (2.0 * rho)
                    bgz = iz * lift - cell * (1.0 - 2.0 * tz) / (2.0 * rho)
        if outside2 > 0.0:
            total = math.sqrt(outside2 + best * best)
            out_distance[q] = total
            if with_gradient:
                # along a clamped axis the box's nearest point does not move with x
                out_gradient[q, 0] = (ox + (best * bgx if ox == 0.0 else 0.0)) / total
                out_gradient[q, 1] = (oy + (best * bgy if oy == 0.0 else 0.0)) / total
                out_gradient[q, 2] = (oz + (best * bgz if oz == 0.0 else 0.0)) / total
        else:
            out_distance[q] = best
            if with_gradient:
                out_gradient[q, 0], out_gradient[q, 1], out_gradient[q, 2] = bgx, bgy, bgz


class FarField:
    """``G = sign(F) max(|F|, D)`` for a model's cover and far-field bound (see the module docstring).

    Parameters
    ----------
    cover : ZeroSetCover
    bound : FarFieldBound
    network_value : callable
      ``(m, 3) float -> (m,) float``: the network f, for :func:`unproven_outer_cells`.

    Build: one distance transform (0.1-0.5 s for 129^3 corners) and a few network evaluations.
    """

    def __init__(self, cover: ZeroSetCover, bound: FarFieldBound,
                 network_value: Callable[[np.ndarray], np.ndarray]):
        started = time.perf_counter()
        self._lo = np.asarray(cover.lo, dtype=np.float64)
        self._cell = float(cover.root_cell / 2 ** (cover.levels - 1))
        self._corners = corner_distances(cover)
        outer_lower, outer_size = unproven_outer_cells(bound, network_value)
        self._outer = BoxIndex(outer_lower, outer_size) if len(outer_size) else None
        self.build_seconds = time.perf_counter() - started

    @property
    def nbytes(self) -> int:
        return int(self._corners.nbytes)

    @property
    def grid_lo(self) -> np.ndarray:
        """(3,) float64: the grid's lower corner, normalised."""
        return self._lo.copy()

    @property
    def grid_cell(self) -> float:
        """Side of a grid cell, normalised."""
        return self._cell

    @property
    def corner_distances(self) -> np.ndarray:
        """(nx + 1, ny + 1, nz + 1) float32: D at the grid's corners (read-only view)."""
        view = self._corners.view()
        view.flags.writeable = False
        return view

    def describe(self) -> dict:
        """Grid corners, unproven outer cells, bytes and build seconds, for reports."""
        return {"corners": int(self._corners.size), "cell": self._cell,
                "outer_cells": 0 if self._outer is None else self._outer.count, "bytes": self.nbytes,
                "build_seconds": self.build_seconds}

    def distance(self, x: np.ndarray, gradient: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """A lower bound on the distance from normalised points to F's zero set (``D``), and its gradient.

        Parameters
        ----------
        x : (m, 3) float
        gradient : bool
          Also the gradient (None otherwise).

        Returns
        -------
        distance : (m,) float64
          Normalised units, >= 0 (0 inside a crossed leaf).
        gradient : (m, 3) float64 or None
        """
        x = np.ascontiguousarray(np.asarray(x, dtype=np.float64).reshape(-1, 3))
        distance = np.empty(len(x))
        slope = np.empty((len(x) if gradient else 0, 3))
        _grid_distance(x, self._lo, self._cell, self._corners, gradient, distance, slope)
        if self._outer is not None:
            nearest = self._outer.nearest_points(x)
            offset = x - nearest
            outer = np.linalg.norm(offset, axis=1)
            nearer = np.flatnonzero(outer < distance)
            distance[nearer] = outer[nearer]
            if gradient:
                slope[nearer] = offset[nearer] / np.maximum(outer[nearer], 1e-300)[:, None]
        return distance, (slope if gradient else None)

    def tighten(self, x: np.ndarray, value: np.ndarray, gradient: np.ndarray | None = None, found=None):
        """G (and grad G) from F (and grad F) at normalised points.

        Parameters
        ----------
        x : (m, 3) float
        value : (m,) float
          F, normalised units, negative inside.
        gradient : (m, 3) float, optional
          grad F.
        found : tuple, optional
          ``(distance, gradient)`` from :meth:`distance` at ``x``, where the caller has it.

        Returns
        -------
        value : (m,) float64
          G.
        gradient : (m, 3) float64
          grad G, only when ``gradient`` is given.
        """
        distance, distance_gradient = self.distance(x, gradient is not None) if found is None else found
        wins = (distance > np.abs(value)) & (value != 0.0)
        tightened = np.where(wins, np.copysign(distance, value), value)
        if gradient is None:
            return tightened
        tightened_gradient = np.array(gradient, dtype=np.float64)
        rows = np.flatnonzero(wins)
        tightened_gradient[rows] = np.sign(value[rows])[:, None] * distance_gradient[rows]
        return tightened, tightened_gradient
