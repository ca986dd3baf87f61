"""Where a far closest-point query starts: the nearest possibly crossed leaf of the zero-set cover.

From a point far from the surface, the projection's certified steps follow
-grad F, and far from the surface the 1-Lipschitz network's gradient does not
point at the nearest part of the surface: on the bunny's bundle the answers of
uniform points in the padded box lay a median 0.037 (p99 0.62) normalised from
the mesh's nearest point, 80% of them beyond 0.01. F's zero set lies only in
the cover's possibly crossed leaves, so the zero nearest to a query is in, or
at the side of, a crossed leaf no farther than it; the projection starts from
the nearest point of the nearest such leaf instead, and finishes as before
(bench/results/query.md, session 19).

Everything is in normalised coordinates.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .zero_set_cover import ZeroSetCover

# Leaves whose centres are nearest to a query, among which the nearest box is
# looked for first (crossed leaves differ in size where the cover stopped
# splitting early; where these may miss it, every leaf close enough is checked).
CANDIDATE_LEAVES = 8


def crossed_leaves(cover: ZeroSetCover) -> tuple[np.ndarray, np.ndarray]:
    """Lower corners (m, 3) and sides (m,) of the cover's possibly crossed leaves, level by level."""
    shape = np.array(cover.root_nodes.shape)
    cells = np.stack(np.meshgrid(*(np.arange(k) for k in shape), indexing="ij"), axis=-1).reshape(-1, 3)
    nodes = cover.root_nodes.reshape(-1).astype(np.int64)
    lower = cover.lo + cover.root_cell * cells.astype(np.float64)
    size = float(cover.root_cell)
    octants = np.array([[(o >> axis) & 1 for axis in range(3)] for o in range(8)], dtype=np.float64)
    found_lower, found_size = [], []
    for _ in range(cover.levels):
        children = cover.first_child[nodes]
        leaf = children < 0
        crossed = leaf & (cover.sign[nodes] == 0)
        found_lower.append(lower[crossed])
        found_size.append(np.full(int(crossed.sum()), size))
        inner = ~leaf
        if not inner.any():
            break
        size *= 0.5
        nodes = (children[inner][:, None] + np.arange(8)).reshape(-1)
        lower = (lower[inner][:, None, :] + size * octants).reshape(-1, 3)
    return np.concatenate(found_lower), np.concatenate(found_size)


class CrossedLeafIndex:
    """Nearest possibly crossed leaf of a cover, per query point.

    Parameters
    ----------
    cover : ZeroSetCover
    """

    def __init__(self, cover: ZeroSetCover):
        self.lower, self.size = crossed_leaves(cover)
        self.upper = self.lower + self.size[:, None]
        self._tree = cKDTree(self.lower + 0.5 * self.size[:, None]) if len(self.size) else None
        self._largest_half_diagonal = 0.5 * np.sqrt(3.0) * float(self.size.max()) if len(self.size) else 0.0

    @property
    def count(self) -> int:
        return int(len(self.size))

    def nearest_points(self, points: np.ndarray) -> np.ndarray:
        """The point of the nearest crossed leaf (as a box) nearest each query; the query itself where none exists.

        Parameters
        ----------
        points : (n, 3) float
          Normalised coordinates.

        Returns
        -------
        starts : (n, 3) float64
        """
        x = np.asarray(points, dtype=np.float64)
        if self._tree is None or len(x) == 0:
            return x.copy()
        k = min(CANDIDATE_LEAVES, self.count)
        centre_distance, leaves = self._tree.query(x, k=k)
        centre_distance, leaves = centre_distance.reshape(len(x), k), leaves.reshape(len(x), k)
        clamped = np.clip(x[:, None, :], self.lower[leaves], self.upper[leaves])
        distance = np.linalg.norm(clamped - x[:, None, :], axis=2)
        best = np.argmin(distance, axis=1)
        starts = clamped[np.arange(len(x)), best]
        # a leaf whose box is nearer than the best found has its centre within that distance plus its
        # half-diagonal: where the candidates do not reach that far, look at every leaf that close
        reach = distance[np.arange(len(x)), best] + self._largest_half_diagonal
        unsure = np.flatnonzero(centre_distance[:, -1] < reach)
        for row, nearby in zip(unsure, self._tree.query_ball_point(x[unsure], reach[unsure])):
            nearby = np.asarray(nearby, dtype=np.int64)
            candidates = np.clip(x[row], self.lower[nearby], self.upper[nearby])
            starts[row] = candidates[np.argmin(np.linalg.norm(candidates - x[row], axis=1))]
        return starts
