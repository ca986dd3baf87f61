"""Local supports for the finest level: each centre's support follows the local density of the centres.

The finest level's sigma is the spacing floor (``min_support_spacing`` median
spacings of the first, uniform centres). The refinement rounds then add
centres where ``|F|`` is still largest, and where they land one sigma holds
many more neighbours than the floor meant (the bunny's 300k centres: 61-115
within sigma, mean 80, against 42-81 on spot, which needed no extra round):
every query near the surface, the matrix and K pay for them, while the
interpolant's ripple between centres depends only on sigma over the *local*
spacing.

Here the level is split into support classes: class c has radius
``sigma / CLASS_STEP**c``; a centre goes to the class whose ball holds about
``fine_neighbours`` centres, judged from the mean neighbour count over its
own sigma-ball (a mean over a ball, so that the classes form regions rather
than interleave), and never to a class too small to reach f's zero set from it
(``support_scale`` x its distance, the rule sigma itself obeys). Each basis
function keeps its own radius, ``A_ij = phi(|x_i - x_j| / sigma_j)``: not
symmetric, so the system is solved by BiCGSTAB, preconditioned by the
one-sigma system's block Jacobi, to a checked relative residual.

The engine sees each class as one level of the multilevel field (coarse levels
first, then the classes from the largest radius to the smallest), so every
bound it uses adds up over them as over the coarse levels. K, the global
bound on ``|grad F|``, is computed jointly over the classes
(:func:`joint_lipschitz_term`), not as a sum of each class's maximum.

Everything is in normalised coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
import scipy.sparse
import scipy.sparse.linalg
from scipy.spatial import cKDTree

from lipsdf.service.core.detail import DetailField
from lipsdf.service.core.kernels import MAX_ABS_DPHI

from . import detail as detail_fit
from .sampling import cell_keys

# Radii of consecutive classes differ by this factor (neighbours by its square, about 1.26).
CLASS_STEP = 2.0 ** (1.0 / 6.0)
# At most this many classes: the smallest radius is sigma / CLASS_STEP^3 = sigma / 1.41.
MAX_CLASSES = 4


@dataclass(frozen=True)
class SupportClasses:
    """Which support class each centre takes."""

    classes: np.ndarray  # (n,) int64, 0 = the level's sigma
    sigmas: list  # radius of each class, normalised, decreasing
    record: dict  # what the manifest records


def support_classes(centers: np.ndarray, sigma: float, kernel: str, target: float, distances: np.ndarray,
                    support_scale: float, keep_full: np.ndarray | None = None,
                    max_offset: float = np.inf) -> SupportClasses:
    """Assign each centre the class whose support holds about ``target`` neighbours.

    Parameters
    ----------
    centers : (n, 3) float
      The finest level's centres, normalised.
    sigma : float
      The level's one radius (class 0).
    target : float
      Neighbours (centres within the support, itself included) a centre should have.
    distances : (n,) float
      Each centre's distance to the zero set of the field it corrects (a
      class never shrinks a support below ``support_scale`` times it).
    keep_full : (n,) bool, optional
      Centres that keep the radius sigma whatever their neighbourhood.
    max_offset : float, optional
      Only centres at most this far from the zero set may shrink: off the
      surface the detail field cancels a centre's offset over its support,
      and over a shorter one F overestimates the distance by up to that offset
      closer to the surface.

    Returns
    -------
    SupportClasses
      One class of radius sigma when no neighbourhood holds more than the target.
    """
    centers = np.asarray(centers, dtype=np.float64)
    pattern = detail_fit.rbf_matrix(centers, sigma, kernel)
    counts = np.diff(pattern.indptr).astype(np.float64)
    pattern.data[:] = 1.0
    smoothed = (pattern @ counts) / counts
    wanted = np.floor(np.log(np.maximum(smoothed, 1.0) / target) / np.log(CLASS_STEP ** 2) + 0.5)
    reach = np.floor(np.log(sigma / np.maximum(support_scale * np.asarray(distances, dtype=np.float64), 1e-300))
                     / np.log(CLASS_STEP))
    steps = np.clip(np.minimum(wanted, reach), 0, MAX_CLASSES - 1).astype(np.int64)
    if keep_full is not None:
        steps[np.asarray(keep_full, dtype=bool)] = 0
    offset = np.asarray(distances, dtype=np.float64) > max_offset
    steps[offset] = 0
    # only the radii some centre takes, numbered from the largest
    used, classes = np.unique(steps, return_inverse=True)
    classes = classes.astype(np.int64)
    sigmas = [sigma / CLASS_STEP ** int(step) for step in used]
    record = {"target_neighbours": target, "class_step": CLASS_STEP,
              "classes": [{"sigma_normalised": s, "count": int((classes == c).sum())} for c, s in enumerate(sigmas)],
              "neighbours_at_one_sigma": float(counts.mean() - 1.0),
              "limited_by_distance": int((reach < wanted).sum()),
              "kept_full": 0 if keep_full is None else int(np.count_nonzero(keep_full)),
              "max_offset_normalised": None if max_offset == np.inf else max_offset,
              "kept_for_offset": int(offset.sum())}
    return SupportClasses(classes, sigmas, record)


def distances_of(centers: np.ndarray, known_centers: np.ndarray, known_distances: np.ndarray) -> np.ndarray:
    """Each centre's distance to the zero set, taken from the nearest centre whose distance is known.

    The refinement's centres were only checked against the largest distance;
    the distance field is smooth at the spacing, so the nearest projected
    centre's is a fair estimate (it only limits how far a support may shrink).
    """
    _, nearest = cKDTree(np.asarray(known_centers, dtype=np.float64)).query(np.asarray(centers, dtype=np.float64))
    return np.asarray(known_distances, dtype=np.float64)[nearest]


@numba.njit(parallel=True, cache=True)
def _csr_matvec(indptr, indices, data, vector, out):
    for i in numba.prange(out.shape[0]):
        total = 0.0
        for k in range(indptr[i], indptr[i + 1]):
            total += data[k] * vector[indices[k]]
        out[i] = total


def parallel_operator(matrix: scipy.sparse.csr_matrix) -> scipy.sparse.linalg.LinearOperator:
    """``A @ x`` for a CSR matrix on all cores (scipy's product runs on one)."""
    indptr, indices, data = matrix.indptr, matrix.indices, matrix.data

    def apply(vector):
        out = np.empty(matrix.shape[0])
        _csr_matvec(indptr, indices, data, np.ascontiguousarray(vector, dtype=np.float64).ravel(), out)
        return out

    return scipy.sparse.linalg.LinearOperator(matrix.shape, matvec=apply, dtype=np.float64)


class LocalSupportSystem:
    """``A w = rhs`` with ``A_ij = phi(|x_i - x_j| / sigma_j)``: the interface of :class:`detail.RbfSystem`.

    Parameters
    ----------
    centers : (n, 3) float
      Normalised.
    supports : SupportClasses
    kernel : str
    """

    def __init__(self, centers: np.ndarray, supports: SupportClasses, kernel: str) -> None:
        centers = np.asarray(centers, dtype=np.float64)
        sigma = supports.sigmas[0]
        self.order = np.argsort(cell_keys(centers, sigma), kind="stable")
        ordered = centers[self.order]
        radii = np.asarray(supports.sigmas)[supports.classes[self.order]]
        self.matrix = detail_fit.rbf_matrix(ordered, sigma, kernel, column_sigmas=radii)
        self.operator = parallel_operator(self.matrix)
        # the one-sigma system's block Jacobi at the middle radius: SPD, and close
        # enough to A's blocks to cut BiCGSTAB's iterations about 3x
        self.preconditioner = detail_fit.block_jacobi(ordered, supports.sigmas[len(supports.sigmas) // 2], kernel)

    @property
    def mean_neighbours(self) -> float:
        """Average number of other centres within a centre's support (off-diagonal non-zeros per column)."""
        count = self.matrix.shape[0]
        return (self.matrix.nnz - count) / count if count else 0.0

    def solve(self, rhs: np.ndarray, *, tolerance: float, initial: np.ndarray | None = None,
              on_iteration: detail_fit.Progress | None = None) -> detail_fit.Solve:
        """BiCGSTAB to ``|A w - rhs| / |rhs| <= tolerance``, checked; ``rhs`` and ``initial`` in the centres' order.

        Raises
        ------
        detail.SolverError
          If the checked residual exceeds ``tolerance``.
        """
        start = None if initial is None else np.asarray(initial, dtype=np.float64)[self.order]
        solve = detail_fit.solve_weights(self.operator, np.asarray(rhs, dtype=np.float64)[self.order],
                                         tolerance=tolerance, initial=start, preconditioner=self.preconditioner,
                                         on_iteration=on_iteration, method="BiCGSTAB")
        weights = np.empty_like(solve.weights)
        weights[self.order] = solve.weights
        return detail_fit.Solve(weights, solve.iterations, solve.relative_residual)


def joint_lipschitz_term(centers: np.ndarray, weights: np.ndarray, classes: np.ndarray, sigmas: list,
                         kernel: str) -> float:
    """Certified bound on ``|grad d|`` for the classes' sum ``d`` (K - 1 of F = f + d with 1-Lipschitz f).

    Where d or its gradient is non-zero, x lies within ``sigma_j`` of some
    centre j, and a centre i of class m contributes at x only within
    ``sigma_m`` of it, hence within ``sigma_m + sigma_j`` of j. So

        |grad d(x)| <= max_j sum_m MAX_ABS_DPHI / sigma_m * sum_{i in m, |x_i - x_j| < sigma_m + sigma_j} |w_i|,

    which is at most the sum of the classes' own bounds, and much less where
    their maxima lie apart.

    Parameters
    ----------
    centers : (n, 3) float32
      As stored (the bound is for the field the service evaluates).
    weights : (n,) float32
    classes : (n,) int
    sigmas : list of float
    """
    if len(centers) == 0:
        return 0.0
    classes = np.asarray(classes)
    own = np.asarray(sigmas, dtype=np.float64)[classes]
    total = np.zeros(len(centers))
    for number, sigma in enumerate(sigmas):
        members = classes == number
        if not members.any():
            continue
        field = DetailField(centers[members], weights[members], sigma, kernel)
        total += MAX_ABS_DPHI[kernel] / sigma * field.local_weight_sum(centers, sigma + own)
    return float(total.max())
