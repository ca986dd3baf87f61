"""The detail field ``d(x) = sum_i w_i phi(|x - c_i| / sigma)`` and its spatial lookup.

Everything here is in normalised coordinates (the bundle's ``centers`` and
``sigma_normalised``); the engine converts to and from world units.

Two interchangeable lookups answer the same queries:

- ``"grid"`` (default): a uniform grid of cell size about ``sigma`` over the
  centres, walked by numba-compiled loops. Each query visits the 8-27 cells its
  ball touches, so the cost per query is the number of centres in them.
- ``"kdtree"``: scipy's ``cKDTree.query_ball_point`` plus numpy, the reference
  the grid is checked and benchmarked against.

Both compute in float64 and agree to rounding (summation order differs).
"""

from __future__ import annotations

import math
import threading

import numba
import numba.extending
import numpy as np
import scipy.ndimage
from scipy.spatial import cKDTree

from .kernels import check_kernel, dphi_over_r, phi

INDEXES = ("grid", "kdtree")

# Queries per chunk: bounds the temporary memory of the kd-tree path (the
# neighbour lists) and of the float64 copies made for the grid path.
CHUNK_POINTS = 65536

# A dense grid needs one offset per cell; beyond this many cells the cell size
# grows past sigma (more centres per cell, same results).
MAX_GRID_CELLS = 1 << 22

# Cells along the longest side of the coarse grid behind nearest_center_lower_bound.
COARSE_CELLS = 128
# ...over the centres' bounding box grown by this share of its longest side (plus 2 sigma).
COARSE_PADDING = 0.25

KERNEL_CODES = {"quadratic": 0, "wendland-c2": 1}


@numba.njit(cache=True, nogil=True, inline="always")
def kernel_terms(r, kernel_code):
    """phi(r) and phi'(r) / r for one scaled radius r in [0, 1)."""
    s = 1.0 - r
    if kernel_code == 0:
        value = s * s
        factor = -2.0 * s / r if r > 0.0 else 0.0
    else:
        s2 = s * s
        value = s2 * s2 * (4.0 * r + 1.0)
        factor = -20.0 * s2 * s
    return value, factor


def _inverse_radius(inv_sigmas, k):
    """1 / sigma_k: ``inv_sigmas`` is one float for a field of one radius, else one per centre."""
    return inv_sigmas if np.ndim(inv_sigmas) == 0 else inv_sigmas[k]


@numba.extending.overload(_inverse_radius, inline="always")
def _inverse_radius_compiled(inv_sigmas, k):
    # a separate compilation for each: one radius keeps the loops as fast as before per-centre radii (a
    # per-centre load cost one radius's fields 14% of their value rate, bench/results/local-supports.md)
    if isinstance(inv_sigmas, numba.types.Array):
        return lambda inv_sigmas, k: inv_sigmas[k]
    return lambda inv_sigmas, k: inv_sigmas


def _radius_span(inv_sigmas, start, stop):
    """``inv_sigmas`` for centres start..stop-1: the one float, or the slice of the per-centre array."""
    return inv_sigmas if np.ndim(inv_sigmas) == 0 else inv_sigmas[start:stop]


@numba.extending.overload(_radius_span, inline="always")
def _radius_span_compiled(inv_sigmas, start, stop):
    if isinstance(inv_sigmas, numba.types.Array):
        return lambda inv_sigmas, start, stop: inv_sigmas[start:stop]
    return lambda inv_sigmas, start, stop: inv_sigmas


@numba.njit(cache=True, nogil=True, inline="always")
def _cell_range(coordinate, radius, origin, cell_size, dim):
    """Inclusive range of cells along one axis that a ball can touch; empty if lo > hi."""
    lo = math.floor((coordinate - radius - origin) / cell_size)
    hi = math.floor((coordinate + radius - origin) / cell_size)
    if hi < 0.0 or lo > dim - 1:
        return 1, 0
    return int(max(lo, 0.0)), int(min(hi, dim - 1.0))


# Reassociation lets LLVM vectorise the sums over a cell span (4 float64 lanes on AVX2): near the
# surface the evaluation is then 1.6x faster than a loop that branches on each centre
# (bench/results/query.md, session 8). Only the field's value and gradient use it: the rigorous
# bounds keep strict float semantics.
SPAN_FASTMATH = {"reassoc", "contract", "nsz", "arcp"}


@numba.njit(cache=True, nogil=True, fastmath=SPAN_FASTMATH)
def _span_sums(px, py, pz, cx, cy, cz, weights, inv_sigmas, start, stop, kernel_code):
    """sum_k w_k phi(|p - c_k| / sigma_k) and its gradient over centres start..stop-1.

    Branch-free (phi and phi' vanish beyond sigma_k, where s = 0); a quadratic cone's apex (r = 0) adds 0 to
    the gradient. The loop runs over slices from index 0: with a loop index numba cannot prove non-negative
    it checks every access for a negative index, and that check kept the loop from vectorising (a span of
    27 centres 17 -> 8 ns a centre, a long one 15 -> 3.5 ns; bench/results/query.md, session 12).
    """
    xs = cx[start:stop]
    ys = cy[start:stop]
    zs = cz[start:stop]
    ws = weights[start:stop]
    inv_span = _radius_span(inv_sigmas, start, stop)
    value = 0.0
    gx = 0.0
    gy = 0.0
    gz = 0.0
    for j in range(xs.shape[0]):
        dx = px - xs[j]
        dy = py - ys[j]
        dz = pz - zs[j]
        inv_sigma = _inverse_radius(inv_span, j)
        r = math.sqrt(dx * dx + dy * dy + dz * dz) * inv_sigma
        s = max(1.0 - r, 0.0)
        if kernel_code == 0:
            term = s * s
            factor = -2.0 * s / (r if r > 0.0 else 1.0)  # at r = 0 the offsets it multiplies are 0
        else:
            s2 = s * s
            term = s2 * s2 * (4.0 * r + 1.0)
            factor = -20.0 * s2 * s
        value += ws[j] * term
        scale = ws[j] * factor * (inv_sigma * inv_sigma)
        gx += scale * dx
        gy += scale * dy
        gz += scale * dz
    return value, gx, gy, gz


@numba.njit(cache=True, nogil=True)
def _grid_evaluate(points, coordinates, weights, inv_sigmas, cell_start, origin, cell_size, dims,
                   sigma, kernel_code, want_gradient, values, gradients):
    ny = dims[1]
    nz = dims[2]
    cx = coordinates[0]
    cy = coordinates[1]
    cz = coordinates[2]
    for q in range(points.shape[0]):
        px = points[q, 0]
        py = points[q, 1]
        pz = points[q, 2]
        x0, x1 = _cell_range(px, sigma, origin[0], cell_size, dims[0])
        y0, y1 = _cell_range(py, sigma, origin[1], cell_size, dims[1])
        z0, z1 = _cell_range(pz, sigma, origin[2], cell_size, dims[2])
        value = 0.0
        gx = 0.0
        gy = 0.0
        gz = 0.0
        for ix in range(x0, x1 + 1):
            for iy in range(y0, y1 + 1):
                row = (ix * ny + iy) * nz
                start = cell_start[row + z0]
                stop = cell_start[row + z1 + 1]
                # the same sums with and without the gradient (a value-only loop is faster but rounds
                # differently): a value query and a gradient query answer the same distance bit for bit
                span, sx, sy, sz = _span_sums(px, py, pz, cx, cy, cz, weights, inv_sigmas, start, stop, kernel_code)
                value += span
                gx += sx
                gy += sy
                gz += sz
        values[q] = value
        if want_gradient:
            gradients[q, 0] = gx
            gradients[q, 1] = gy
            gradients[q, 2] = gz


@numba.njit(cache=True, nogil=True)
def _grid_weight_sum(points, radii, coordinates, abs_weights, cell_start, origin, cell_size, dims, out):
    ny = dims[1]
    nz = dims[2]
    for q in range(points.shape[0]):
        px = points[q, 0]
        py = points[q, 1]
        pz = points[q, 2]
        radius = radii[q]
        r2 = radius * radius
        x0, x1 = _cell_range(px, radius, origin[0], cell_size, dims[0])
        y0, y1 = _cell_range(py, radius, origin[1], cell_size, dims[1])
        z0, z1 = _cell_range(pz, radius, origin[2], cell_size, dims[2])
        total = 0.0
        for ix in range(x0, x1 + 1):
            for iy in range(y0, y1 + 1):
                row = (ix * ny + iy) * nz
                for k in range(cell_start[row + z0], cell_start[row + z1 + 1]):
                    dx = px - coordinates[0, k]
                    dy = py - coordinates[1, k]
                    dz = pz - coordinates[2, k]
                    if dx * dx + dy * dy + dz * dz <= r2:
                        total += abs_weights[k]
        out[q] = total


@numba.njit(cache=True, nogil=True, inline="always")
def _max_abs_dphi_between(r_lo, r_hi, kernel_code):
    """max |phi'(r)| for r in [r_lo, r_hi] (0 <= r_lo < 1)."""
    if kernel_code == 0:
        return 2.0 * (1.0 - r_lo)  # |phi'| = 2 (1 - r), decreasing
    peak = 0.25  # |phi'| = 20 r (1 - r)^3 rises to r = 1/4, then falls
    r = peak if r_lo <= peak <= r_hi else (r_hi if r_hi < peak else r_lo)
    s = 1.0 - r
    return 20.0 * r * s * s * s


@numba.njit(cache=True, nogil=True, inline="always")
def _max_hessian_between(r_lo, r_hi, kernel_code):
    """max over r in [r_lo, r_hi] of max(|phi''(r)|, |phi'(r) / r|), the Hessian norm of phi(|x| / sigma) x sigma^2.

    Infinite for the quadratic kernel when the range reaches its centre (a cone).
    """
    if kernel_code == 0:
        if r_lo <= 0.0:
            return math.inf
        return max(2.0, 2.0 * (1.0 - r_lo) / r_lo)  # phi'' = 2, |phi' / r| = 2 (1 - r) / r
    # phi'' = 20 (1 - r)^2 (4 r - 1) and phi' / r = -20 (1 - r)^3; |4 r - 1| is convex
    s = 1.0 - r_lo
    return 20.0 * s * s * max(s, abs(4.0 * r_lo - 1.0), abs(4.0 * r_hi - 1.0))


# The bounds' sums may be reordered too (what lets them vectorise), for a price that is accounted for: any
# order of summing n terms is within (n - 1) u of the exact sum of their magnitudes (u = 2^-53), so
# inflating each sum of magnitudes by BOUND_SUM_SLACK, and the gradient's norm by BOUND_SUM_SLACK times the
# slope sum (which bounds the sum of the gradient terms' magnitudes), keeps the bounds rigorous for up to
# 10^6 centres within reach of one point. No flag that assumes away NaN or inf: the quadratic kernel's
# cone makes the Taylor bound inf (or NaN) on purpose.
BOUND_FASTMATH = {"reassoc", "contract", "nsz"}
BOUND_SUM_SLACK = 1e-9
INF_BITS = np.int64(0x7FF0000000000000)  # +inf as float64 bits


@numba.njit(cache=True, nogil=True, fastmath=BOUND_FASTMATH)
def _span_bound_sums(px, py, pz, rho, reach2, cx, cy, cz, weights, abs_weights, inv_sigmas, start, stop,
                     kernel_code):
    """The pieces of the gradient bound on the ball B(p, rho) over centres start..stop-1.

    Returns the slope sum, the Hessian sum, the squared distance to the nearest centre of the span (inf for
    none) and the gradient of d at p. Branch-free, over slices from index 0 (see :func:`_span_sums`): each
    centre's terms are computed and selected, so that the loop vectorises.
    """
    xs = cx[start:stop]
    ys = cy[start:stop]
    zs = cz[start:stop]
    ws = weights[start:stop]
    aws = abs_weights[start:stop]
    inv_span = _radius_span(inv_sigmas, start, stop)
    slope_total = 0.0
    hessian_total = 0.0
    gx = 0.0
    gy = 0.0
    gz = 0.0
    for j in range(xs.shape[0]):
        dx = px - xs[j]
        dy = py - ys[j]
        dz = pz - zs[j]
        d2 = dx * dx + dy * dy + dz * dz
        within = d2 < reach2
        distance = math.sqrt(d2)
        inv_sigma = _inverse_radius(inv_span, j)
        r_lo = max(distance - rho, 0.0) * inv_sigma
        r_hi = min((distance + rho) * inv_sigma, 1.0)
        r = distance * inv_sigma
        s = max(1.0 - r, 0.0)
        if kernel_code == 0:
            factor = -2.0 * s / (r if r > 0.0 else 1.0)  # at r = 0 the offsets it multiplies are 0
        else:
            factor = -20.0 * s * s * s
        reached = within and r_lo < 1.0
        slope = _max_abs_dphi_between(r_lo, r_hi, kernel_code)
        hessian = _max_hessian_between(r_lo, r_hi, kernel_code)
        slope_total += aws[j] * slope * inv_sigma if reached else 0.0
        hessian_total += aws[j] * hessian * (inv_sigma * inv_sigma) if reached else 0.0
        scale = ws[j] * factor * (inv_sigma * inv_sigma) if reached else 0.0
        gx += scale * dx
        gy += scale * dy
        gz += scale * dz
    # in a loop of its own the nearest costs less than in the one above (bench/results/query.md, session 13)
    nearest2 = _span_nearest2(px, py, pz, cx, cy, cz, start, stop)
    return slope_total, hessian_total, nearest2, gx, gy, gz


@numba.njit(cache=True, nogil=True, fastmath=BOUND_FASTMATH)
def _span_nearest2(px, py, pz, cx, cy, cz, start, stop):
    """The least squared distance from p to the centres start..stop-1 (inf for none), exactly.

    Taken as the least bit pattern: for floats >= 0 the order of their bits as integers is theirs, so the
    minimum is exact, and an integer minimum vectorises where a float one (NaN rules) does not.
    """
    xs = cx[start:stop]
    ys = cy[start:stop]
    zs = cz[start:stop]
    nearest_bits = INF_BITS
    for j in range(xs.shape[0]):
        dx = px - xs[j]
        dy = py - ys[j]
        dz = pz - zs[j]
        bits = np.float64(dx * dx + dy * dy + dz * dz).view(np.int64)
        nearest_bits = bits if bits < nearest_bits else nearest_bits
    return np.int64(nearest_bits).view(np.float64)


@numba.njit(cache=True, nogil=True)
def _grid_nearest(points, reaches, coordinates, cell_start, origin, cell_size, dims, out):
    """Distance from each point to its nearest centre when that is below the point's reach, else inf."""
    ny = dims[1]
    nz = dims[2]
    cx = coordinates[0]
    cy = coordinates[1]
    cz = coordinates[2]
    for q in range(points.shape[0]):
        reach = reaches[q]
        reach2 = reach * reach
        px = points[q, 0]
        py = points[q, 1]
        pz = points[q, 2]
        x0, x1 = _cell_range(px, reach, origin[0], cell_size, dims[0])
        y0, y1 = _cell_range(py, reach, origin[1], cell_size, dims[1])
        z0, z1 = _cell_range(pz, reach, origin[2], cell_size, dims[2])
        nearest2 = math.inf
        for ix in range(x0, x1 + 1):
            for iy in range(y0, y1 + 1):
                row = (ix * ny + iy) * nz
                nearest2 = min(nearest2, _span_nearest2(px, py, pz, cx, cy, cz, cell_start[row + z0],
                                                        cell_start[row + z1 + 1]))
        out[q] = math.sqrt(nearest2) if nearest2 < reach2 else math.inf


@numba.njit(cache=True, nogil=True)
def _grid_gradient_bound(points, radii, coordinates, weights, abs_weights, inv_sigmas, cell_start, origin, cell_size,
                         dims, sigma, kernel_code, out, nearest_out, terms_out):
    ny = dims[1]
    nz = dims[2]
    cx = coordinates[0]
    cy = coordinates[1]
    cz = coordinates[2]
    for q in range(points.shape[0]):
        px = points[q, 0]
        py = points[q, 1]
        pz = points[q, 2]
        rho = radii[q]
        reach = sigma + rho
        reach2 = reach * reach
        x0, x1 = _cell_range(px, reach, origin[0], cell_size, dims[0])
        y0, y1 = _cell_range(py, reach, origin[1], cell_size, dims[1])
        z0, z1 = _cell_range(pz, reach, origin[2], cell_size, dims[2])
        slope_total = 0.0
        hessian_total = 0.0
        nearest2 = math.inf
        gx = 0.0
        gy = 0.0
        gz = 0.0
        for ix in range(x0, x1 + 1):
            for iy in range(y0, y1 + 1):
                row = (ix * ny + iy) * nz
                start = cell_start[row + z0]
                stop = cell_start[row + z1 + 1]
                slope, hessian, near2, sx, sy, sz = _span_bound_sums(px, py, pz, rho, reach2, cx, cy, cz, weights,
                                                                     abs_weights, inv_sigmas, start, stop,
                                                                     kernel_code)
                slope_total += slope
                hessian_total += hessian
                nearest2 = min(nearest2, near2)
                gx += sx
                gy += sy
                gz += sz
        slope_total *= 1.0 + BOUND_SUM_SLACK
        hessian_total *= 1.0 + BOUND_SUM_SLACK
        gradient_norm = math.sqrt(gx * gx + gy * gy + gz * gz) + BOUND_SUM_SLACK * slope_total
        # |grad d(y)| <= |grad d(x)| + |y - x| max ||Hess d|| on the ball
        taylor_bound = gradient_norm + hessian_total * rho
        # written out: a NaN Taylor bound (inf * 0, quadratic cone at radius 0) must lose
        out[q] = taylor_bound if taylor_bound < slope_total else slope_total
        nearest_out[q] = math.sqrt(nearest2) if nearest2 < reach2 else math.inf
        terms_out[q, 0] = slope_total
        terms_out[q, 1] = gradient_norm
        terms_out[q, 2] = hessian_total


@numba.njit(cache=True, nogil=True, fastmath=BOUND_FASTMATH)
def _span_ball_range(px, py, pz, rho, cx, cy, cz, weights, inv_sigmas, start, stop, kernel_code):
    """Bounds of centres start..stop-1's terms on the ball B(p, rho), and their reached |w| (for the slack).

    phi decreases on [0, 1], so over the ball a centre's term lies between its weight times phi at the ball's
    nearest point to it and at its farthest; each term is bounded on its own, whatever the signs of the
    others. Branch-free over slices from 0 (see :func:`_span_sums`).
    """
    xs = cx[start:stop]
    ys = cy[start:stop]
    zs = cz[start:stop]
    ws = weights[start:stop]
    inv_span = _radius_span(inv_sigmas, start, stop)
    low = 0.0
    high = 0.0
    mass = 0.0
    for j in range(xs.shape[0]):
        dx = px - xs[j]
        dy = py - ys[j]
        dz = pz - zs[j]
        distance = math.sqrt(dx * dx + dy * dy + dz * dz)
        inv_sigma = _inverse_radius(inv_span, j)
        near = max(distance - rho, 0.0) * inv_sigma
        far = (distance + rho) * inv_sigma
        s_near = max(1.0 - near, 0.0)
        s_far = max(1.0 - far, 0.0)
        if kernel_code == 0:
            phi_near = s_near * s_near
            phi_far = s_far * s_far
        else:
            phi_near = s_near * s_near * s_near * s_near * (4.0 * near + 1.0)
            phi_far = s_far * s_far * s_far * s_far * (4.0 * far + 1.0)
        at_near = ws[j] * phi_near
        at_far = ws[j] * phi_far
        low += min(at_near, at_far)
        high += max(at_near, at_far)
        mass += abs(ws[j]) if near < 1.0 else 0.0
    return low, high, mass


@numba.njit(cache=True, nogil=True)
def _grid_ball_range(points, radii, coordinates, weights, inv_sigmas, cell_start, origin, cell_size, dims, sigma,
                     kernel_code, low_out, high_out):
    ny = dims[1]
    nz = dims[2]
    cx = coordinates[0]
    cy = coordinates[1]
    cz = coordinates[2]
    for q in range(points.shape[0]):
        px = points[q, 0]
        py = points[q, 1]
        pz = points[q, 2]
        rho = radii[q]
        reach = sigma + rho
        x0, x1 = _cell_range(px, reach, origin[0], cell_size, dims[0])
        y0, y1 = _cell_range(py, reach, origin[1], cell_size, dims[1])
        z0, z1 = _cell_range(pz, reach, origin[2], cell_size, dims[2])
        low = 0.0
        high = 0.0
        mass = 0.0
        for ix in range(x0, x1 + 1):
            for iy in range(y0, y1 + 1):
                row = (ix * ny + iy) * nz
                span_low, span_high, span_mass = _span_ball_range(px, py, pz, rho, cx, cy, cz, weights, inv_sigmas,
                                                                  cell_start[row + z0], cell_start[row + z1 + 1],
                                                                  kernel_code)
                low += span_low
                high += span_high
                mass += span_mass
        # every term is at most |w| in size: any rounding of the terms and of their sum in any order stays
        # far below BOUND_SUM_SLACK x the reached weights
        low_out[q] = low - BOUND_SUM_SLACK * mass
        high_out[q] = high + BOUND_SUM_SLACK * mass


@numba.njit(cache=True, nogil=True)
def _grid_support(points, coordinates, inv_sigmas, cell_start, origin, cell_size, dims, sigma, out):
    ny = dims[1]
    nz = dims[2]
    for q in range(points.shape[0]):
        px = points[q, 0]
        py = points[q, 1]
        pz = points[q, 2]
        x0, x1 = _cell_range(px, sigma, origin[0], cell_size, dims[0])
        y0, y1 = _cell_range(py, sigma, origin[1], cell_size, dims[1])
        z0, z1 = _cell_range(pz, sigma, origin[2], cell_size, dims[2])
        inside = False
        for ix in range(x0, x1 + 1):
            if inside:
                break
            for iy in range(y0, y1 + 1):
                if inside:
                    break
                row = (ix * ny + iy) * nz
                for k in range(cell_start[row + z0], cell_start[row + z1 + 1]):
                    dx = px - coordinates[0, k]
                    dy = py - coordinates[1, k]
                    dz = pz - coordinates[2, k]
                    # the evaluation's own test (r < 1), so the mask is exactly where a term is non-zero
                    if math.sqrt(dx * dx + dy * dy + dz * dz) * _inverse_radius(inv_sigmas, k) < 1.0:
                        inside = True
                        break
        out[q] = inside


@numba.njit(cache=True, nogil=True)
def _coarse_lower_bound(points, lo, hi, cell, dims, distances, box_lo, box_hi, out):
    """``out[i]``: max(D(cell of x) - |x - cell centre|, distance from x to the centres' box, 0); see
    :meth:`DetailField.nearest_center_lower_bound`."""
    index = np.empty(3, dtype=np.int64)
    for i in range(points.shape[0]):
        outside = 0.0
        to_centre = 0.0
        for axis in range(3):
            x = points[i, axis]
            gap = x - min(max(x, box_lo[axis]), box_hi[axis])
            outside += gap * gap
            cell_index = min(np.int64(math.floor((min(max(x, lo[axis]), hi[axis]) - lo[axis]) / cell)),
                             dims[axis] - 1)
            index[axis] = cell_index
            offset = x - (lo[axis] + (cell_index + 0.5) * cell)
            to_centre += offset * offset
        lower = distances[index[0], index[1], index[2]] - math.sqrt(to_centre)
        out[i] = max(max(lower, math.sqrt(outside)), 0.0)


class GridLookup:
    """A grid-indexed :class:`DetailField`'s compiled loops, called on arrays already checked.

    For callers that run them many times on a few points each (the compiled ray march): the field's
    own methods check and chunk their inputs on every call, which on a march step of a few rays costs
    more than the loops. Every array is float64 and C-contiguous; ``points`` are finite.
    """

    def __init__(self, field: "DetailField"):
        if field.index != "grid" or not field.count:
            raise ValueError("a GridLookup needs a grid-indexed field with centres")
        self.sigma = field.sigma
        self._value_args = (field._coordinates, field.weights, field._loop_inv_sigmas, *field._grid_args(),
                            field.sigma, KERNEL_CODES[field.kernel])
        self._bound_args = (field._coordinates, field.weights, field._abs_weights, field._loop_inv_sigmas,
                            *field._grid_args(), field.sigma, KERNEL_CODES[field.kernel])
        lo, hi, cell, dims, distances = field.coarse_distances()
        self._lower_args = (lo, hi, cell, dims, distances, field._tree.mins, field._tree.maxes)
        self._no_gradient = np.zeros((0, 3))

    def value_into(self, points: np.ndarray, out: np.ndarray) -> None:
        """``out[:] = d(points)``, as :meth:`DetailField.evaluate`."""
        _grid_evaluate(points, *self._value_args, False, out, self._no_gradient)

    def nearest_lower_bound_into(self, points: np.ndarray, out: np.ndarray) -> None:
        """``out[:]``: :meth:`DetailField.nearest_center_lower_bound`."""
        _coarse_lower_bound(points, *self._lower_args, out)

    def step_terms_into(self, points: np.ndarray, radii: np.ndarray, nearest: np.ndarray, terms: np.ndarray) -> None:
        """``nearest`` and ``terms`` of :meth:`DetailField.step_terms` on the balls ``B(points, radii)``."""
        _grid_gradient_bound(points, radii, *self._bound_args, np.empty(points.shape[0]), nearest, terms)


class DetailField:
    """Sum of compactly supported radial basis functions.

    ``d(x) = sum_i w_i phi(|x - c_i| / sigma_i)``; each term vanishes for
    ``|x - c_i| >= sigma_i``, so ``d = 0`` and ``grad d = 0`` outside the
    support (the union of the open balls ``B(c_i, sigma_i)``). One radius for
    every centre is the paper's field; per-centre radii let several support
    classes of similar size share one lookup (:class:`MultilevelDetail` merges
    such levels), at the cost of walking the cells of the largest.

    Parameters
    ----------
    centers : (N, 3) float
      RBF centres, normalised coordinates. ``N = 0`` gives ``d = 0``.
    weights : (N,) float
      RBF weights, normalised distance units (signed).
    sigma : float or (N,) float
      Support radius, normalised units, > 0: one for every centre, or one
      per centre.
    kernel : str
      One of ``lipsdf.service.core.kernels.KERNELS``.
    index : str
      ``"grid"`` (numba uniform grid, default) or ``"kdtree"`` (cKDTree
      baseline); both give the same results.
    """

    def __init__(self, centers, weights, sigma, kernel: str, index: str = "grid"):
        centers = np.asarray(centers, dtype=np.float64)
        weights = np.asarray(weights, dtype=np.float64)
        if centers.ndim != 2 or centers.shape[1] != 3:
            raise ValueError(f"centers must have shape (N, 3), got {centers.shape}")
        if weights.shape != (centers.shape[0],):
            raise ValueError(f"weights must have shape ({centers.shape[0]},), got {weights.shape}")
        if not (np.isfinite(centers).all() and np.isfinite(weights).all()):
            raise ValueError("centers and weights must be finite")
        given = np.asarray(sigma, dtype=np.float64)
        if given.ndim == 0:
            sigma = float(given)
            if not (np.isfinite(sigma) and sigma > 0.0):
                raise ValueError(f"sigma must be a positive finite number, got {sigma}")
            sigmas = np.full(centers.shape[0], sigma)
        else:
            if given.shape != (centers.shape[0],) or not given.size:
                raise ValueError(f"sigma must be a number or have shape ({centers.shape[0]},) with N > 0, "
                                 f"got {given.shape}")
            if not (np.isfinite(given).all() and (given > 0.0).all()):
                raise ValueError("every sigma must be a positive finite number")
            sigmas = given
            # the largest radius: how far every lookup must reach
            sigma = float(sigmas.max())
        self.uniform = bool(not sigmas.size or sigmas.min() == sigma)
        if index not in INDEXES:
            raise ValueError(f"unknown index {index!r}; expected one of {', '.join(INDEXES)}")
        self.kernel = check_kernel(kernel)
        self.sigma = sigma
        self.index = index
        self.count = int(centers.shape[0])
        self.abs_weight_total = float(np.abs(weights).sum())
        self._coarse = None  # (lo, hi, cell, dims, distances) for nearest_center_lower_bound, built on first use
        self._coarse_lock = threading.Lock()
        if index == "kdtree":
            self.centers = centers
            self.weights = weights
            self.sigmas = sigmas
        else:
            self._build_grid(centers, weights, sigmas)
        self._inv_sigmas = 1.0 / self.sigmas
        # what the compiled loops take: one float when every centre has the same radius
        self._loop_inv_sigmas = 1.0 / sigma if self.uniform else self._inv_sigmas
        # The kd-tree is built in both modes, over the centres in the lookup's order (its indices then address
        # self.sigmas): it answers nearest-centre distances at any range, where the grid is fast only for balls
        # of radius about sigma.
        self._tree = cKDTree(self.centers) if self.count else None

    def _build_grid(self, centers: np.ndarray, weights: np.ndarray, sigmas: np.ndarray) -> None:
        if self.count == 0:
            origin = np.zeros(3)
            cell_size = self.sigma
            dims = np.ones(3, dtype=np.int64)
        else:
            origin = centers.min(axis=0)
            extent = centers.max(axis=0) - origin
            cell_size = self.sigma
            cells_needed = np.prod(np.floor(extent / cell_size) + 1.0)
            if cells_needed > MAX_GRID_CELLS:
                cell_size *= float(np.cbrt(cells_needed / MAX_GRID_CELLS)) * 1.01
            dims = (np.floor(extent / cell_size) + 1).astype(np.int64)
        cells = np.minimum(np.floor((centers - origin) / cell_size).astype(np.int64), dims - 1)
        linear = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
        order = np.argsort(linear, kind="stable")
        counts = np.bincount(linear, minlength=int(np.prod(dims)))
        # one row per axis, so a cell span's coordinates are contiguous and its sums vectorise
        self._coordinates = np.ascontiguousarray(centers[order].T)
        self.centers = self._coordinates.T
        self.weights = np.ascontiguousarray(weights[order])
        self.sigmas = np.ascontiguousarray(sigmas[order])
        self._abs_weights = np.abs(self.weights)
        self._cell_start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self._origin = origin.astype(np.float64)
        self._cell_size = float(cell_size)
        self._dims = dims

    def _grid_args(self):
        return self._cell_start, self._origin, self._cell_size, self._dims

    @staticmethod
    def _check_points(points) -> np.ndarray:
        points = np.asarray(points)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"points must have shape (n, 3), got {points.shape}")
        if not np.isfinite(points).all():
            raise ValueError("points must be finite")
        return points

    @staticmethod
    def _check_radii(radius, n: int) -> np.ndarray:
        radii = np.broadcast_to(np.asarray(radius, dtype=np.float64), (n,))
        if not (np.isfinite(radii).all() and (radii >= 0.0).all()):
            raise ValueError("radius must be finite and non-negative")
        return radii

    @staticmethod
    def _chunks(points: np.ndarray):
        """Yield (start, stop, contiguous float64 copy of points[start:stop])."""
        for start in range(0, points.shape[0], CHUNK_POINTS):
            stop = min(start + CHUNK_POINTS, points.shape[0])
            yield start, stop, np.ascontiguousarray(points[start:stop], dtype=np.float64)

    def evaluate(self, points, gradient: bool = False):
        """Detail field value (and gradient) at points.

        Parameters
        ----------
        points : (n, 3) float
          Query points, normalised coordinates, finite.
        gradient : bool
          Also return ``grad d``.

        Returns
        -------
        values : (n,) float64
          ``d(x)``, normalised distance units (signed like F: adding it to
          the network's value gives F).
        gradients : (n, 3) float64
          ``grad d(x)`` (unit-free), only when ``gradient`` is true. At a
          quadratic kernel's centre (a cone) the term contributes 0.
        """
        points = self._check_points(points)
        n = points.shape[0]
        values = np.zeros(n)
        gradients = np.zeros((n, 3)) if gradient else np.zeros((0, 3))
        if self.count and n:
            for start, stop, chunk in self._chunks(points):
                grad_out = gradients[start:stop] if gradient else gradients
                if self.index == "grid":
                    _grid_evaluate(chunk, self._coordinates, self.weights, self._loop_inv_sigmas, *self._grid_args(),
                                   self.sigma,
                                   KERNEL_CODES[self.kernel], gradient, values[start:stop], grad_out)
                else:
                    self._kdtree_evaluate(chunk, gradient, values[start:stop], grad_out)
        return (values, gradients) if gradient else values

    def _kdtree_pairs(self, chunk: np.ndarray, radius) -> tuple[np.ndarray, np.ndarray]:
        """(query index, centre index) of every pair with |x - c| <= radius."""
        neighbours = self._tree.query_ball_point(chunk, radius, return_sorted=False)
        lengths = np.fromiter((len(n) for n in neighbours), dtype=np.int64, count=len(neighbours))
        centre_index = np.fromiter((i for n in neighbours for i in n), dtype=np.int64, count=int(lengths.sum()))
        query_index = np.repeat(np.arange(len(chunk)), lengths)
        return query_index, centre_index

    def _kdtree_evaluate(self, chunk, gradient, values_out, gradients_out) -> None:
        query_index, centre_index = self._kdtree_pairs(chunk, self.sigma)
        offsets = chunk[query_index] - self.centers[centre_index]
        r = np.sqrt(np.einsum("ij,ij->i", offsets, offsets)) * self._inv_sigmas[centre_index]
        inside = r < 1.0
        query_index, centre_index, offsets, r = (
            query_index[inside], centre_index[inside], offsets[inside], r[inside])
        w = self.weights[centre_index]
        values_out[:] = np.bincount(query_index, w * phi(r, self.kernel), minlength=len(chunk))
        if gradient:
            scale = w * dphi_over_r(r, self.kernel) * self._inv_sigmas[centre_index] ** 2
            for axis in range(3):
                gradients_out[:, axis] = np.bincount(query_index, scale * offsets[:, axis], minlength=len(chunk))

    def support_mask(self, points) -> np.ndarray:
        """Which points lie in the support (some centre c_i strictly within its sigma_i).

        Parameters
        ----------
        points : (n, 3) float
          Normalised coordinates.

        Returns
        -------
        inside : (n,) bool
          False means ``d`` and ``grad d`` vanish at the point.
        """
        points = self._check_points(points)
        n = points.shape[0]
        out = np.zeros(n, dtype=bool)
        if not (self.count and n):
            return out
        for start, stop, chunk in self._chunks(points):
            if self.index == "grid":
                _grid_support(chunk, self._coordinates, self._loop_inv_sigmas, *self._grid_args(), self.sigma,
                              out[start:stop])
            elif self.uniform:
                nearest, _ = self._tree.query(chunk, k=1)
                out[start:stop] = nearest < self.sigma
            else:
                query_index, centre_index = self._within_support(chunk)
                out[start + query_index] = True
        return out

    def nearest_center_distance(self, points, reach=None) -> np.ndarray:
        """Distance from each point to its nearest centre (inf when N = 0).

        ``d`` vanishes with its gradient on the open ball of radius
        ``distance - sigma`` around the point (sigma the largest radius), where
        ``F = f`` is 1-Lipschitz.

        Parameters
        ----------
        points : (n, 3) float
          Normalised coordinates.
        reach : float or (n,) float, optional
          Only distances below it are wanted: the others come back inf. Far
          cheaper for points far from every centre (the grid walks the cells
          within reach; a k-d tree's nearest-neighbour search over centres on
          a surface visits many leaves from afar, 150 us a point on the
          bunny's 300k centres).

        Returns
        -------
        distances : (n,) float64
          Normalised units.
        """
        points = self._check_points(points)
        if not self.count:
            return np.full(points.shape[0], np.inf)
        if reach is None:
            distances, _ = self._tree.query(np.asarray(points, dtype=np.float64), k=1)
            return distances
        reaches = self._check_radii(reach, points.shape[0])
        if self.index != "grid":
            distances, _ = self._tree.query(np.asarray(points, dtype=np.float64), k=1,
                                            distance_upper_bound=float(reaches.max(initial=0.0)))
            return np.where(distances < reaches, distances, np.inf)
        out = np.empty(points.shape[0])
        for start, stop, chunk in self._chunks(points):
            _grid_nearest(chunk, np.ascontiguousarray(reaches[start:stop]), self._coordinates, *self._grid_args(),
                          out[start:stop])
        return out

    def neighbour_count(self, points) -> np.ndarray:
        """(n,) int64: centres whose support holds each point (the non-zero terms a query there sums)."""
        points = self._check_points(points)
        if not self.count:
            return np.zeros(points.shape[0], dtype=np.int64)
        if self.uniform:
            return np.asarray(self._tree.query_ball_point(np.asarray(points, np.float64), self.sigma,
                                                          return_length=True), dtype=np.int64)
        counts = np.zeros(points.shape[0], dtype=np.int64)
        for start, _, chunk in self._chunks(points):
            query_index, _ = self._within_support(chunk)
            counts[start:start + len(chunk)] = np.bincount(query_index, minlength=len(chunk))
        return counts

    def _within_support(self, chunk: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(query index, centre index) of every pair with |x - c_i| < sigma_i."""
        query_index, centre_index = self._kdtree_pairs(chunk, self.sigma)
        distance = np.linalg.norm(chunk[query_index] - self.centers[centre_index], axis=1)
        inside = distance * self._inv_sigmas[centre_index] < 1.0
        return query_index[inside], centre_index[inside]

    def gradient_bound(self, points, radius) -> np.ndarray:
        """Rigorous upper bound of ``|grad d|`` on each closed ball ``B(x, radius)``.

        The smaller of two bounds, both over the scaled radii ``r`` the ball
        can reach, ``[(|x - c| - radius) / sigma_c, (|x - c| + radius) / sigma_c]``:

        - slopes: each centre ``c`` contributes ``|w| max |phi'(r)| / sigma_c``;
          with one radius this never exceeds ``MAX_ABS_DPHI[kernel] / sigma *
          local_weight_sum(x, sigma + radius)`` and is usually about half of it;
        - Taylor: ``|grad d(x)| + radius * sum |w| max(|phi''|, |phi' / r|) / sigma_c^2``
          (the second factor bounds the Hessian's norm on the ball), far
          tighter on the small balls of the last sphere-tracing steps; not
          available for the quadratic kernel on a ball that holds a centre (a
          cone).

        Zero when no centre is within ``sigma + radius``.

        Parameters
        ----------
        points : (n, 3) float
          Ball centres, normalised coordinates.
        radius : float or (n,) float
          Ball radii, normalised units, >= 0.

        Returns
        -------
        bounds : (n,) float64
          Unit-free; ``1 + bound`` bounds ``|grad F|`` on the ball.
        """
        return self.step_bound(points, radius)[0]

    def step_bound(self, points, radius) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`gradient_bound` and, from the same pass, the nearest centre within ``sigma + radius``.

        Returns
        -------
        bounds : (n,) float64
          As :meth:`gradient_bound`.
        nearest : (n,) float64
          Exact distance to the nearest centre when it lies within ``sigma +
          radius``, else inf (normalised units).
        """
        bounds, nearest, _ = self.step_terms(points, radius)
        return bounds, nearest

    def step_terms(self, points, radius) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The pieces of :meth:`gradient_bound`, for callers that pick their own ball.

        Returns
        -------
        bounds : (n,) float64
          As :meth:`gradient_bound`.
        nearest : (n,) float64
          As :meth:`step_bound`.
        terms : (n, 3) float64
          Per point: the slope bound on ``B(x, radius)``, ``|grad d(x)|``
          (rounded up by ``BOUND_SUM_SLACK`` times the slope bound, for the
          sums' rounding) and the bound on the Hessian's norm on ``B(x,
          radius)`` (inf for the quadratic kernel's cone), so that ``|grad d|
          <= terms[1] + H r`` on every smaller ball ``B(x, r)``, r <= radius.
        """
        points = self._check_points(points)
        radii = self._check_radii(radius, points.shape[0])
        out = np.zeros(points.shape[0])
        nearest = np.full(points.shape[0], np.inf)
        terms = np.zeros((points.shape[0], 3))
        if not (self.count and points.shape[0]):
            return out, nearest, terms
        for start, stop, chunk in self._chunks(points):
            chunk_radii = np.ascontiguousarray(radii[start:stop])
            if self.index == "grid":
                _grid_gradient_bound(chunk, chunk_radii, self._coordinates, self.weights, self._abs_weights,
                                     self._loop_inv_sigmas, *self._grid_args(), self.sigma, KERNEL_CODES[self.kernel],
                                     out[start:stop], nearest[start:stop], terms[start:stop])
            else:
                out[start:stop], terms[start:stop] = self._kdtree_gradient_bound(chunk, chunk_radii)
                distance, _ = self._tree.query(chunk, k=1)
                nearest[start:stop] = np.where(distance < self.sigma + chunk_radii, distance, np.inf)
        return out, nearest, terms

    def nearest_center_lower_bound(self, points) -> np.ndarray:
        """A cheap lower bound on the distance from each point to the nearest centre.

        From a grid over the padded bounding box of the centres, built on
        first use: D(cell centre), a lower bound on the distance from each cell
        centre to the centres (Euclidean distance transform of the occupied
        cells, minus half a cell diagonal), and ``|x - c| >= D(cell centre) -
        |x - cell centre|``; never less than the distance to the centres'
        bounding box. Lets far-field steps skip the exact lookup.

        Parameters
        ----------
        points : (n, 3) float
          Normalised coordinates.

        Returns
        -------
        lower : (n,) float64
          Normalised units, >= 0 (inf when N = 0).
        """
        points = np.asarray(self._check_points(points), dtype=np.float64)
        if not self.count:
            return np.full(points.shape[0], np.inf)
        lo, hi, cell, dims, distances = self.coarse_distances()
        lower = np.empty(points.shape[0])
        # one compiled pass: the march asks this of every step's few points, where numpy's calls cost more than
        # the arithmetic (the same operations in the same order as the array form it replaced, bit for bit)
        _coarse_lower_bound(np.ascontiguousarray(points), lo, hi, cell, dims, distances, self._tree.mins,
                            self._tree.maxes, lower)
        return lower

    def coarse_distances(self):
        """(lo, hi, cell, dims, distances): the grid of :meth:`nearest_center_lower_bound`, built on first use."""
        with self._coarse_lock:
            if self._coarse is None:
                self._coarse = self._build_coarse_distances()
        return self._coarse

    def _build_coarse_distances(self):
        # padded so that queries around the model (rays, clearance) fall inside it
        padding = COARSE_PADDING * float(np.max(self._tree.maxes - self._tree.mins)) + 2.0 * self.sigma
        lo = self._tree.mins.astype(np.float64) - padding
        hi = self._tree.maxes.astype(np.float64) + padding
        extent = np.maximum(hi - lo, 1e-9)
        cell = float(extent.max()) / COARSE_CELLS
        dims = np.maximum(np.ceil(extent / cell).astype(np.int64), 1)
        occupied = np.zeros(tuple(dims), dtype=bool)
        index = np.minimum(np.floor((self._tree.data - lo) / cell).astype(np.int64), dims - 1)
        occupied[index[:, 0], index[:, 1], index[:, 2]] = True
        # cell-centre to occupied-cell-centre distances; a centre lies within
        # half a cell diagonal of its cell's centre, hence the subtraction
        between = scipy.ndimage.distance_transform_edt(~occupied) * cell
        distances = np.maximum(between - 0.5 * np.sqrt(3.0) * cell, 0.0)
        return lo, hi, cell, dims, distances

    def _kdtree_gradient_bound(self, chunk: np.ndarray, radii: np.ndarray) -> np.ndarray:
        query_index, centre_index = self._kdtree_pairs(chunk, self.sigma + radii)
        distance = np.linalg.norm(chunk[query_index] - self.centers[centre_index], axis=1)
        rho = radii[query_index]
        inv_sigma = self._inv_sigmas[centre_index]
        r_lo = np.maximum(distance - rho, 0.0) * inv_sigma
        r_hi = np.minimum((distance + rho) * inv_sigma, 1.0)
        if self.kernel == "quadratic":
            slope = 2.0 * np.clip(1.0 - r_lo, 0.0, None)
            with np.errstate(divide="ignore"):
                hessian = np.where(r_lo > 0.0, np.maximum(2.0, 2.0 * (1.0 - r_lo) / np.where(r_lo > 0, r_lo, 1.0)),
                                   np.inf)
        else:
            r = np.where(r_hi < 0.25, r_hi, np.where(r_lo > 0.25, r_lo, 0.25))
            slope = 20.0 * r * np.clip(1.0 - r, 0.0, None) ** 3
            s = 1.0 - r_lo
            hessian = 20.0 * s * s * np.maximum(s, np.maximum(np.abs(4.0 * r_lo - 1.0), np.abs(4.0 * r_hi - 1.0)))
        reached = r_lo < 1.0
        abs_w = np.abs(self.weights[centre_index])
        slopes = np.bincount(query_index, np.where(reached, abs_w * slope * inv_sigma, 0.0), minlength=len(chunk))
        hessians = np.zeros(len(chunk))
        np.add.at(hessians, query_index[reached], abs_w[reached] * hessian[reached] * inv_sigma[reached] ** 2)
        values, gradients = np.zeros(len(chunk)), np.zeros((len(chunk), 3))
        self._kdtree_evaluate(chunk, True, values, gradients)
        slopes *= 1.0 + BOUND_SUM_SLACK
        gradient_norm = np.linalg.norm(gradients, axis=1) + BOUND_SUM_SLACK * slopes
        hessian_bound = hessians * (1.0 + BOUND_SUM_SLACK)
        with np.errstate(invalid="ignore"):
            taylor = gradient_norm + hessian_bound * radii
        bounds = np.minimum(slopes, np.where(np.isnan(taylor), np.inf, taylor))
        return bounds, np.stack([slopes, gradient_norm, hessian_bound], axis=1)

    def ball_range(self, points, radius) -> tuple[np.ndarray, np.ndarray]:
        """Rigorous bounds of ``d`` on each closed ball ``B(x, radius)``: ``lower <= d(y) <= upper`` there.

        Each term ``w phi(|y - c| / sigma_c)`` is bounded on its own by its
        values at the ball's nearest and farthest points from ``c`` (phi
        decreases), so, unlike the slope and Taylor bounds of
        :meth:`gradient_bound`, oscillating weights cost nothing beyond their
        terms' own sizes: where a ball is large beside sigma, ``d(x) - radius
        * |grad d| bound`` is far looser than these. Rounding is accounted for
        (``BOUND_SUM_SLACK`` times the sum of the reached ``|w|``). Both are 0
        where no centre is within ``sigma + radius``.

        Parameters
        ----------
        points : (n, 3) float
          Ball centres, normalised coordinates.
        radius : float or (n,) float
          Ball radii, normalised units, >= 0.

        Returns
        -------
        lower, upper : (n,) float64
          Normalised distance units.
        """
        points = self._check_points(points)
        n = points.shape[0]
        radii = self._check_radii(radius, n)
        lower = np.zeros(n)
        upper = np.zeros(n)
        if not (self.count and n):
            return lower, upper
        for start, stop, chunk in self._chunks(points):
            chunk_radii = np.ascontiguousarray(radii[start:stop])
            if self.index == "grid":
                _grid_ball_range(chunk, chunk_radii, self._coordinates, self.weights, self._loop_inv_sigmas,
                                 *self._grid_args(), self.sigma, KERNEL_CODES[self.kernel], lower[start:stop],
                                 upper[start:stop])
            else:
                query_index, centre_index = self._kdtree_pairs(chunk, self.sigma + chunk_radii)
                distance = np.linalg.norm(chunk[query_index] - self.centers[centre_index], axis=1)
                inv_sigma = self._inv_sigmas[centre_index]
                near = np.maximum(distance - chunk_radii[query_index], 0.0) * inv_sigma
                far = (distance + chunk_radii[query_index]) * inv_sigma
                w = self.weights[centre_index]
                at_near = w * np.where(near < 1.0, phi(np.minimum(near, 1.0), self.kernel), 0.0)
                at_far = w * np.where(far < 1.0, phi(np.minimum(far, 1.0), self.kernel), 0.0)
                mass = np.bincount(query_index, np.where(near < 1.0, np.abs(w), 0.0), minlength=len(chunk))
                lower[start:stop] = (np.bincount(query_index, np.minimum(at_near, at_far), minlength=len(chunk))
                                     - BOUND_SUM_SLACK * mass)
                upper[start:stop] = (np.bincount(query_index, np.maximum(at_near, at_far), minlength=len(chunk))
                                     + BOUND_SUM_SLACK * mass)
        return lower, upper

    def local_weight_sum(self, points, radius) -> np.ndarray:
        """Sum of ``|w_i|`` over centres within ``radius`` of each point.

        With ``radius = sigma + rho`` this bounds ``|grad d|`` on the ball
        ``B(x, rho)``: ``|grad d| <= MAX_ABS_DPHI[kernel] / sigma * sum``.
        Centres at exactly ``radius`` are included (conservative).

        Parameters
        ----------
        points : (n, 3) float
          Normalised coordinates.
        radius : float or (n,) float
          Search radius per point, normalised units, >= 0. The cost grows with
          the number of grid cells the ball covers, so keep it near sigma.

        Returns
        -------
        sums : (n,) float64
          Normalised distance units.
        """
        points = self._check_points(points)
        n = points.shape[0]
        radii = self._check_radii(radius, n)
        out = np.zeros(n)
        if not (self.count and n):
            return out
        for start, stop, chunk in self._chunks(points):
            chunk_radii = np.ascontiguousarray(radii[start:stop])
            if self.index == "grid":
                _grid_weight_sum(chunk, chunk_radii, self._coordinates, self._abs_weights,
                                 *self._grid_args(), out[start:stop])
            else:
                query_index, centre_index = self._kdtree_pairs(chunk, chunk_radii)
                out[start:stop] = np.bincount(query_index, np.abs(self.weights[centre_index]),
                                              minlength=len(chunk))
        return out
