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

from collections.abc import Callable
from dataclasses import dataclass

import numba
import numpy as np
import scipy.sparse
import scipy.sparse.linalg
from scipy.spatial import cKDTree

from service.core.detail import DetailField
from service.core.kernels import MAX_ABS_DPHI, phi

# A field evaluator: points (n, 3) float32 -> (values (n,), gradients (n, 3)).
FieldFunction = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]
Progress = Callable[[float, str], None]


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


def rbf_matrix(centers: np.ndarray, sigma: float, kernel: str) -> scipy.sparse.csr_matrix:
    """The sparse SPD interpolation matrix ``A_ij = phi(|x_i - x_j| / sigma)``.

    Pairs closer than sigma come from one kd-tree pass (each unordered pair
    once, as an array, never as Python lists); the matrix is assembled from
    them and its unit diagonal.

    Parameters
    ----------
    centers : (n, 3) float

    Returns
    -------
    A : (n, n) csr float64
    """
    centers = np.asarray(centers, dtype=np.float64)
    count = len(centers)
    pairs = cKDTree(centers).query_pairs(sigma, output_type="ndarray")
    first, second = pairs[:, 0], pairs[:, 1]
    del pairs
    values = phi(np.linalg.norm(centers[first] - centers[second], axis=1) / sigma, kernel)
    diagonal = np.arange(count)
    rows = np.concatenate([first, second, diagonal])
    cols = np.concatenate([second, first, diagonal])
    data = np.concatenate([values, values, np.full(count, float(phi(0.0, kernel)))])
    return scipy.sparse.csr_matrix((data, (rows, cols)), shape=(count, count))


@numba.njit(parallel=True, cache=True)
def _apply_blocks(inverses, members, counts, residual, out):
    for block in numba.prange(inverses.shape[0]):
        size = counts[block]
        for row in range(size):
            total = 0.0
            for col in range(size):
                total += inverses[block, row, col] * residual[members[block, col]]
            out[members[block, row]] = total


def block_jacobi(matrix, centers: np.ndarray, cell: float, max_block: int = 96) -> scipy.sparse.linalg.LinearOperator:
    """SPD block-Jacobi preconditioner for conjugate gradients on an RBF matrix.

    The small eigenvalues of an RBF interpolation matrix belong to modes that
    oscillate at the scale of the centre spacing, which are local: inverting
    the diagonal blocks of spatially compact groups of centres (grid cells of
    side ``cell``, split to at most ``max_block`` centres) removes most of the
    ill-conditioning that close centres cause. Each block is a principal
    submatrix of an SPD matrix, so it is SPD and so is the preconditioner.

    Parameters
    ----------
    matrix : (n, n) sparse SPD
    centers : (n, 3) float
      The centres the rows belong to.
    cell : float
      Grid cell side (normalised); about sigma works well.

    Returns
    -------
    M : LinearOperator
      Applies the block-diagonal inverse.
    """
    matrix = scipy.sparse.csr_matrix(matrix)
    count = len(centers)
    index = np.floor(np.asarray(centers, dtype=np.float64) / cell).astype(np.int64)
    index -= index.min(axis=0)
    keys = (index[:, 0] * (index[:, 1].max() + 1) + index[:, 1]) * (index[:, 2].max() + 1) + index[:, 2]
    order = np.argsort(keys, kind="stable")
    sorted_keys = keys[order]
    starts = np.flatnonzero(np.r_[True, sorted_keys[1:] != sorted_keys[:-1]])
    ends = np.r_[starts[1:], count]
    blocks = [order[s:min(e, s + max_block)] for first, e in zip(starts, ends) for s in range(first, e, max_block)]
    size = max(len(b) for b in blocks)
    members = np.zeros((len(blocks), size), dtype=np.int64)
    counts = np.array([len(b) for b in blocks], dtype=np.int64)
    dense = np.zeros((len(blocks), size, size))
    dense[:] = np.eye(size)
    for number, block in enumerate(blocks):
        members[number, : len(block)] = block
        dense[number, : len(block), : len(block)] = matrix[block][:, block].toarray()
    inverses = np.linalg.inv(dense)
    inverses = 0.5 * (inverses + inverses.transpose(0, 2, 1))

    def apply(residual):
        out = np.empty(count)
        _apply_blocks(inverses, members, counts, np.ascontiguousarray(residual, dtype=np.float64).ravel(), out)
        return out

    return scipy.sparse.linalg.LinearOperator((count, count), matvec=apply, rmatvec=apply, dtype=np.float64)


@dataclass(frozen=True)
class Solve:
    weights: np.ndarray
    iterations: int
    relative_residual: float


def solve_weights(matrix, rhs: np.ndarray, *, tolerance: float = 1e-6, max_iterations: int | None = None,
                  preconditioner=None, initial: np.ndarray | None = None,
                  on_iteration: Progress | None = None) -> Solve:
    """Conjugate gradients on ``A w = rhs`` with an explicitly checked residual.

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
            on_iteration(min(1.0, iterations / limit), f"CG iteration {iterations}")

    weights, _ = scipy.sparse.linalg.cg(matrix, rhs, x0=initial, rtol=tolerance * 0.5, atol=0.0, maxiter=limit,
                                        M=preconditioner, callback=count)
    relative = float(np.linalg.norm(matrix @ weights - rhs) / norm)
    if not relative <= tolerance:
        raise SolverError(f"conjugate gradients reached relative residual {relative:.2e} > {tolerance:.0e} "
                          f"after {iterations} iterations")
    return Solve(weights, iterations, relative)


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


def mean_neighbours(matrix) -> float:
    """Average number of other centres within sigma of a centre."""
    return float(matrix.nnz / matrix.shape[0] - 1.0) if matrix.shape[0] else 0.0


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
