"""Fitting the detail field (paper sections 3.2-3.4).

Given the trained 1-Lipschitz network f and centres x_i on the surface:

1. project every centre onto f's zero set with safe steps and measure how far
   it moved; sigma = support_scale x the largest distance (section 3.3);
2. assemble the sparse SPD matrix ``A_ij = phi(|x_i - x_j| / sigma)``;
3. solve ``A w = -f(x_i)`` by conjugate gradients to a checked relative residual;
4. optionally prune small weights and isolated centres and re-solve (3.4);
5. bound |grad F| for F = f + d by a certified constant K.

Everything is in normalised coordinates.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numba
import numpy as np
import scipy.sparse
import scipy.sparse.linalg
from scipy.spatial import cKDTree

from lipsdf.service.core.detail import KERNEL_CODES, DetailField, kernel_terms
from lipsdf.service.core.bundle import CENTER_RANGE, CENTER_STEPS, quantise_centers
from lipsdf.service.core.kernels import MAX_ABS_DPHI, check_kernel, phi

from .sampling import cell_keys

# A field evaluator: points (n, 3) float32 -> (values (n,), gradients (n, 3)).
FieldFunction = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]
Progress = Callable[[float, str], None]


def plus_detail(field: FieldFunction, detail) -> FieldFunction:
    """``field + detail`` as a field function (values and gradients summed); ``detail`` evaluates like DetailField."""
    def summed(points: np.ndarray):
        value, gradient = field(points)
        detail_value, detail_gradient = detail.evaluate(points, gradient=True)
        return value + detail_value, gradient + detail_gradient

    return summed


class SolverError(RuntimeError):
    """Conjugate gradients did not reach the requested residual."""


@dataclass(frozen=True)
class Projection:
    """Result of projecting points onto f's zero set.

    Attributes
    ----------
    points : (n, 3) float64
      Final positions.
    distances : (n,) float64
      |start - final|, the distance each point moved.
    residual : (n,) float64
      |f| at the final positions.
    converged : (n,) bool
      |f| <= tolerance.
    steps : int
      Iterations run.
    """

    points: np.ndarray
    distances: np.ndarray
    residual: np.ndarray
    converged: np.ndarray
    steps: int


def project_to_zero_set(
    field: FieldFunction,
    points: np.ndarray,
    *,
    tolerance: float = 1e-6,
    max_steps: int = 200,
    newton_band: float = 1e-3,
    newton_cap: float = 2.0,
    step_bound: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
    on_step: Progress | None = None,
) -> Projection:
    """Move points onto the zero set of a Lipschitz field.

    A safe step ``x <- x - f grad f / |grad f|`` moves by |f|, the radius of a
    ball that holds no zero of a 1-Lipschitz f, so it can never cross the zero
    set (a plain Newton step ``f grad f / |grad f|^2`` can, and lands on far
    parts of the surface where |grad f| is small). Once |f| < ``newton_band``
    the step becomes Newton's, capped at ``newton_cap`` x |f|, for quadratic
    convergence without long jumps. Only unconverged points are evaluated.

    For a field that is not 1-Lipschitz (F = f + d), ``step_bound(points,
    radii)`` returns a bound Lambda on |grad F| in the balls B(point, radius);
    the safe step is then |F| / Lambda, which the ball of radius |F| contains.

    Parameters
    ----------
    field : callable
      (n, 3) float32 -> values (n,), gradients (n, 3).
    points : (n, 3) float
      Start positions.
    """
    start = np.asarray(points, dtype=np.float64)
    current = start.copy()
    values, gradients = field(current.astype(np.float32))
    values = values.astype(np.float64)
    active = np.abs(values) > tolerance
    steps = 0
    while active.any() and steps < max_steps:
        index = np.flatnonzero(active)
        value = values[index]
        grad = gradients[index].astype(np.float64)
        norm = np.linalg.norm(grad, axis=1)
        stalled = norm < 1e-12
        norm = np.where(stalled, 1.0, norm)
        magnitude = np.abs(value)
        safe = magnitude if step_bound is None else magnitude / step_bound(current[index], magnitude)
        newton = np.minimum(magnitude / norm, newton_cap * safe)
        length = np.where(magnitude < newton_band, newton, safe)
        current[index] -= (np.sign(value) * length / norm)[:, None] * grad * (~stalled)[:, None]
        new_values, new_gradients = field(current[index].astype(np.float32))
        values[index] = new_values
        gradients[index] = new_gradients
        active[index] = (np.abs(new_values) > tolerance) & ~stalled
        steps += 1
        if on_step is not None:
            on_step(steps / max_steps, f"{int(active.sum())} points left")
    residual = np.abs(values)
    return Projection(
        points=current,
        distances=np.linalg.norm(current - start, axis=1),
        residual=residual,
        converged=residual <= tolerance,
        steps=steps,
    )


@numba.njit(cache=True, inline="always")
def _phi(r, kernel_code):
    """phi(r), zero from r = 1 on."""
    return kernel_terms(r, kernel_code)[0] if r < 1.0 else 0.0


def _diagonal(kernel: str, regularisation, count: int) -> np.ndarray:
    """(count,) A_ii: phi(0) plus the regularisation (a number or one per centre, each >= 0)."""
    shift = np.broadcast_to(np.asarray(regularisation, dtype=np.float64), (count,))
    if not (shift >= 0.0).all():
        raise ValueError("regularisation must be >= 0 (one number, or one per centre)")
    return np.ascontiguousarray(float(phi(0.0, kernel)) + shift)


@numba.njit(parallel=True, cache=True)
def _grid_rows(centers, cells, order, cell_start, dims, sigmas, inv_sigmas, kernel_code, diagonal, upper, fill,
               indptr, indices, data):
    """Row i of A: the centres j in the 27 cells around centre i's within sigmas[j] (j >= i only if ``upper``).

    ``diagonal[i]`` is A_ii.

    With ``fill`` False only counts them into ``indptr[i + 1]``.
    """
    for i in numba.prange(centers.shape[0]):
        cx, cy, cz = cells[i, 0], cells[i, 1], cells[i, 2]
        slot = indptr[i] if fill else 0
        count = 0
        for ix in range(max(cx - 1, 0), min(cx + 2, dims[0])):
            for iy in range(max(cy - 1, 0), min(cy + 2, dims[1])):
                row = (ix * dims[1] + iy) * dims[2]
                for k in range(cell_start[row + max(cz - 1, 0)], cell_start[row + min(cz + 2, dims[2])]):
                    j = order[k]
                    if upper and j < i:
                        continue
                    dx = centers[i, 0] - centers[j, 0]
                    dy = centers[i, 1] - centers[j, 1]
                    dz = centers[i, 2] - centers[j, 2]
                    d2 = dx * dx + dy * dy + dz * dz
                    if d2 < sigmas[j] * sigmas[j]:
                        if fill:
                            indices[slot + count] = j
                            data[slot + count] = diagonal[i] if j == i else _phi(math.sqrt(d2) * inv_sigmas[j],
                                                                              kernel_code)
                        count += 1
        if not fill:
            indptr[i + 1] = count


# Most grid cells behind rbf_matrix; beyond it cells grow past sigma.
MAX_MATRIX_GRID_CELLS = 1 << 24


def rbf_matrix(centers: np.ndarray, sigma: float, kernel: str, *, upper: bool = False,
               column_sigmas: np.ndarray | None = None, regularisation=0.0) -> scipy.sparse.csr_matrix:
    """The sparse SPD interpolation matrix ``A_ij = phi(|x_i - x_j| / sigma)`` (or its upper triangle).

    With ``regularisation`` lambda (a number, or one per centre) the diagonal
    is ``phi(0) + lambda``: the Tikhonov system ``(A + diag(lambda)) w = rhs``
    (see :class:`RbfSystem`).

    With ``column_sigmas`` each basis function keeps its own support,
    ``A_ij = phi(|x_i - x_j| / sigma_j)`` (every ``sigma_j <= sigma``): no longer
    symmetric, so ``upper`` is refused.

    Built on all cores from a uniform grid of cells of side sigma (or more
    when the box would need over MAX_MATRIX_GRID_CELLS cells): one pass
    counts each row's neighbours, a second writes them into the CSR arrays.
    300k centres: 0.4 s, against 7 s for kd-tree pairs, numpy and a COO ->
    CSR conversion. Column indices within a row are not sorted.

    Parameters
    ----------
    centers : (n, 3) float
    upper : bool
      Only the diagonal and above (what :func:`symmetric_operator` takes).

    Returns
    -------
    A : (n, n) csr float64
    """
    centers = np.ascontiguousarray(centers, dtype=np.float64)
    count = len(centers)
    if column_sigmas is None:
        sigmas = np.full(count, float(sigma))
    else:
        sigmas = np.ascontiguousarray(column_sigmas, dtype=np.float64).ravel()
        if upper or sigmas.shape != (count,) or not (sigmas.max(initial=0.0) <= sigma
                                                      and sigmas.min(initial=1.0) > 0.0):
            raise ValueError("column_sigmas: one positive radius <= sigma per centre, and no upper triangle")
    low = centers.min(axis=0)
    extent = centers.max(axis=0) - low
    cell = max(sigma, float(np.prod(extent + sigma)) ** (1.0 / 3.0) / MAX_MATRIX_GRID_CELLS ** (1.0 / 3.0))
    cells = np.floor((centers - low) / cell).astype(np.int64)
    dims = cells.max(axis=0) + 1
    keys = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
    order = np.argsort(keys, kind="stable")
    cell_start = np.searchsorted(keys[order], np.arange(int(np.prod(dims)) + 1))
    code = KERNEL_CODES[check_kernel(kernel)]
    diagonal = _diagonal(kernel, regularisation, count)
    indptr = np.zeros(count + 1, dtype=np.int64)
    empty_i, empty_f = np.empty(0, dtype=np.int64), np.empty(0)
    inverse = 1.0 / sigmas
    _grid_rows(centers, cells, order, cell_start, dims, sigmas, inverse, code, diagonal, upper, False, indptr,
               empty_i, empty_f)
    np.cumsum(indptr, out=indptr)
    # 32-bit indices where they fit: the product streams a third less memory
    index_type = np.int32 if indptr[-1] < np.iinfo(np.int32).max else np.int64
    indices = np.empty(indptr[-1], dtype=index_type)
    data = np.empty(indptr[-1], dtype=np.float64)
    _grid_rows(centers, cells, order, cell_start, dims, sigmas, inverse, code, diagonal, upper, True, indptr,
               indices, data)
    return scipy.sparse.csr_matrix((data, indices, indptr.astype(index_type)), shape=(count, count))


@numba.njit(parallel=True, cache=True)
def _upper_matvec(indptr, indices, data, vector, bounds, parts):
    for part in numba.prange(bounds.shape[0] - 1):
        out = parts[part]
        out[:] = 0.0
        for i in range(bounds[part], bounds[part + 1]):
            xi = vector[i]
            total = 0.0
            for k in range(indptr[i], indptr[i + 1]):
                j = indices[k]
                a = data[k]
                total += a * vector[j]
                if j != i:
                    out[j] += a * xi
            out[i] += total


def symmetric_operator(upper) -> scipy.sparse.linalg.LinearOperator:
    """``A @ x`` for a symmetric A given by its upper triangle, on all cores.

    Each row of the triangle is read once and used twice (``y_i += a_ij x_j``
    and ``y_j += a_ij x_i``), so the product streams half the memory of the
    full matrix's (spot, 200k centres: 26 against 41 ms). Each thread adds
    into its own output over a share of the non-zeros; the shares are summed.

    Parameters
    ----------
    upper : (n, n) csr float64
      Diagonal and above, e.g. ``rbf_matrix(..., upper=True)``.
    """
    upper = scipy.sparse.csr_matrix(upper)
    count = upper.shape[0]
    shares = max(1, min(numba.get_num_threads(), count))
    bounds = np.searchsorted(upper.indptr, np.linspace(0, upper.nnz, shares + 1)).astype(np.int64)
    bounds[0], bounds[-1] = 0, count
    parts = np.empty((shares, count))
    indptr, indices, data = upper.indptr, upper.indices, upper.data

    def apply(vector):
        _upper_matvec(indptr, indices, data, np.ascontiguousarray(vector, dtype=np.float64).ravel(), bounds, parts)
        return parts.sum(axis=0)

    return scipy.sparse.linalg.LinearOperator(upper.shape, matvec=apply, rmatvec=apply, dtype=np.float64)


@numba.njit(parallel=True, cache=True)
def _apply_blocks(inverses, inverse_start, order, block_start, block_size, residual, out):
    for block in numba.prange(block_start.shape[0]):
        size = block_size[block]
        first = block_start[block]
        base = inverse_start[block]
        for row in range(size):
            total = 0.0
            for col in range(size):
                total += inverses[base + row * size + col] * residual[order[first + col]]
            out[order[first + row]] = total


@numba.njit(parallel=True, cache=True)
def _dense_blocks(centers, order, block_start, block_size, inv_sigma, kernel_code, diagonal, dense):
    """A's principal submatrix on each block's rows, padded with the identity to dense's size."""
    for number in numba.prange(block_start.shape[0]):
        size = block_size[number]
        first = block_start[number]
        for row in range(dense.shape[1]):
            for col in range(dense.shape[1]):
                dense[number, row, col] = 0.0
            if row >= size:
                dense[number, row, row] = 1.0
        for row in range(size):
            i = order[first + row]
            dense[number, row, row] = diagonal[i]
            for col in range(row + 1, size):
                j = order[first + col]
                dx = centers[i, 0] - centers[j, 0]
                dy = centers[i, 1] - centers[j, 1]
                dz = centers[i, 2] - centers[j, 2]
                value = _phi(math.sqrt(dx * dx + dy * dy + dz * dz) * inv_sigma, kernel_code)
                dense[number, row, col] = value
                dense[number, col, row] = value


@numba.njit(parallel=True, cache=True)
def _store_inverses(inverse, block_size, inverse_start, out):
    """Each padded inverse's leading block, symmetrised, into the flat store."""
    for number in numba.prange(inverse.shape[0]):
        size = block_size[number]
        base = inverse_start[number]
        for row in range(size):
            for col in range(size):
                out[base + row * size + col] = 0.5 * (inverse[number, row, col] + inverse[number, col, row])


# Blocks are inverted in groups padded to a multiple of this many rows.
BLOCK_PAD = 16


def block_jacobi(centers: np.ndarray, sigma: float, kernel: str, *, cell: float | None = None,
                 max_block: int = 96, regularisation=0.0) -> scipy.sparse.linalg.LinearOperator:
    """SPD block-Jacobi preconditioner for conjugate gradients on an RBF matrix.

    The small eigenvalues of an RBF interpolation matrix belong to modes that
    oscillate at the scale of the centre spacing, which are local: inverting
    the diagonal blocks of spatially compact groups of centres (grid cells of
    side ``cell``, split to at most ``max_block`` centres) removes most of the
    ill-conditioning that close centres cause. Each block is a principal
    submatrix of the SPD matrix :func:`rbf_matrix` builds, computed here from
    the coordinates, so it is SPD and so is the preconditioner. Blocks are
    inverted in groups of similar size (padding every block to the largest
    made inversion 3x slower).

    Parameters
    ----------
    centers : (n, 3) float
      The centres, in the order of the matrix's rows.
    sigma : float
      Support radius (normalised).
    kernel : str
    cell : float, optional
      Grid cell side (normalised); default sigma, which works well.
    regularisation : float or (n,) float
      Added to the diagonal, as in :func:`rbf_matrix`.

    Returns
    -------
    M : LinearOperator
      Applies the block-diagonal inverse.
    """
    centers = np.ascontiguousarray(centers, dtype=np.float64)
    count = len(centers)
    keys = cell_keys(centers, cell or sigma)
    order = np.argsort(keys, kind="stable")
    sorted_keys = keys[order]
    starts = np.flatnonzero(np.r_[True, sorted_keys[1:] != sorted_keys[:-1]])
    ends = np.r_[starts[1:], count]
    # split each cell into runs of at most max_block consecutive members of `order`
    pieces = (ends - starts + max_block - 1) // max_block
    block_start = np.repeat(starts, pieces) + max_block * (
        np.arange(pieces.sum()) - np.repeat(np.cumsum(pieces) - pieces, pieces))
    block_size = np.minimum(block_start + max_block, np.repeat(ends, pieces)) - block_start
    inverse_start = np.zeros(len(block_size), dtype=np.int64)
    np.cumsum(block_size[:-1] ** 2, out=inverse_start[1:])
    inverses = np.empty(int((block_size ** 2).sum()))
    code = KERNEL_CODES[check_kernel(kernel)]
    diagonal = _diagonal(kernel, regularisation, count)
    padded = -(-block_size // BLOCK_PAD) * BLOCK_PAD
    for size in np.unique(padded):
        group = np.flatnonzero(padded == size)
        dense = np.empty((len(group), int(size), int(size)))
        _dense_blocks(centers, order, block_start[group], block_size[group], 1.0 / sigma, code, diagonal, dense)
        _store_inverses(np.linalg.inv(dense), block_size[group], inverse_start[group], inverses)

    def apply(residual):
        out = np.empty(count)
        _apply_blocks(inverses, inverse_start, order, block_start, block_size,
                      np.ascontiguousarray(residual, dtype=np.float64).ravel(), out)
        return out

    return scipy.sparse.linalg.LinearOperator((count, count), matvec=apply, rmatvec=apply, dtype=np.float64)


@dataclass(frozen=True)
class Solve:
    weights: np.ndarray
    iterations: int
    relative_residual: float


# Krylov methods solve_weights can use: CG for the SPD systems, BiCGSTAB for non-symmetric ones (local supports).
KRYLOV_METHODS = {"CG": scipy.sparse.linalg.cg, "BiCGSTAB": scipy.sparse.linalg.bicgstab}


def solve_weights(matrix, rhs: np.ndarray, *, tolerance: float = 1e-6, max_iterations: int | None = None,
                  preconditioner=None, initial: np.ndarray | None = None,
                  on_iteration: Progress | None = None, method: str = "CG") -> Solve:
    """Conjugate gradients (or ``method``) on ``A w = rhs`` with an explicitly checked residual.

    ``matrix`` is a sparse SPD matrix or a LinearOperator such as
    :func:`symmetric_operator` (what :class:`RbfSystem` passes); with
    ``method="BiCGSTAB"`` it need not be symmetric.

    ``preconditioner`` (an SPD operator, e.g. :func:`block_jacobi`) and an
    ``initial`` guess (e.g. the previous solution padded with zeros) only change
    the iteration count, never the accepted residual.

    Raises
    ------
    SolverError
      If ``|A w - rhs| / |rhs|`` exceeds ``tolerance`` after ``max_iterations``.
    """
    rhs = np.asarray(rhs, dtype=np.float64)
    norm = float(np.linalg.norm(rhs))
    if norm == 0.0:
        return Solve(np.zeros_like(rhs), 0, 0.0)
    limit = max_iterations or max(1000, 10 * int(np.sqrt(len(rhs))))
    iterations = 0

    def count(_):
        nonlocal iterations
        iterations += 1
        if on_iteration is not None and iterations % 10 == 0:
            on_iteration(min(1.0, iterations / limit), f"{method} iteration {iterations}")

    weights, _ = KRYLOV_METHODS[method](matrix, rhs, x0=initial, rtol=tolerance * 0.5, atol=0.0, maxiter=limit,
                                        M=preconditioner, callback=count)
    relative = float(np.linalg.norm(matrix @ weights - rhs) / norm)
    if not relative <= tolerance:
        name = "conjugate gradients" if method == "CG" else method
        raise SolverError(f"{name} reached relative residual {relative:.2e} > {tolerance:.0e} "
                          f"after {iterations} iterations")
    return Solve(weights, iterations, relative)


class RbfSystem:
    """A ws = rhs for one set of centres: matrix, preconditioner and solves, built once.

    The rows are ordered along a grid of cells of side sigma so that a
    row's neighbours sit near it in memory (the matrix product on the
    bunny's 300k centres: 58 -> 44 ms); weights go in and come out in the
    caller's order.

    Parameters
    ----------
    centers : (n, 3) float
      Normalised.
    sigma : float
    kernel : str
    regularisation : float or (n,) float
      lambda >= 0 (or one per centre): solve ``(A + diag(lambda)) w = rhs``
      instead (Tikhonov). The exact interpolant's weights oscillate between
      neighbouring centres, and every certificate of the engine bounds
      ``|grad d|`` by a sum of ``|w_i|``; a small lambda damps those modes,
      leaving ``lambda_i w_i`` at centre i (bench/bound_tightness.py).
    """

    def __init__(self, centers: np.ndarray, sigma: float, kernel: str, regularisation=0.0) -> None:
        centers = np.asarray(centers, dtype=np.float64)
        self.order = np.argsort(cell_keys(centers, sigma), kind="stable")
        ordered = centers[self.order]
        shift = np.broadcast_to(np.asarray(regularisation, dtype=np.float64), (len(centers),))[self.order]
        self.upper = rbf_matrix(ordered, sigma, kernel, upper=True, regularisation=shift)
        self.operator = symmetric_operator(self.upper)
        self.preconditioner = block_jacobi(ordered, sigma, kernel, regularisation=shift)

    @property
    def mean_neighbours(self) -> float:
        """Average number of other centres within sigma of a centre (off-diagonal non-zeros per row)."""
        count = self.upper.shape[0]
        return 2.0 * (self.upper.nnz - count) / count if count else 0.0

    def solve(self, rhs: np.ndarray, *, tolerance: float, initial: np.ndarray | None = None,
              on_iteration: Progress | None = None) -> "Solve":
        """:func:`solve_weights` on this system; ``rhs`` and ``initial`` (n,) in the centres' order."""
        rhs = np.asarray(rhs, dtype=np.float64)
        start = None if initial is None else np.asarray(initial, dtype=np.float64)[self.order]
        solve = solve_weights(self.operator, rhs[self.order], tolerance=tolerance, initial=start,
                              preconditioner=self.preconditioner, on_iteration=on_iteration)
        weights = np.empty_like(solve.weights)
        weights[self.order] = solve.weights
        return Solve(weights, solve.iterations, solve.relative_residual)


def select_refinement(candidates: np.ndarray, errors: np.ndarray, centers: np.ndarray, separation: float,
                      count: int) -> np.ndarray:
    """Pick up to ``count`` new centres among candidates where |F| is largest (greedy refinement).

    A candidate closer than ``separation`` to an existing centre or to a
    better candidate is skipped: near-duplicate centres make the matrix
    ill-conditioned and add little.

    Parameters
    ----------
    candidates : (m, 3) float
      Fresh surface samples, normalised.
    errors : (m,) float
      |F| at the candidates.
    centers : (n, 3) float
      Current centres.
    separation : float
      Minimum distance to keep, normalised.
    count : int

    Returns
    -------
    chosen : (k,) int
      Indices into ``candidates``, k <= count, largest error first.
    """
    candidates = np.asarray(candidates, dtype=np.float64)
    errors = np.asarray(errors, dtype=np.float64)
    distance, _ = cKDTree(centers).query(candidates, distance_upper_bound=separation)
    index = np.flatnonzero(distance > separation)
    index = index[np.argsort(-errors[index], kind="stable")][: 2 * count]
    if len(index) == 0:
        return index
    pairs = cKDTree(candidates[index]).query_pairs(separation, output_type="ndarray")
    keep = np.ones(len(index), dtype=bool)
    # index is sorted by decreasing error: of each close pair drop the later (smaller) one
    keep[np.unique(pairs.max(axis=1))] = False
    return index[keep][:count]


def prune_mask(centers: np.ndarray, weights: np.ndarray, sigma: float, threshold: float) -> np.ndarray:
    """Centres to keep after pruning (paper 3.4).

    Drops centres with ``|w| < threshold``, then centres with no other kept
    centre closer than sigma (isolated).

    Returns
    -------
    keep : (n,) bool
    """
    keep = np.abs(weights) >= threshold
    index = np.flatnonzero(keep)
    if len(index) > 1:
        distance, _ = cKDTree(centers[index]).query(centers[index], k=2)
        keep[index[distance[:, 1] >= sigma]] = False
    elif len(index) == 1:
        keep[index] = False
    return keep


def stored_centers(centers: np.ndarray, bits: int = 16) -> np.ndarray:
    """Centres (float64) moved to where a quantised-16 bundle stores them, so that they are solved there.

    ``bits`` of the 16-bit grid are kept (:func:`quantise_centers`). Beyond
    the grid's range they stay as they are; the bundle is then written in
    float32 (see ``fit_mesh``).
    """
    try:
        return quantise_centers(centers, bits=bits).astype(np.float64)
    except ValueError:
        return np.asarray(centers, dtype=np.float64)


# center_bits 0: the coarsest grid whose step is at most the centres' median spacing over this. Measured on
# spot's `default` fit (spacing 5.1e-3, bench/results/fit.md, session 29): mean |F| on the surface 2.39e-5 at
# 16 bits, 2.40e-5 at 13 (10 steps a spacing), 2.44e-5 at 12 (5), 2.58e-5 at 11 (2.6).
CENTER_GRID_SPACINGS = 6.0


def center_grid_bits(bits: int, spacing: float) -> int:
    """The bits of the centre grid a level keeps: ``bits``, or with 0 the coarsest grid fine enough for ``spacing``.

    spacing : float, the level's median centre spacing (normalised) -> int in [8, 16]
    """
    if bits:
        return int(bits)
    full_step = 2.0 * CENTER_RANGE / CENTER_STEPS
    stride = spacing / (CENTER_GRID_SPACINGS * full_step)
    return int(np.clip(16 - math.floor(math.log2(stride)), 8, 16)) if stride >= 1.0 else 16


def first_of_equal_rows(points: np.ndarray) -> np.ndarray:
    """Mask of the first of each group of equal rows (centres a grid moved onto one point).

    points : (n, 3) float -> (n,) bool
    """
    keep = np.zeros(len(points), dtype=bool)
    keep[np.unique(np.asarray(points), axis=0, return_index=True)[1]] = True
    return keep


def lipschitz_bound(centers: np.ndarray, weights: np.ndarray, sigma: float, kernel: str) -> float:
    """Certified K >= sup |grad F| for F = f + d with 1-Lipschitz f.

    Any x where d is non-zero lies within sigma of some centre j, and every
    centre contributing at x lies within sigma of x, hence within 2 sigma of
    j. So ``|grad d(x)| <= max|phi'| / sigma * max_j sum_{|x_i - x_j| < 2 sigma} |w_i|``.
    The sums come from the detail field's grid lookup, which holds no pair list.

    Returns
    -------
    K : float
      >= 1.
    """
    if len(centers) == 0:
        return 1.0
    field = DetailField(centers, weights, sigma, kernel)
    sums = field.local_weight_sum(centers, 2.0 * sigma)
    return float(1.0 + MAX_ABS_DPHI[kernel] / sigma * sums.max())


def estimate_matrix_entries(centers: np.ndarray, sigma: float, rng: np.random.Generator,
                            sample: int = 2000) -> float:
    """Expected non-zeros of the RBF matrix, from the neighbour counts of a random sample of centres."""
    count = len(centers)
    if count == 0:
        return 0.0
    chosen = rng.choice(count, size=min(count, sample), replace=False)
    neighbours = cKDTree(centers).query_ball_point(centers[chosen], sigma, return_length=True)
    return float(count * np.mean(neighbours))
