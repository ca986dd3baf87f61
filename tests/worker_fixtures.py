"""Helpers for the worker tests: tiny fits of procedural meshes that run in seconds."""

from __future__ import annotations

import numpy as np
import trimesh

from lipsdf.service.core.fit_config import FitConfig
from lipsdf.service.core.mesh_input import NormalisedMesh, load_mesh_bytes

# Small enough for seconds on 2 cores, large enough that the detail field
# visibly corrects the network.
TINY = FitConfig(samples=30_000, epochs=6, layers=4, width=32, batch_size=512, muon_lr=0.02, adam_lr=2e-3,
                 centers=4000, quality_samples=4000, projection_steps=300, preview=False)


def procedural_mesh(kind: str = "torus") -> NormalisedMesh:
    if kind == "torus":
        mesh = trimesh.creation.torus(major_radius=1.0, minor_radius=0.4, major_sections=48, minor_sections=24)
    elif kind == "box":
        mesh = trimesh.creation.box(extents=(1.0, 0.7, 0.5))
    else:
        mesh = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    return load_mesh_bytes(mesh.export(file_type="ply"), f"{kind}.ply")


def random_surface_points(mesh: NormalisedMesh, count: int, seed: int) -> np.ndarray:
    points, _ = trimesh.sample.sample_surface(mesh.trimesh, count, seed=seed)
    return np.asarray(points)
