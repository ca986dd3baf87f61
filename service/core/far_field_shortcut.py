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
support) and f is 1-Lipschitz. With U(y) the least of these over the cell's
stored corners, plus the float32 rounding of both network evaluations,
``U(y) < D(y)`` proves that the query would answer ``sign(F(y)) D(y)``; the
sign is that of f at the corner that gave U, which lies inside the ball
``B(y, D(y))`` that holds no zero of F. The answer and its gradient
(``sign grad D``) are then bit for bit the ones the network path gives
(tests/test_far_field_shortcut.py), only without the network and the detail
lookup.

Build: f at up to the grid's 129^3 corners (1-1.5 s on 2 cores for a 10 x 64
network), float32, NaN where a corner is not stored (4 bytes a corner, at
most 8.6 MB). Everything is in normalised coordinates.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numba
import numpy as np

from .far_field import FarField
from .far_field_bound import RELATIVE_ROUNDING, ROUNDING

# Corners nearer the crossed leaves than this many cells are not stored: there D is
# about |F|, and no point near them is settled (bench/results/query.md, session 26).
MIN_CORNER_DISTANCE_CELLS = 2.0


@numba.njit(cache=True, nogil=True)
def _settle(x, lo, cell, table, distance, rounding, relative_rounding, out_sign):
    """``out_sign[q]``: sign(F) at points where ``U(y) < D(y)`` (module docstring), 0 elsewhere."""
    nx, ny, nz = table.shape[0] - 1, table.shape[1] - 1, table.shape[2] - 1
    for q in range(x.shape[0]):
        out_sign[q] = 0
        if not distance[q] > 0.0:
            continue
        i = min(max(int(math.floor((x[q, 0] - lo[0]) / cell)), 0), nx - 1)
        j = min(max(int(math.floor((x[q, 1] - lo[1]) / cell)), 0), ny - 1)
        k = min(max(int(math.floor((x[q, 2] - lo[2]) / cell)), 0), nz - 1)
        best = math.inf
        sign = 0
        for corner in range(8):
            bx, by, bz = corner & 1, (corner >> 1) & 1, (corner >> 2) & 1
            stored = float(table[i + bx, j + by, k + bz])
            # NaN: not stored; a value within rounding of 0 does not tell the sign
            if stored != stored or abs(stored) <= 2.0 * rounding:
                continue
            dx = x[q, 0] - (lo[0] + (i + bx) * cell)
            dy = x[q, 1] - (lo[1] + (j + by) * cell)
            dz = x[q, 2] - (lo[2] + (k + bz) * cell)
            bound = abs(stored) + math.sqrt(dx * dx + dy * dy + dz * dz)
            if bound < best:
                best = bound
                sign = 1 if stored > 0.0 else -1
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
        self.build_seconds = time.perf_counter() - started

    @property
    def nbytes(self) -> int:
        return int(self._table.nbytes)

    def describe(self) -> dict:
        """Corners of the grid, corners stored, bytes and build seconds, for reports."""
        return {"corners": int(self._table.size), "stored_corners": self._stored, "bytes": self.nbytes,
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
        _settle(x, self._lo, self._cell, self._table, distance, ROUNDING, RELATIVE_ROUNDING, sign)
        return sign
