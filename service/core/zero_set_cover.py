"""A zero-set cover: a sparse octree over a model's domain whose leaves are certified free of F's zero set or not.

Queries that walk space (raycast, clearance) spend most of their network
evaluations proving that empty space is empty. The cover does that proof once
per model: every leaf cell is either

- *certified free*: F keeps one sign on the whole closed cell, and every
  point of it lies at least ``bound`` from F's zero set; or
- *possibly crossed* by the zero set (at the finest level, or where no bound
  proves otherwise).

A cell of centre c and half-diagonal h is certified when the zero-free radius
``r`` of the engine at c (the 1-Lipschitz step outside the detail support,
the local bound of ``|grad F|`` inside it; see ``SdfModel.zero_free_radius``),
computed from ``|F(c)| - ROUNDING`` so that the network's float32 rounding
cannot carry a certificate, exceeds ``h``: the ball ``B(c, r)`` holds the cell
and no zero, so F has the sign of F(c) on it and the zero set is at least
``r - h`` from every point of the cell. Uncertified cells split into eight
children down to ``levels`` levels; the root level is a grid of
``root_cells`` cells along the domain's longest side.

Nodes are stored breadth first in flat arrays (a leaf has ``first_child =
-1``; an internal node's children are ``first_child + octant``, octant bits x,
y, z = 1, 2, 4): about 9 bytes per node.

Everything is in normalised coordinates.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numba
import numpy as np

# |F| is reduced by this much before a certificate is computed: about 100x the
# float32 rounding of the network near unit coordinates (normalised units).
ROUNDING = 1e-5
ROOT_CELLS = 16
LEVELS = 4
# Cells are certified in batches of this many centres (bounded memory).
BUILD_BATCH = 65_536

OCTANTS = np.array([[(k >> axis) & 1 for axis in range(3)] for k in range(8)], dtype=np.int64)


@dataclass(frozen=True)
class Leaves:
    """Where points fall in a cover, one row per point.

    Attributes
    ----------
    node : (n,) int64
      Leaf index; -1 for points outside the cover's box.
    free : (n,) bool
      The leaf is certified free of the zero set.
    bound : (n,) float64
      Certified distance from the leaf to the zero set (0 unless free).
    sign : (n,) float64
      Sign of F on a free leaf (0 unless free).
    lower, upper : (n, 3) float64
      The leaf's corners.
    """

    node: np.ndarray
    free: np.ndarray
    bound: np.ndarray
    sign: np.ndarray
    lower: np.ndarray
    upper: np.ndarray


@dataclass(frozen=True)
class ZeroSetCover:
    """The cover's arrays; build with :func:`build_cover`.

    Attributes
    ----------
    lo : (3,) float64
      Lower corner of the root grid.
    root_cell : float
      Side of a root cell.
    root_nodes : (i, j, k) int32
      Node of each root cell.
    first_child : (N,) int32
      First child of each node, -1 for a leaf.
    bound : (N,) float32
      Certified distance from a free leaf to the zero set (rounded down); 0 for a possibly crossed cell.
    sign : (N,) int8
      Sign of F on a free leaf; 0 for a possibly crossed cell.
    build_seconds : float
    """

    lo: np.ndarray
    root_cell: float
    root_nodes: np.ndarray
    first_child: np.ndarray
    bound: np.ndarray
    sign: np.ndarray
    levels: int
    build_seconds: float = 0.0

    @property
    def nodes(self) -> int:
        return int(self.first_child.shape[0])

    @property
    def nbytes(self) -> int:
        return int(self.root_nodes.nbytes + self.first_child.nbytes + self.bound.nbytes + self.sign.nbytes)

    def describe(self) -> dict:
        """Counts and sizes for reports: nodes, leaves, free leaves, finest cell side, bytes, build seconds."""
        leaves = self.first_child < 0
        free = leaves & (self.sign != 0)
        return {"nodes": self.nodes, "leaves": int(leaves.sum()), "free_leaves": int(free.sum()),
                "crossed_leaves": int((leaves & ~free).sum()), "levels": self.levels,
                "finest_cell": self.root_cell / 2 ** (self.levels - 1), "bytes": self.nbytes,
                "build_seconds": self.build_seconds}

    def locate(self, points) -> Leaves:
        """The leaf holding each point.

        Parameters
        ----------
        points : (n, 3) float
          Normalised coordinates.
        """
        x = np.ascontiguousarray(points, dtype=np.float64)
        node = np.empty(len(x), dtype=np.int64)
        lower = np.empty((len(x), 3))
        size = np.empty(len(x))
        inside = np.empty(len(x), dtype=np.bool_)
        _descend(x, np.asarray(self.lo, dtype=np.float64), float(self.root_cell), self.root_nodes, self.first_child,
                 int(self.levels), node, lower, size, inside)
        sign = self.sign[node].astype(np.float64)
        free = inside & (sign != 0.0)
        return Leaves(node=np.where(inside, node, -1), free=free,
                      bound=np.where(free, self.bound[node].astype(np.float64), 0.0),
                      sign=np.where(free, sign, 0.0), lower=lower, upper=lower + size[:, None])


@numba.njit(cache=True, nogil=True)
def _descend(x, lo, root_cell, root_nodes, first_child, levels, node_out, lower_out, size_out, inside_out):
    """Per point, the leaf that holds it: node, its lower corner and side, and whether the point is in the box.

    One loop, free of the GIL: the same arithmetic as a vectorised descent, which under two query threads
    spent its time on numpy's per-call overhead holding the GIL (bench/results/query.md, session 13).
    """
    nx, ny, nz = root_nodes.shape
    for q in range(x.shape[0]):
        px = x[q, 0]
        py = x[q, 1]
        pz = x[q, 2]
        ix = math.floor((px - lo[0]) / root_cell)
        iy = math.floor((py - lo[1]) / root_cell)
        iz = math.floor((pz - lo[2]) / root_cell)
        inside = 0.0 <= ix < nx and 0.0 <= iy < ny and 0.0 <= iz < nz
        if not inside:
            ix = 0.0
            iy = 0.0
            iz = 0.0
        node = np.int64(root_nodes[int(ix), int(iy), int(iz)])
        cx = lo[0] + ix * root_cell
        cy = lo[1] + iy * root_cell
        cz = lo[2] + iz * root_cell
        size = root_cell
        for _ in range(levels - 1):
            child = first_child[node]
            if child < 0:
                break
            half = size * 0.5
            octant = 0
            if px >= cx + half:
                octant += 1
                cx += half
            if py >= cy + half:
                octant += 2
                cy += half
            if pz >= cz + half:
                octant += 4
                cz += half
            node = np.int64(child) + octant
            size = half
        node_out[q] = node
        lower_out[q, 0] = cx
        lower_out[q, 1] = cy
        lower_out[q, 2] = cz
        size_out[q] = size
        inside_out[q] = inside


def cover_leaves(cover: ZeroSetCover) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every leaf of the cover, level by level (root level first).

    Returns
    -------
    nodes : (m,) int64
      The leaves' node indices.
    lower : (m, 3) float64
      Their lower corners (normalised).
    size : (m,) float64
      Their sides.
    """
    shape = np.array(cover.root_nodes.shape)
    cells = np.stack(np.meshgrid(*(np.arange(k) for k in shape), indexing="ij"), axis=-1).reshape(-1, 3)
    nodes = cover.root_nodes.reshape(-1).astype(np.int64)
    lower = cover.lo + cover.root_cell * cells.astype(np.float64)
    size = float(cover.root_cell)
    found_nodes, found_lower, found_size = [], [], []
    for _ in range(cover.levels):
        children = cover.first_child[nodes]
        leaf = children < 0
        found_nodes.append(nodes[leaf])
        found_lower.append(lower[leaf])
        found_size.append(np.full(int(leaf.sum()), size))
        inner = ~leaf
        if not inner.any():
            break
        size *= 0.5
        nodes = (children[inner][:, None] + np.arange(8)).reshape(-1)
        lower = (lower[inner][:, None, :] + size * OCTANTS).reshape(-1, 3)
    return np.concatenate(found_nodes), np.concatenate(found_lower), np.concatenate(found_size)


def _certify(centers: np.ndarray, half_diagonal: float, value: Callable, zero_free_radius: Callable):
    """(bound, sign) per cell: bound > 0 where the cell is certified free."""
    bound = np.zeros(len(centers), dtype=np.float32)
    sign = np.zeros(len(centers), dtype=np.int8)
    for start in range(0, len(centers), BUILD_BATCH):
        c = centers[start:start + BUILD_BATCH]
        v = value(c)
        margin = np.maximum(np.abs(v) - ROUNDING, 0.0)
        radius = zero_free_radius(c, margin, v)
        slack = radius - half_diagonal
        # float32 rounding down keeps the stored bound a lower bound
        stored = np.nextafter(slack.astype(np.float32), np.float32(-np.inf))
        free = (slack > 0.0) & (stored > 0.0) & (margin > 0.0)
        bound[start:start + BUILD_BATCH] = np.where(free, stored, 0.0)
        sign[start:start + BUILD_BATCH] = np.where(free, np.sign(v), 0).astype(np.int8)
    return bound, sign


def build_cover(lo, hi, value: Callable[[np.ndarray], np.ndarray],
                zero_free_radius: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray], *,
                root_cells: int = ROOT_CELLS, levels: int = LEVELS) -> ZeroSetCover:
    """Certify the cells of ``[lo, hi]`` level by level.

    Parameters
    ----------
    lo, hi : (3,) float
      Corners of the box to cover (normalised); the root grid starts at ``lo``
      and may reach a little beyond ``hi``.
    value : callable
      ``value(x)`` -> (m,) F at (m, 3) normalised points.
    zero_free_radius : callable
      ``zero_free_radius(x, abs_value, value)`` -> (m,) radius of a ball
      around each point that holds no zero of F, given a lower bound on
      ``|F(x)|`` and F(x) itself as ``value`` returned it.
    root_cells : int
      Root cells along the longest side of the box.
    levels : int
      Depth, root included; the finest cells have side ``root / 2^(levels-1)``.
    """
    started = time.perf_counter()
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    if root_cells < 1 or levels < 1:
        raise ValueError("root_cells and levels must be >= 1")
    root_cell = float(np.max(hi - lo)) / root_cells
    dims = np.maximum(np.ceil((hi - lo) / root_cell).astype(np.int64), 1)
    cells = np.stack(np.meshgrid(*[np.arange(n) for n in dims], indexing="ij"), axis=-1).reshape(-1, 3)
    root_nodes = np.arange(len(cells), dtype=np.int32).reshape(tuple(dims))
    first_child, bounds, signs = [], [], []
    size = root_cell
    next_id = len(cells)
    for level in range(levels):
        centers = lo + (cells + 0.5) * size
        bound, sign = _certify(centers, 0.5 * np.sqrt(3.0) * size, value, zero_free_radius)
        split = (sign == 0) if level < levels - 1 else np.zeros(len(cells), dtype=bool)
        children = np.full(len(cells), -1, dtype=np.int64)
        children[split] = next_id + 8 * np.arange(int(split.sum()))
        next_id += 8 * int(split.sum())
        first_child.append(children)
        bounds.append(bound)
        signs.append(sign)
        cells = (2 * cells[split][:, None, :] + OCTANTS[None, :, :]).reshape(-1, 3)
        size *= 0.5
        if len(cells) == 0:
            break
    first = np.concatenate(first_child)
    if first.size and first.max() >= np.iinfo(np.int32).max:
        raise ValueError("zero-set cover too large for int32 node ids")
    return ZeroSetCover(lo=lo, root_cell=root_cell, root_nodes=root_nodes,
                        first_child=first.astype(np.int32), bound=np.concatenate(bounds),
                        sign=np.concatenate(signs), levels=levels,
                        build_seconds=time.perf_counter() - started)


# Skips through certified-free leaves per ray, at most (a ray crosses a few dozen leaves from one crossed region
# to the next).
MAX_SKIPS = 512


def skip_free_leaves(cover: ZeroSetCover, o: np.ndarray, u: np.ndarray, t: np.ndarray, t_exit: np.ndarray,
                     rays: np.ndarray) -> np.ndarray:
    """Advance ``rays`` through certified-free leaves without evaluating F.

    From a point of a free leaf, the ray runs in the leaf up to its exit and
    then at most the leaf's bound beyond it, all of it farther from the zero
    set than zero; it stops at the first possibly crossed leaf (or beyond
    ``t_exit``), or after ``MAX_SKIPS`` leaves.

    Parameters
    ----------
    o, u : (n, 3) float
      Ray origins and unit directions, normalised coordinates.
    t, t_exit : (n,) float
      Current parameter of every ray (updated in place) and where it leaves the domain.
    rays : (k,) int
      The rays to advance.

    Returns
    -------
    moved : (n,) bool
      The rays whose ``t`` changed.
    """
    moved = np.zeros(len(t), dtype=bool)
    _skip_free_leaves(np.ascontiguousarray(o, dtype=np.float64), np.ascontiguousarray(u, dtype=np.float64), t,
                      np.asarray(t_exit, dtype=np.float64), np.asarray(rays, dtype=np.int64),
                      np.asarray(cover.lo, dtype=np.float64), float(cover.root_cell), cover.root_nodes,
                      cover.first_child, cover.bound, cover.sign, int(cover.levels), MAX_SKIPS, moved)
    return moved


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _skip_free_leaves(o, u, t, t_exit, rays, lo, root_cell, root_nodes, first_child, bound, sign, levels, max_skips,
                      moved):
    """Each ray on its own, leaf after leaf: one compiled loop instead of numpy calls per leaf for every ray
    still moving (a request of 100 rays spent 5 ms of its 50 in those calls)."""
    point = np.empty((1, 3))
    node = np.empty(1, dtype=np.int64)
    lower = np.empty((1, 3))
    size = np.empty(1)
    inside = np.empty(1, dtype=np.bool_)
    for ray in rays:
        if not t[ray] <= t_exit[ray]:
            continue
        for _ in range(max_skips):
            for axis in range(3):
                point[0, axis] = o[ray, axis] + t[ray] * u[ray, axis]
            _descend(point, lo, root_cell, root_nodes, first_child, levels, node, lower, size, inside)
            if not (inside[0] and sign[node[0]] != 0):
                break
            to_wall = np.inf
            for axis in range(3):
                direction = u[ray, axis]
                wall = lower[0, axis] + size[0] if direction > 0.0 else lower[0, axis]
                along = (wall - o[ray, axis]) / direction if direction != 0.0 else np.inf
                to_wall = min(to_wall, along)
            ahead = to_wall + np.float64(bound[node[0]])
            if not ahead > t[ray]:
                break
            t[ray] = ahead
            moved[ray] = True
            if not t[ray] <= t_exit[ray]:
                break
