"""Training samples, inside/outside labels and RBF centre placement.

All functions work in normalised coordinates (longest bbox side = 2) and are
vectorised; every random draw comes from the ``numpy.random.Generator`` passed
in, so a seed fixes the result.
"""

from __future__ import annotations

import igl
import numpy as np
import trimesh

# Padding of the uniform sampling box around [-1, 1]^3, normalised units.
BOX_PADDING = 0.1


def sample_surface(mesh: trimesh.Trimesh, count: int, rng: np.random.Generator) -> np.ndarray:
    """Area-uniform random points on the surface.

    Returns
    -------
    points : (count, 3) float64
    """
    points, _ = trimesh.sample.sample_surface(mesh, int(count), seed=rng)
    return np.asarray(points, dtype=np.float64)


def winding_number(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """The generalized winding number (libigl's fast approximation, Barill et al. 2018).

    points : (n, 3) float -> (n,) float64; about 1 inside, 0 outside, in between where an open mesh leaves
    inside and outside undecided.
    """
    vertices = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
    faces = np.ascontiguousarray(mesh.faces, dtype=np.int64)
    query = np.ascontiguousarray(points, dtype=np.float64)
    return np.asarray(igl.fast_winding_number(vertices, faces, query), dtype=np.float64)


def winding_inside(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """Inside test by the generalized winding number (robust to holes and soups).

    Parameters
    ----------
    points : (n, 3) float

    Returns
    -------
    inside : (n,) bool
      True where the fast winding number (libigl, Barill et al. 2018) is >= 0.5.
    """
    return winding_number(mesh, points) >= 0.5


def separates(mesh: trimesh.Trimesh, points: np.ndarray, normals: np.ndarray, offset: float = 2e-3) -> np.ndarray:
    """Whether the mesh separates inside from outside at surface points.

    points, normals : (n, 3) float (normals of unit length) -> (n,) bool: the winding-number label differs
    ``offset`` to either side along the normal. False on the sheets of an open or non-manifold mesh that bound
    nothing (F need not vanish there); true almost everywhere on a closed mesh.
    """
    ahead, behind = labels_across(mesh, points, normals, offset)
    return ahead != behind


def labels_across(mesh: trimesh.Trimesh, points: np.ndarray, normals: np.ndarray,
                  offset: float) -> tuple[np.ndarray, np.ndarray]:
    """(inside at points + offset normals, inside at points - offset normals): (n,) bool each."""
    return winding_inside(mesh, points + offset * normals), winding_inside(mesh, points - offset * normals)


def separating_surface_points(mesh: trimesh.Trimesh, count: int, rng: np.random.Generator, *,
                              offset: float = 2e-3, normals: bool = False):
    """Area-uniform surface points where the mesh separates inside from outside.

    A point is kept when the winding-number label differs ``offset`` to either
    side along its face normal; on an open or non-manifold mesh this drops the
    sheets that bound nothing (f need not vanish there), on a closed one it
    keeps nearly all.

    Returns
    -------
    points : (k, 3) float64, k <= count
    outward : (k, 3) float64, only with ``normals``
      Unit face normals turned to point from the inside label to the outside
      one (a face's own orientation is not trusted: scans and open meshes mix them).
    """
    points, faces = trimesh.sample.sample_surface(mesh, int(count), seed=rng)
    face_normals = np.asarray(mesh.face_normals[faces], dtype=np.float64)
    ahead, behind = labels_across(mesh, points, face_normals, offset)
    keep = ahead != behind
    kept = np.asarray(points[keep], dtype=np.float64)
    if not normals:
        return kept
    return kept, np.where(ahead[keep, None], -face_normals[keep], face_normals[keep])


def draw_training_points(
    mesh: trimesh.Trimesh,
    count: int,
    rng: np.random.Generator,
    *,
    uniform_fraction: float = 0.2,
    noise: float = 0.02,
) -> np.ndarray:
    """Unlabelled training points (paper section 4.1).

    ``uniform_fraction`` of the points are uniform in the padded box, the rest
    are surface samples displaced by isotropic Gaussian noise of std ``noise``.

    Returns
    -------
    points : (count, 3) float64
    """
    n_uniform = int(round(count * uniform_fraction))
    n_near = int(count) - n_uniform
    uniform = rng.uniform(-1.0 - BOX_PADDING, 1.0 + BOX_PADDING, size=(n_uniform, 3))
    near = sample_surface(mesh, n_near, rng) + rng.normal(0.0, noise, size=(n_near, 3))
    return np.concatenate([uniform, near])


def balance_classes(
    mesh: trimesh.Trimesh,
    points: np.ndarray,
    inside: np.ndarray,
    rng: np.random.Generator,
    noise: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Add jittered copies of the minority class until inside ~ outside.

    Copies are jittered by ``noise / 4`` and relabelled by winding number, so
    a copy that crossed the surface keeps its true label (and is dropped).

    Returns
    -------
    points : (m, 3) float64
    inside : (m,) bool
    """
    n_in = int(inside.sum())
    n_out = len(inside) - n_in
    if n_in == 0 or n_out == 0 or n_in == n_out:
        return points, inside
    minority = inside if n_in < n_out else ~inside
    deficit = abs(n_out - n_in)
    source = points[minority]
    extra = source[rng.integers(0, len(source), size=deficit)] + rng.normal(0.0, noise / 4.0, size=(deficit, 3))
    extra_inside = winding_inside(mesh, extra)
    keep = extra_inside == (n_in < n_out)
    return np.concatenate([points, extra[keep]]), np.concatenate([inside, extra_inside[keep]])


def cell_keys(points: np.ndarray, cell: float) -> np.ndarray:
    """One int64 key per point for its cell of a uniform grid of side ``cell``; keys sort x, then y, then z.

    points : (n, 3) float, within 2^20 cells of the origin on every axis.
    """
    index = np.floor(points / cell).astype(np.int64) + (1 << 20)
    return (index[:, 0] << 42) | (index[:, 1] << 21) | index[:, 2]


def blue_noise_centers(
    mesh: trimesh.Trimesh,
    count: int,
    rng: np.random.Generator,
    *,
    oversampling: int = 4,
    region: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """About ``count`` well-spread surface points for the RBF centres.

    Uniform random samples contain near-duplicates, which make the RBF matrix
    ill-conditioned and slow conjugate gradients down. We draw
    ``oversampling * count`` random candidates and keep, in each cell of a
    uniform grid whose size is chosen (by bisection) to leave about ``count``
    occupied cells, the candidate nearest the cell's centre.

    Parameters
    ----------
    count : int
      Target number of centres.
    region : ((3,), (3,)) float, optional
      Lower and upper corner of a box (normalised); only candidates inside it
      are kept (a partial detail field, paper section 4.3).

    Returns
    -------
    centers : (k, 3) float64
      k is within a few percent of ``count`` (fewer if the region holds little
      surface).
    """
    candidates = sample_surface(mesh, max(count * oversampling, count), rng)
    if region is not None:
        lower, upper = region
        inside = np.all((candidates >= lower) & (candidates <= upper), axis=1)
        candidates = candidates[inside]
        # keep the candidate density the same as for the whole surface
        count = max(1, int(round(count * inside.mean())))
    if len(candidates) <= count:
        return candidates
    low, high = 1e-6, 2.0
    for _ in range(40):
        cell = np.sqrt(low * high)
        occupied = np.unique(cell_keys(candidates, cell)).size
        if occupied > count:
            low = cell
        else:
            high = cell
        if abs(occupied - count) <= 0.01 * count:
            break
    return candidates[thin_to_cells(candidates, cell)]


def thin_to_cells(points: np.ndarray, cell: float) -> np.ndarray:
    """Indices (sorted) of one point per occupied cell of a grid of side ``cell``: the one nearest the cell's centre.

    points : (n, 3) float
    """
    keys = cell_keys(points, cell)
    offset = points / cell - np.floor(points / cell) - 0.5
    distance = np.einsum("ij,ij->i", offset, offset)
    order = np.lexsort((distance, keys))
    first = np.ones(len(order), dtype=bool)
    first[1:] = keys[order[1:]] != keys[order[:-1]]
    return np.sort(order[first])
