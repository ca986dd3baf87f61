"""Orders of query rows that keep rows near each other in space next to each other.

The detail field's lookups read the centres around each point; rows that arrive in random order (a
robot's spheres, samples of a surface) read memory at random. Run in Morton (Z-curve) order, each chunk
covers a compact block of space, its points share centres, and the lookups hit the cache.
"""

from __future__ import annotations

import numpy as np

MORTON_BITS = 10  # per axis: 1024 cells along the rows' bounding box


def _spread_bits(values: np.ndarray) -> np.ndarray:
    """Insert two zero bits after each of the low 10 bits (uint64)."""
    x = values.astype(np.uint64) & np.uint64(0x3FF)
    x = (x | (x << np.uint64(16))) & np.uint64(0x030000FF)
    x = (x | (x << np.uint64(8))) & np.uint64(0x0300F00F)
    x = (x | (x << np.uint64(4))) & np.uint64(0x030C30C3)
    x = (x | (x << np.uint64(2))) & np.uint64(0x09249249)
    return x


def morton_order(positions) -> np.ndarray:
    """A permutation of rows in Morton order of their positions.

    Parameters
    ----------
    positions : (n, 3) float
      Finite coordinates (any units).

    Returns
    -------
    order : (n,) int64
      ``positions[order]`` runs along a Z-curve over the rows' bounding box
      (``2**MORTON_BITS`` cells a side); ties keep the input order.
    """
    positions = np.asarray(positions, dtype=np.float64)
    if positions.ndim != 2 or positions.shape[1] != 3:
        raise ValueError(f"positions must have shape (n, 3), got {positions.shape}")
    if len(positions) == 0:
        return np.zeros(0, dtype=np.int64)
    lo = positions.min(axis=0)
    extent = float((positions.max(axis=0) - lo).max())
    cells = (1 << MORTON_BITS) - 1
    scaled = np.zeros_like(positions) if extent == 0.0 else (positions - lo) * (cells / extent)
    index = np.clip(scaled, 0, cells).astype(np.uint64)
    code = _spread_bits(index[:, 0]) | (_spread_bits(index[:, 1]) << np.uint64(1)) \
        | (_spread_bits(index[:, 2]) << np.uint64(2))
    return np.argsort(code, kind="stable")
