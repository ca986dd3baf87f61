"""Far-field answers without the network: where the far field's distance provably exceeds |F|.

Away from the surface the far field answers ``G = sign(F) D`` wherever its
lower bound D on the distance to F's zero set exceeds ``|F|``
(:mod:`.far_field`), so the network evaluation there only decides that D
wins, and which sign it takes. On uniform points of a model's box that is
half to two thirds of the points, and the network is most of what they cost.

This module decides it without the network. It stores f at the corners of
the far field's grid (the cover's finest grid) that lie more than a cell
diagonal from the detail field's support. For a point y in a cell and such a
corner n of that cell,

    |F(y)| = |f(y)| <= |f(n)| + |y - n|

because y is outside every support too (``|y - n|`` is at most the cell
diagonal; outside the grid, y is outside the domain box, which holds every
support) and f is 1-Lipschitz. Beyond the grid's box the same test also
runs on nested cubes around it (each twice the last, 32^3 cells, 8 of them),
whose corners outside the box store f: a robot's workspace several times the
model's size is mostly there. With U(y) the least of these over the cell's
stored corners, plus the float32 rounding of both network evaluations,
``U(y) < D(y)`` proves that the query would answer ``sign(F(y)) D(y)``; the
sign is that of f at the corner that gave U, which lies inside the ball
``B(y, D(y))`` that holds no zero of F. The answer and its gradient
(``sign grad D``) are then bit for bit the ones the network path gives
(tests/test_far_field_shortcut.py), only without the network and the detail
lookup.

Build: f at up to the grid's 129^3 corners and the cubes' 8 x 33^3 (0.3-2.0 s
on 2 cores), float32, NaN where a corner is not stored (4 bytes a corner, at
most 8.6 MB and 1.2 MB). Everything is in normalised coordinates.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numba
import numpy as np

from .far_field import FarField
from .far_field_bound import RELATIVE_ROUNDING, ROUNDING

# Corners nearer the crossed leaves than this many cells are not stored: there D is no
# larger than |F| but by a fraction of a cell, too little for the test, and the network
# evaluations they would cost at build are saved.
MIN_CORNER_DISTANCE_CELLS = 2.0
# Beyond the grid's box: nested cubes around it, each twice the last, of OUTER_CELLS^3 cells,
# covering OUTER_LEVELS doublings (256x the box); farther points go to the network.
OUTER_LEVELS = 8
OUTER_CELLS = 32


@numba.njit(cache=True, nogil=True)
def _corner_bound(x, q, table, i, j, k, lo0, lo1, lo2, cell, rounding, best, sign):
    """The least |f(n)| + |x - n| over cell (i, j, k)'s stored corners, with ``best``/``sign`` so far."""
    for corner in range(8):
        bx, by, bz = corner & 1, (corner >> 1) & 1, (corner >> 2) & 1
        stored = float(table[i + bx, j + by, k + bz])
        # NaN: not stored; a value within rounding of 0 does not tell the sign
        if stored != stored or abs(stored) <= 2.0 * rounding:
            continue
        dx = x[q, 0] - (lo0 + (i + bx) * cell)
        dy = x[q, 1] - (lo1 + (j + by) * cell)
        dz = x[q, 2] - (lo2 + (k + bz) * cell)
        bound = abs(stored) + math.sqrt(dx * dx + dy * dy + dz * dz)
        if bound < best:
            best = bound
            sign = 1 if stored > 0.0 else -1
    return best, sign


@numba.njit(cache=True, nogil=True)
def _settle(x, lo, cell, table, outer, center, outer_half, distance, rounding, relative_rounding, out_sign):
    """``out_sign[q]``: sign(F) at points where ``U(y) < D(y)`` (module docstring), 0 elsewhere."""
    nx, ny, nz = table.shape[0] - 1, table.shape[1] - 1, table.shape[2] - 1
    hi0, hi1, hi2 = lo[0] + nx * cell, lo[1] + ny * cell, lo[2] + nz * cell
    for q in range(x.shape[0]):
        out_sign[q] = 0
        if not distance[q] > 0.0:
            continue
        i = min(max(int(math.floor((x[q, 0] - lo[0]) / cell)), 0), nx - 1)
        j = min(max(int(math.floor((x[q, 1] - lo[1]) / cell)), 0), ny - 1)
        k = min(max(int(math.floor((x[q, 2] - lo[2]) / cell)), 0), nz - 1)
        best, sign = _corner_bound(x, q, table, i, j, k, lo[0], lo[1], lo[2], cell, rounding, math.inf, 0)
        outside = not (lo[0] <= x[q, 0] <= hi0 and lo[1] <= x[q, 1] <= hi1 and lo[2] <= x[q, 2] <= hi2)
        if outside and outer.shape[0]:
            reach = max(abs(x[q, 0] - center[0]), abs(x[q, 1] - center[1]), abs(x[q, 2] - center[2]))
            level = max(int(math.ceil(math.log2(reach / outer_half))), 1) if reach > outer_half else 1
            if level <= outer.shape[0]:
                half = outer_half * 2.0 ** level
                side = 2.0 * half / (outer.shape[1] - 1)
                base0, base1, base2 = center[0] - half, center[1] - half, center[2] - half
                last = outer.shape[1] - 2
                oi = min(max(int(math.floor((x[q, 0] - base0) / side)), 0), last)
                oj = min(max(int(math.floor((x[q, 1] - base1) / side)), 0), last)
                ok = min(max(int(math.floor((x[q, 2] - base2) / side)), 0), last)
                best, sign = _corner_bound(x, q, outer[level - 1], oi, oj, ok, base0, base1, base2, side,
                                           rounding, best, sign)
        # both evaluations round: the corner's (stored) and the one the query would make at y
        if sign != 0 and best + 2.0 * (rounding + relative_rounding * best) < distance[q]:
            out_sign[q] = sign


class FarFieldShortcut:
    """f at the far field's grid corners away from the support, and the test of the module docstring.

    Parameters
    ----------
    far_field : FarField
    support_lower_bound : callable
      ``(m, 3) float -> (m,) float``: a lower bound on the distance from
      normalised points to the detail field's support (inf without centres).
    network_value : callable
      ``(m, 3) float -> (m,) float``: the 1-Lipschitz network f.
    """

    def __init__(self, far_field: FarField, support_lower_bound: Callable[[np.ndarray], np.ndarray],
                 network_value: Callable[[np.ndarray], np.ndarray]):
        started = time.perf_counter()
        self._lo = far_field.grid_lo
        self._cell = far_field.grid_cell
        distance = far_field.corner_distances
        self._table = np.full(distance.shape, np.nan, dtype=np.float32)
        candidates = np.argwhere(distance > MIN_CORNER_DISTANCE_CELLS * self._cell)
        corners = self._lo + candidates * self._cell
        stored = candidates[support_lower_bound(corners) > math.sqrt(3.0) * self._cell]
        if len(stored):
            values = network_value(self._lo + stored * self._cell)
            self._table[stored[:, 0], stored[:, 1], stored[:, 2]] = values.astype(np.float32)
        self._stored = len(stored)
        self._outer_table(network_value)
        self.build_seconds = time.perf_counter() - started

    def _outer_table(self, network_value: Callable[[np.ndarray], np.ndarray]) -> None:
        """f at the corners of the nested cubes around the grid's box, NaN at corners inside it.

        Outside the grid's box (which holds the domain box and so every support) F is f at the
        point and at every stored corner, so the corner test holds there as in the grid.
        """
        grid_hi = self._lo + self._cell * (np.array(self._table.shape) - 1)
        self._center = 0.5 * (self._lo + grid_hi)
        self._outer_half = float(0.5 * np.max(grid_hi - self._lo))
        unit = np.arange(OUTER_CELLS + 1, dtype=np.float64)
        lattice = np.stack(np.meshgrid(unit, unit, unit, indexing="ij"), axis=-1).reshape(-1, 3)
        self._outer = np.full((OUTER_LEVELS,) + (OUTER_CELLS + 1,) * 3, np.nan, dtype=np.float32)
        for level in range(1, OUTER_LEVELS + 1):
            half = self._outer_half * 2.0 ** level
            corners = self._center - half + lattice * (2.0 * half / OUTER_CELLS)
            beyond = ~np.all((corners >= self._lo) & (corners <= grid_hi), axis=1)
            values = np.full(len(corners), np.nan, dtype=np.float32)
            values[beyond] = network_value(corners[beyond]).astype(np.float32)
            self._outer[level - 1] = values.reshape((OUTER_CELLS + 1,) * 3)

    @property
    def nbytes(self) -> int:
        return int(self._table.nbytes + self._outer.nbytes)

    def describe(self) -> dict:
        """Corners of the grid, corners stored, bytes and build seconds, for reports."""
        return {"corners": int(self._table.size), "stored_corners": self._stored,
                "outer_corners": int(np.isfinite(self._outer).sum()), "bytes": self.nbytes,
                "build_seconds": self.build_seconds}

    def settle(self, x: np.ndarray, distance: np.ndarray) -> np.ndarray:
        """Points whose far-field answer is known without the network, and its sign.

        Parameters
        ----------
        x : (m, 3) float
          Normalised points.
        distance : (m,) float
          D at them (:meth:`FarField.distance`).

        Returns
        -------
        sign : (m,) int8
          +1 or -1 where ``|F| < D`` is proven (G is then ``sign * D``, its gradient ``sign * grad D``),
          0 where the network must decide.
        """
        x = np.ascontiguousarray(np.asarray(x, dtype=np.float64).reshape(-1, 3))
        distance = np.ascontiguousarray(distance, dtype=np.float64)
        sign = np.empty(len(x), dtype=np.int8)
        _settle(x, self._lo, self._cell, self._table, self._outer, self._center, self._outer_half, distance,
                ROUNDING, RELATIVE_ROUNDING, sign)
        return sign
