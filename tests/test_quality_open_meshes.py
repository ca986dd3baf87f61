"""The quality report on open meshes: statistics where the mesh defines inside and outside."""

from __future__ import annotations

import numpy as np
import trimesh

from lipsdf.service.core.detail import DetailField
from lipsdf.worker.quality import quality_report, undecided_points

HALF = 0.5  # the box's half extent


def _box_sdf(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact signed distance to the box [-HALF, HALF]^3 (negative inside) and its gradient."""
    points = np.asarray(points, dtype=np.float64)
    q = np.abs(points) - HALF
    outside = np.maximum(q, 0.0)
    outside_norm = np.linalg.norm(outside, axis=1)
    inside = np.minimum(q.max(axis=1), 0.0)
    values = outside_norm + inside
    gradients = np.where(outside_norm[:, None] > 0, outside / np.maximum(outside_norm, 1e-300)[:, None], 0.0)
    deepest = np.eye(3)[np.argmax(q, axis=1)]
    gradients = np.where((outside_norm > 0)[:, None], gradients, deepest) * np.sign(points)
    return values, gradients


def test_an_open_mesh_is_judged_where_it_separates_inside_from_outside():
    """A box plus a sheet that bounds nothing, measured with the box's exact SDF: only the sheet is off."""
    box = trimesh.creation.box(extents=(2 * HALF,) * 3)
    sheet = trimesh.Trimesh(vertices=[[0.9, -0.2, -0.2], [0.9, 0.2, -0.2], [0.9, 0.2, 0.2], [0.9, -0.2, 0.2]],
                            faces=[[0, 1, 2], [0, 2, 3]])
    mesh = trimesh.util.concatenate([box, sheet])
    empty = DetailField(np.zeros((0, 3)), np.zeros(0), 0.1, "wendland-c2")
    report = quality_report(mesh, _box_sdf, _box_sdf, empty, lambda points, radii: np.ones(len(points)),
                            np.random.default_rng(0), samples=20_000)
    # the sheet (0.16 of 6.16 area units) lies 0.4 from the box: every sample counts it
    assert report["surface_abs_F"]["mean"] > 0.005
    meaningful = report["where_meaningful"]
    assert abs(meaningful["separating_share"] - 6.0 / 6.16) < 0.01
    assert meaningful["surface_abs_F"]["max"] < 1e-6
    assert meaningful["surface_distance_estimate"]["max"] < 1e-6
    # F's zero set is the box: every projected point lies on the mesh and is decided
    assert meaningful["zero_set_to_mesh"]["undecided_points"] == 0
    assert meaningful["zero_set_to_mesh"]["p99"] < 1e-5


def test_the_holes_of_an_open_mesh_are_undecided_and_stray_pieces_are_not():
    tube = trimesh.creation.cylinder(radius=0.3, height=1.6, sections=64)
    tube.update_faces(np.abs(tube.face_normals[:, 2]) < 0.5)  # drop both caps: an open tube
    points = np.array([[0.0, 0.0, 0.8],     # the centre of an open end, where F must close the tube
                       [0.05, 0.0, -0.8],   # near the centre of the other end
                       [0.3, 0.0, 0.0],     # on the wall: the mesh separates
                       [0.0, 0.0, 0.0],     # deep inside: a stray piece of zero set here is an error
                       [2.0, 0.0, 0.0]])    # far outside: likewise
    assert undecided_points(tube, points).tolist() == [True, True, False, False, False]
