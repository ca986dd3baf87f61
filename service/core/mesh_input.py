"""Loading, checking and normalising input meshes."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from .errors import FeatureUnavailable

MESH_SUFFIXES = (".obj", ".stl", ".ply", ".off", ".glb", ".gltf")


class MeshError(ValueError):
    """The input mesh cannot be fitted (unreadable, empty, degenerate...)."""


@dataclass(frozen=True)
class NormalisedMesh:
    """A mesh scaled so its longest bounding-box side spans [-1, 1].

    ``world = center + scale * normalised``; world distances are ``scale``
    times normalised distances.

    Attributes
    ----------
    vertices : (v, 3) float64
      Normalised vertex positions.
    faces : (f, 3) int64
    center : (3,) float64
      World position of the normalised origin (bounding-box centre).
    scale : float
      Half the longest bounding-box side, world units.
    source : dict
      File name, sha256, size, counts and watertightness, for the manifest.
    """

    vertices: np.ndarray
    faces: np.ndarray
    center: np.ndarray
    scale: float
    source: dict

    @property
    def trimesh(self) -> trimesh.Trimesh:
        return trimesh.Trimesh(self.vertices, self.faces, process=False)

    def to_world(self, points: np.ndarray) -> np.ndarray:
        return self.center + self.scale * np.asarray(points)


_NON_ASCII_TO_QUESTION_MARK = bytes(range(128)) + b"?" * 128


def _ascii_ply_header(data: bytes) -> bytes:
    """PLY with its header made ASCII: trimesh decodes the header as UTF-8, and only comments may hold other text."""
    end = data.find(b"end_header")
    if end < 0:
        return data
    return data[:end].translate(_NON_ASCII_TO_QUESTION_MARK) + data[end:]


def _load_any(data: bytes, file_type: str) -> trimesh.Trimesh:
    import io

    if file_type == "ply":
        data = _ascii_ply_header(data)

    # process=False first: processing silently drops NaN vertices and the
    # faces using them, and a mesh with NaNs must be refused, not repaired.
    loaded = trimesh.load(io.BytesIO(data), file_type=file_type, force="mesh", process=False)
    if isinstance(loaded, trimesh.Scene):
        loaded = loaded.to_mesh()
    if not isinstance(loaded, trimesh.Trimesh):
        raise MeshError(f"file holds no triangle mesh (got {type(loaded).__name__})")
    if not np.isfinite(np.asarray(loaded.vertices, dtype=np.float64)).all():
        raise MeshError("mesh has NaN or infinite vertex coordinates")
    # merge duplicated vertices (texture seams) so watertightness is judged on geometry
    loaded.merge_vertices(merge_tex=True, merge_norm=True)
    loaded.remove_unreferenced_vertices()
    return loaded


def load_mesh_bytes(data: bytes, file_name: str) -> NormalisedMesh:
    """Parse mesh file bytes, check them and normalise.

    Parameters
    ----------
    data : bytes
      Contents of a .obj, .stl, .ply, .off, .glb or .gltf file (scenes are merged).
    file_name : str
      Name used for the format and in the manifest.

    Raises
    ------
    MeshError
      Unknown format, unreadable file, no faces, non-finite vertices or a
      degenerate (flat) bounding box.
    FeatureUnavailable
      A module the loaders need is missing from this installation (a server-side fault).
    """
    suffix = Path(file_name).suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise MeshError(f"unsupported mesh format {suffix or '(none)'!r}; expected one of {' '.join(MESH_SUFFIXES)}")
    if not data:
        raise MeshError("mesh file is empty")
    try:
        mesh = _load_any(data, suffix[1:])
    except MeshError:
        raise
    except ImportError as exc:
        # the server's installation is incomplete: the operator's problem, not the upload's
        raise FeatureUnavailable(
            f"this installation cannot read {suffix} meshes: the Python module {exc.name!r} is missing "
            "(install lipsdf[worker] with requirements/worker.txt)") from exc
    except Exception as exc:
        raise MeshError(f"cannot read mesh: {exc.__class__.__name__}: {exc}") from None
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    if len(faces) == 0 or len(vertices) == 0:
        raise MeshError(f"mesh has no faces: the file is not a readable {suffix} mesh, or it holds no triangles")
    if not np.isfinite(vertices).all():
        raise MeshError("mesh has NaN or infinite vertex coordinates")
    used = vertices[np.unique(faces)]
    lower, upper = used.min(axis=0), used.max(axis=0)
    extent = upper - lower
    longest = float(extent.max())
    if longest <= 0.0 or extent.min() <= 1e-6 * longest:
        raise MeshError("mesh bounding box is degenerate (flat: a point, line or plane has no inside)")
    areas = trimesh.triangles.area(vertices[faces])
    if float(areas.sum()) <= 0.0:
        raise MeshError("mesh faces have zero total area")
    center = (lower + upper) / 2.0
    scale = longest / 2.0
    watertight = bool(trimesh.Trimesh(vertices, faces, process=False).is_watertight)
    source = {
        "file_name": Path(file_name).name,
        "sha256": hashlib.sha256(data).hexdigest(),
        "bytes": len(data),
        "vertices": int(len(vertices)),
        "faces": int(len(faces)),
        "watertight": watertight,
        "bounds_world": {"min": lower.tolist(), "max": upper.tolist()},
    }
    return NormalisedMesh(
        vertices=(vertices - center) / scale,
        faces=faces,
        center=center,
        scale=scale,
        source=source,
    )


def load_mesh(path: str | Path) -> NormalisedMesh:
    """Read a mesh file from disk; see :func:`load_mesh_bytes`."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise MeshError(f"cannot read {path}: {exc.strerror}") from None
    return load_mesh_bytes(data, path.name)
