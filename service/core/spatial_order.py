"""Orders of query rows that keep rows near each other in space next to each other.

The detail field's lookups read the centres around each point; rows that arrive in random order (a
robot's spheres, samples of a surface) read memory at random. Run in Morton (Z-curve) order, each chunk
covers a compact block of space, its points share centres, and the lookups hit the cache.
"""

from __future__ import annotations

import numpy as np

MORTON_BITS = 10  # per axis: 1024 cells along the rows' bounding box


def _spread_bits(values: np.ndarray) -> np.ndarray:
    """Insert two zero bits after each of the low 10 bits (uint32)."""
    x = values.astype(np.uint32) & np.uint32(0x3FF)
    x = (x | (x << np.uint32(16))) & np.uint32(0x030000FF)
    x = (x | (x << np.uint32(8))) & np.uint32(0x0300F00F)
    x = (x | (x << np.uint32(4))) & np.uint32(0x030C30C3)
    x = (x | (x << np.uint32(2))) & np.uint32(0x09249249)
    return x


def _stable_argsort_30_bits(code: np.ndarray) -> np.ndarray:
    """``np.argsort(code, kind="stable")`` for codes below 2**32, as two 16-bit passes.

    numpy sorts 16-bit integers by radix: 3.5 ms for 200k codes against 16 ms for one stable sort of
    the 32-bit codes.
    """
    order = np.argsort((code & np.uint32(0xFFFF)).astype(np.uint16), kind="stable")
    high = (code[order] >> np.uint32(16)).astype(np.uint16)
    return order[np.argsort(high, kind="stable")]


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
    # column by column: numpy's axis-0 reduction of an (n, 3) array is 20x slower
    lo = np.array([positions[:, axis].min() for axis in range(3)])
    extent = max(float(positions[:, axis].max() - lo[axis]) for axis in range(3))
    cells = (1 << MORTON_BITS) - 1
    scaled = np.zeros_like(positions) if extent == 0.0 else (positions - lo) * (cells / extent)
    index = np.clip(scaled, 0, cells).astype(np.uint32)
    code = _spread_bits(index[:, 0]) | (_spread_bits(index[:, 1]) << np.uint32(1)) \
        | (_spread_bits(index[:, 2]) << np.uint32(2))
    return _stable_argsort_30_bits(code)
