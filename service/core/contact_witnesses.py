"""Contact witnesses: points where F < 0 was evaluated, one for each leaf of the zero-set cover.

A collision query reports which spheres are proven free: F > 0 on the whole
closed sphere. Near the surface most spheres are not free (95% of the
robotics mix's near half that reach the evaluation), and each cost a full
evaluation of F at its centre, the network and the detail lookup, only for
every proof to fail. A sphere that holds a point w where F(w) < 0 cannot be
free, so no proof can succeed there: its flag is False and its margin 0,
whatever F at its centre is. This module finds such points once per model.

Build (after the cover): F at the corners and centres of the cover's
possibly crossed leaves, each lattice point evaluated once; those where
``F < -ROUNDING`` (the cover's own margin, about 100x the network's float32
rounding, so that a witness's sign does not rest on rounding) are the
witnesses. Each leaf that is not inside the model (every leaf but the free
ones of negative sign, whose spheres are settled already) keeps the witness
nearest its centre. A sphere centred in a leaf whose witness lies in the
closed sphere is answered "not free" without evaluating F; the flags and
margins are those of the evaluation path exactly (tests/test_contact_witnesses.py).

Everything is in normalised coordinates.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
from scipy.spatial import cKDTree

from .zero_set_cover import OCTANTS, ROUNDING, ZeroSetCover, cover_leaves


class ContactWitnesses:
    """One point of negative F per leaf of a cover (where one was found), for collision flags.

    Parameters
    ----------
    cover : ZeroSetCover
    value : callable
      ``(m, 3) float -> (m,) float``: F at normalised points, as the queries evaluate it.
    """

    def __init__(self, cover: ZeroSetCover, value: Callable[[np.ndarray], np.ndarray]):
        started = time.perf_counter()
        nodes, lower, size = cover_leaves(cover)
        crossed = cover.sign[nodes] == 0
        lattice = _crossed_leaf_lattice(cover, lower[crossed], size[crossed])
        witnesses = lattice[value(lattice) < -ROUNDING] if len(lattice) else lattice
        self._points = np.full((cover.nodes, 3), np.nan, dtype=np.float32)
        self._witnesses = len(witnesses)
        self._lattice_points = len(lattice)
        if len(witnesses):
            outside = cover.sign[nodes] >= 0
            centres = lower[outside] + 0.5 * size[outside, None]
            _, nearest = cKDTree(witnesses).query(centres, k=1)
            # the lattice's points are float32 values, so a stored witness is exactly the point evaluated
            self._points[nodes[outside]] = witnesses[nearest].astype(np.float32)
        self.build_seconds = time.perf_counter() - started

    @property
    def points(self) -> np.ndarray:
        """(m, 3) float32: the witnesses the leaves keep, each once (normalised)."""
        stored = self._points[np.isfinite(self._points[:, 0])]
        return np.unique(stored, axis=0)

    @property
    def nbytes(self) -> int:
        return int(self._points.nbytes)

    def describe(self) -> dict:
        """Lattice points evaluated, witnesses found, leaves that hold one, bytes and build seconds, for reports."""
        return {"lattice_points": self._lattice_points, "witnesses": self._witnesses,
                "leaves_with_witness": int(np.isfinite(self._points[:, 0]).sum()), "bytes": self.nbytes,
                "build_seconds": self.build_seconds}

    def hold(self, centers: np.ndarray, radius: np.ndarray, nodes: np.ndarray) -> np.ndarray:
        """Which spheres hold their leaf's witness (so are not free).

        Parameters
        ----------
        centers : (n, 3) float
          Normalised sphere centres.
        radius : (n,) float
          Normalised radii.
        nodes : (n,) int
          The cover leaf of each centre (``ZeroSetCover.locate``); any leaf is sound, the test being
          geometric: the witness lies in the closed sphere.

        Returns
        -------
        (n,) bool
        """
        witness = self._points[nodes].astype(np.float64)
        squared = ((np.asarray(centers, dtype=np.float64) - witness) ** 2).sum(axis=1)
        with np.errstate(invalid="ignore"):
            return squared <= np.asarray(radius, dtype=np.float64) ** 2


def _crossed_leaf_lattice(cover: ZeroSetCover, lower: np.ndarray, size: np.ndarray) -> np.ndarray:
    """The corners and centres of the given leaves, each point once, as float32-exact normalised points (m, 3).

    Keys on the finest grid at half a cell (a centre of a finest leaf lies half a cell from its corners),
    so that the corners shared by neighbouring leaves are evaluated once.
    """
    if not len(size):
        return np.empty((0, 3))
    half_cell = 0.5 * cover.root_cell / 2 ** (cover.levels - 1)
    first = np.rint((lower - cover.lo) / half_cell).astype(np.int64)
    span = np.rint(size / half_cell).astype(np.int64)
    keys = [first + OCTANTS[octant] * span[:, None] for octant in range(8)] + [first + span[:, None] // 2]
    keys = np.unique(np.concatenate(keys), axis=0)
    points = (cover.lo + keys * half_cell).astype(np.float32)
    return points.astype(np.float64)
