"""Quality report of a fitted field against the input mesh.

Distances to the mesh are exact point-to-triangle distances (libigl's AABB
tree); inside/outside comes from the generalized winding number, so the
report works on open meshes too. All lengths are normalised units (longest
bbox side = 2).
"""

from __future__ import annotations

import igl
import numpy as np
import trimesh

from .detail import FieldFunction, project_to_zero_set
from .sampling import BOX_PADDING, sample_surface, separates, winding_inside, winding_number


def mesh_distance(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """Exact unsigned distance to the mesh's triangles.

    points : (n, 3) float -> (n,) float64
    """
    return mesh_closest_points(mesh, points)[0]


def mesh_closest_points(mesh: trimesh.Trimesh, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact distance to the mesh and the closest point on it.

    points : (n, 3) float -> distances (n,) float64, closest (n, 3) float64
    """
    distances, _, closest = mesh_closest_faces(mesh, points)
    return distances, closest


def mesh_closest_faces(mesh: trimesh.Trimesh, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact distance to the mesh, the index of the closest face and the closest point on it.

    points : (n, 3) float -> distances (n,) float64, faces (n,) int64, closest (n, 3) float64
    """
    squared, faces, closest = igl.point_mesh_squared_distance(
        np.ascontiguousarray(points, dtype=np.float64),
        np.ascontiguousarray(mesh.vertices, dtype=np.float64),
        np.ascontiguousarray(mesh.faces, dtype=np.int64),
    )
    return np.sqrt(squared), np.asarray(faces, dtype=np.int64).reshape(-1), np.asarray(closest, dtype=np.float64)


def signed_mesh_distance(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """Reference SDF: exact distance, negative where the winding number says inside.

    points : (n, 3) float -> (n,) float64
    """
    return np.where(winding_inside(mesh, points), -1.0, 1.0) * mesh_distance(mesh, points)


def _stats(values: np.ndarray) -> dict:
    values = np.asarray(values, dtype=np.float64)
    if values.size == 0:
        return {"mean": None, "p99": None, "max": None}
    return {"mean": float(values.mean()), "p99": float(np.quantile(values, 0.99)), "max": float(values.max())}


# |F| may exceed the exact distance by this much before a point counts as overestimated (normalised units)
OVERESTIMATION_SLACK = 1e-3

# Where an open mesh leaves inside and outside undecided: a zero-set point of F where the winding number is
# within UNDECIDED_WINDING_BAND of 1/2 at the point and WINDING_OFFSET from it along each axis, both ways. F must
# close a hole there, and the mesh's own distance is no reference for where. Any point of a surface that
# separates inside from outside has a decided side within the offset (along some axis it crosses the surface),
# and a stray piece of zero set away from the mesh has a decided winding number (near 0 or 1): both still count.
UNDECIDED_WINDING_BAND = 0.3
WINDING_OFFSET = 2e-3


def undecided_points(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """Points where the mesh leaves inside and outside undecided (see UNDECIDED_WINDING_BAND).

    points : (n, 3) float, normalised -> (n,) bool
    """
    points = np.asarray(points, dtype=np.float64)
    if not len(points):
        return np.zeros(0, dtype=bool)
    offsets = np.vstack([np.zeros((1, 3)), WINDING_OFFSET * np.eye(3), -WINDING_OFFSET * np.eye(3)])
    winding = winding_number(mesh, (points[:, None, :] + offsets[None]).reshape(-1, 3)).reshape(len(points), -1)
    return (np.abs(winding - 0.5) < UNDECIDED_WINDING_BAND).all(axis=1)


def quality_report(
    mesh: trimesh.Trimesh,
    full_field: FieldFunction,
    network_field: FieldFunction,
    detail,
    step_bound,
    rng: np.random.Generator,
    *,
    samples: int = 50_000,
    tolerance: float = 1e-6,
) -> dict:
    """Measure F = f + d against the mesh.

    Parameters
    ----------
    full_field, network_field : callable
      (n, 3) float32 -> (values, gradients) of F and of f.
    detail : MultilevelDetail
      The detail field (its support and neighbour counts).
    step_bound : callable
      (points, radii) -> (n,) local bound on |grad F| in those balls.

    Returns
    -------
    report : dict
      ``surface_abs_F`` (|F| on fresh surface samples), ``zero_set_to_mesh``
      (distance of projected zero-set points to the mesh; catches spurious
      bubbles), ``sign_agreement``, ``far_field_relative_error``,
      ``max_grad_outside_support``, ``overestimation`` (share of uniform
      points where |F| > |SDF| + OVERESTIMATION_SLACK), ``neighbours_near_surface``
      (centres whose support holds a fresh surface point, all levels: the
      cost of a query there), ``network_surface_abs_f`` for comparison and
      ``where_meaningful`` (the surface statistics over the samples where the
      mesh separates inside from outside, and the zero set without the points
      where it leaves them undecided: on an open mesh the others measure
      nothing the mesh defines; on a closed one they are nearly all), all in
      normalised units.
    """
    surface, faces = trimesh.sample.sample_surface(mesh, int(samples), seed=rng)
    surface = np.asarray(surface, dtype=np.float64)
    separating = separates(mesh, surface, mesh.face_normals[faces], WINDING_OFFSET)
    surface_values, surface_gradients = full_field(surface.astype(np.float32))
    network_values, _ = network_field(surface.astype(np.float32))

    # Projection is the costly part (each step evaluates F and a local bound):
    # a smaller set of starts, half near the surface, half anywhere in the box
    # (those find spurious components away from it).
    starts = min(samples, 20_000)
    near = sample_surface(mesh, starts // 2, rng) + rng.normal(0.0, 0.02, size=(starts // 2, 3))
    box = rng.uniform(-1.0 - BOX_PADDING, 1.0 + BOX_PADDING, size=(starts - starts // 2, 3))
    projection = project_to_zero_set(full_field, np.concatenate([near, box]), tolerance=tolerance,
                                     max_steps=120, step_bound=step_bound)
    landed = projection.points[projection.converged]
    zero_set_distance = mesh_distance(mesh, landed) if len(landed) else np.zeros(0)
    undecided = undecided_points(mesh, landed)

    uniform = rng.uniform(-1.0 - BOX_PADDING, 1.0 + BOX_PADDING, size=(samples, 3))
    values, gradients = full_field(uniform.astype(np.float32))
    reference = signed_mesh_distance(mesh, uniform)
    sign_agreement = float(np.mean((values < 0) == (reference < 0)))
    diagonal = float(np.linalg.norm(mesh.bounds[1] - mesh.bounds[0]))
    far = np.abs(reference) > 0.05 * diagonal
    relative = np.abs(values[far] - reference[far]) / np.abs(reference[far])
    outside = ~detail.support_mask(uniform)
    grad_norm = np.linalg.norm(gradients[outside], axis=1)
    surface_distance_estimate = (np.abs(surface_values)
                                 / np.maximum(np.linalg.norm(surface_gradients, axis=1), 1e-12))
    return {
        "units": "normalised (longest bbox side = 2)",
        "samples": int(samples),
        "surface_abs_F": _stats(np.abs(surface_values)),
        # |F| / |grad F|: first-order distance to F's zero set; unlike |F| it does
        # not look better for a field that is merely flat near the surface
        "surface_distance_estimate": _stats(surface_distance_estimate),
        "network_surface_abs_f": _stats(np.abs(network_values)),
        "zero_set_to_mesh": {
            **_stats(zero_set_distance),
            "points": int(len(landed)),
            "not_converged": int((~projection.converged).sum()),
        },
        "sign_agreement": sign_agreement,
        "far_field_relative_error": {**_stats(relative), "threshold": 0.05 * diagonal},
        "max_grad_outside_support": float(grad_norm.max()) if grad_norm.size else None,
        "overestimation": {"fraction": float(np.mean(np.abs(values) > np.abs(reference) + OVERESTIMATION_SLACK)),
                           "slack_normalised": OVERESTIMATION_SLACK},
        "neighbours_near_surface": _stats(detail.neighbour_count(surface[: min(len(surface), 20_000)])),
        "where_meaningful": {
            "separating_share": float(separating.mean()),
            "surface_abs_F": _stats(np.abs(surface_values[separating])),
            "surface_distance_estimate": _stats(surface_distance_estimate[separating]),
            "zero_set_to_mesh": {**_stats(zero_set_distance[~undecided]), "undecided_points": int(undecided.sum())},
        },
    }
