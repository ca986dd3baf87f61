"""Mesh extraction of a level set of F by narrow-band marching cubes.

The grid: cubic voxels over the model's world bounding box (the manifest's
``bounds_world`` joined with the detail centres, or the normalised cube
``[-1, 1]^3``), padded by ``DOMAIN_PADDING`` normalised units plus the level
when it is positive. ``resolution`` voxels span the longest side; the other
sides get as many voxels of the same size as they need.

Evaluating every node of a 400^3 grid through the network takes minutes, so
the grid is culled with the field's Lipschitz bound first. Blocks of voxels
are tested from coarse (``ROOT_BLOCK_CELLS`` voxels a side) to fine
(``LEAF_BLOCK_CELLS``): a block whose half-diagonal ``h`` is shorter than the
certified zero-free radius of ``F - level`` at its centre holds no crossing,
so it cannot produce a triangle. The radius comes from
:meth:`SdfModel.zero_free_radius`: ``|F(c) - level|`` outside the detail
support (F = f is 1-Lipschitz there) and at least ``|F(c) - level| / K``
inside it (with a local bound on ``|grad d|`` usually much tighter than the
bundle's K), i.e. a block is kept whenever ``|F(c) - level| <= K h``, and
whenever ``<= h`` where it misses the support. Only the nodes of the kept
leaf blocks are evaluated (or, for a poorly fitted network whose small |F|
defeats the culling, of the kept blocks of the level where refining stopped
paying, see ``MIN_CULLED_FRACTION``); every other node of the volume is set to a
constant with the sign of its (sign-constant) culled block. Marching cubes
then runs once on the whole volume: a voxel of a culled block has corners
of one sign and yields nothing, a voxel of a kept block has its true corner
values, so the result is the dense grid's mesh, vertex for vertex, without
seams to stitch. Memory is the float32 volume (4 bytes a node, 260 MB at
400^3) plus a byte a node for the evaluation mask.

Everything the caller sees is in world units: the level, the voxel size and
the vertices. F is negative inside; the faces are oriented with outward
normals (counter-clockwise seen from outside).
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import struct
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numba
import numpy as np

from .engine import DOMAIN_PADDING, SdfModel
from .errors import FeatureUnavailable, InvalidInput

MESH_FORMATS = ("ply", "obj", "stl", "glb")
MEDIA_TYPES = {
    "ply": "application/x-ply",
    "obj": "model/obj",
    "stl": "model/stl",
    "glb": "model/gltf-binary",
}

MIN_RESOLUTION = 2
# Block sizes of the culling hierarchy, in voxels a side (powers of two; the
# root tiles the grid, each kept block splits in eight until the leaf size).
ROOT_BLOCK_CELLS = 32
LEAF_BLOCK_CELLS = 2
# The bound holds for the exact network; its float32 evaluation is off by a
# few 1e-7 normalised units. A block is culled only with this much to spare.
ROUNDING_MARGIN_NORMALISED = 1e-5
# When the level before the leaves culls less than this fraction of its
# blocks (a poorly fitted network whose |F| is far below the distance), the
# last refinement costs more evaluations than it saves: the kept blocks are
# evaluated whole.
MIN_CULLED_FRACTION = 0.1
# Nodes per field evaluation batch: bounds the temporary coordinate arrays.
EVALUATION_BATCH = 1 << 18
# Value given to nodes of culled blocks (normalised units, times their sign):
# any non-zero number works, marching cubes only interpolates on voxels
# whose corners differ in sign, and those are never in culled blocks.
CULLED_FILL = 1.0


@dataclass(frozen=True)
class Grid:
    """A grid of cubic voxels in world coordinates.

    Attributes
    ----------
    origin_world : (3,) float64
      World position of node (0, 0, 0).
    voxel_world : float
      Edge length of every voxel, world units.
    cells : (3,) int64
      Voxels along x, y, z; there are ``cells + 1`` nodes along each axis.
    """

    origin_world: np.ndarray
    voxel_world: float
    cells: np.ndarray

    @property
    def node_shape(self) -> tuple[int, int, int]:
        return tuple(int(c) + 1 for c in self.cells)

    @property
    def node_count(self) -> int:
        return int(np.prod(self.node_shape))

    def node_points(self, indices: np.ndarray) -> np.ndarray:
        """World positions of nodes.

        indices : (m, 3) int -> (m, 3) float64 world coordinates.
        """
        return self.origin_world + np.asarray(indices, dtype=np.float64) * self.voxel_world


@dataclass
class ExtractedMesh:
    """A triangle mesh of a level set of F.

    Attributes
    ----------
    vertices : (V, 3) float64
      World coordinates.
    faces : (T, 3) int64
      Vertex indices, counter-clockwise seen from outside (F > level).
    grid : Grid
      The voxel grid it was extracted on.
    level_world : float
      The iso-value, world units.
    include_detail : bool
      False when extracted from the network f alone.
    stats : dict
      Work done: nodes evaluated versus in the grid, block counts, seconds
      per stage.
    """

    vertices: np.ndarray
    faces: np.ndarray
    grid: Grid
    level_world: float
    include_detail: bool
    stats: dict = field(default_factory=dict)


class FieldSampler:
    """F (or the network f alone) of a loaded model, for extraction.

    Values come in normalised units (world F divided by the model's scale),
    at world points, evaluated on the model's thread pool.

    Parameters
    ----------
    model : SdfModel
    include_detail : bool
      False samples the network f alone (``F - d``); f is 1-Lipschitz.
    """

    def __init__(self, model: SdfModel, include_detail: bool = True):
        self.model = model
        self.include_detail = include_detail

    def to_normalised(self, points_world: np.ndarray) -> np.ndarray:
        return (points_world - self.model.center) / self.model.scale

    def values(self, points_world: np.ndarray) -> np.ndarray:
        """Field values at world points.

        points_world : (m, 3) float -> (m,) float64, normalised units.
        """
        values = self.model.value(points_world) / self.model.scale
        if not self.include_detail and self.model.detail.count:
            values = values - self.model.detail.evaluate(self.to_normalised(points_world))
        return values

    def zero_free_radius(self, points_world: np.ndarray, abs_offset: np.ndarray) -> np.ndarray:
        """Radius of a ball around each point where ``field - level`` keeps its sign.

        points_world : (m, 3) float; abs_offset : (m,) ``|field - level|``,
        normalised units -> (m,) float64 radius, normalised units.
        """
        if not self.include_detail:
            return np.asarray(abs_offset, dtype=np.float64)
        return self.model.zero_free_radius(self.to_normalised(points_world), abs_offset)


def _check_resolution(resolution) -> int:
    if isinstance(resolution, bool) or not isinstance(resolution, (int, np.integer)):
        raise InvalidInput("resolution must be an integer")
    if resolution < MIN_RESOLUTION:
        raise InvalidInput(f"resolution must be at least {MIN_RESOLUTION}, got {resolution}")
    return int(resolution)


def _check_level(level) -> float:
    if isinstance(level, bool) or not isinstance(level, (int, float, np.floating, np.integer)):
        raise InvalidInput("level must be a number")
    level = float(level)
    if not math.isfinite(level):
        raise InvalidInput("level must be finite")
    return level


def model_box_world(model: SdfModel) -> tuple[np.ndarray, np.ndarray]:
    """World bounding box of the model: manifest bounds, joined with the detail centres.

    Returns
    -------
    lo, hi : (3,) float64
      World coordinates; ``[-1, 1]^3`` normalised when the manifest has no
      usable ``bounds_world``.
    """
    bounds = model.manifest.get("bounds_world")
    try:
        lo = np.asarray(bounds["min"], dtype=np.float64)
        hi = np.asarray(bounds["max"], dtype=np.float64)
        if lo.shape != (3,) or hi.shape != (3,) or not np.isfinite([lo, hi]).all() or (hi < lo).any():
            raise ValueError
    except (TypeError, KeyError, ValueError):
        lo = model.center - model.scale
        hi = model.center + model.scale
    if model.detail.count:
        centers_world = model.center + model.scale * model.detail.centers
        lo = np.minimum(lo, centers_world.min(axis=0))
        hi = np.maximum(hi, centers_world.max(axis=0))
    return lo, hi


def extraction_grid(model: SdfModel, resolution: int, level_world: float = 0.0) -> Grid:
    """The voxel grid a mesh of ``resolution`` is extracted on.

    Parameters
    ----------
    model : SdfModel
    resolution : int
      Voxels along the longest side of the padded box, >= 2.
    level_world : float
      Iso-value, world units: a positive level grows the surface, so the
      padding grows with it.
    """
    resolution = _check_resolution(resolution)
    lo, hi = model_box_world(model)
    padding = (DOMAIN_PADDING + max(level_world / model.scale, 0.0)) * model.scale
    lo, hi = lo - padding, hi + padding
    extent = hi - lo
    voxel = float(extent.max()) / resolution
    cells = np.maximum(np.ceil(extent / voxel - 1e-9), 1).astype(np.int64)
    cells[int(np.argmax(extent))] = resolution
    middle = 0.5 * (lo + hi)
    origin = middle - 0.5 * cells * voxel
    return Grid(origin_world=origin, voxel_world=voxel, cells=cells)


@numba.njit(cache=True, nogil=True)
def _fill_blocks(volume, lo, hi, value):
    """Set every node of the blocks [lo, hi] (inclusive node ranges) of a 3-D array to ``value``."""
    for block in range(lo.shape[0]):
        for x in range(lo[block, 0], hi[block, 0] + 1):
            for y in range(lo[block, 1], hi[block, 1] + 1):
                for z in range(lo[block, 2], hi[block, 2] + 1):
                    volume[x, y, z] = value


def _evaluate_nodes(sampler: FieldSampler, grid: Grid, linear: np.ndarray, level_normalised: float,
                    volume: np.ndarray) -> None:
    """Write ``field - level`` (float32, normalised units) at the nodes ``linear`` into ``volume``."""
    flat = volume.reshape(-1)
    for start in range(0, linear.size, EVALUATION_BATCH):
        chunk = linear[start:start + EVALUATION_BATCH]
        indices = np.column_stack(np.unravel_index(chunk, grid.node_shape))
        flat[chunk] = sampler.values(grid.node_points(indices)) - level_normalised


def _dense_volume(sampler: FieldSampler, grid: Grid, level_normalised: float) -> tuple[np.ndarray, dict]:
    volume = np.empty(grid.node_shape, dtype=np.float32)
    for start in range(0, grid.node_count, EVALUATION_BATCH):
        batch = np.arange(start, min(start + EVALUATION_BATCH, grid.node_count), dtype=np.int64)
        _evaluate_nodes(sampler, grid, batch, level_normalised, volume)
    return volume, {"evaluated_nodes": grid.node_count}


def _root_blocks(cells: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    counts = -(-cells // size)
    starts = np.stack(np.meshgrid(*(np.arange(c) * size for c in counts), indexing="ij"), axis=-1).reshape(-1, 3)
    return starts.astype(np.int64), np.minimum(starts + size, cells).astype(np.int64)


def _split_blocks(lo: np.ndarray, hi: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Children of aligned blocks of nominal ``size`` voxels: eight of ``size / 2``, clipped, empty ones dropped."""
    half = size // 2
    offsets = np.array([[i, j, k] for i in (0, half) for j in (0, half) for k in (0, half)], dtype=np.int64)
    child_lo = (lo[:, None, :] + offsets[None, :, :]).reshape(-1, 3)
    parent_hi = np.repeat(hi, len(offsets), axis=0)
    child_hi = np.minimum(child_lo + half, parent_hi)
    keep = (child_lo < parent_hi).all(axis=1)
    return child_lo[keep], child_hi[keep]


def _narrow_band_volume(sampler: FieldSampler, grid: Grid, level_normalised: float) -> tuple[np.ndarray, dict]:
    voxel_normalised = grid.voxel_world / sampler.model.scale
    lo, hi = _root_blocks(grid.cells, ROOT_BLOCK_CELLS)
    size = ROOT_BLOCK_CELLS
    culled_inside: list[tuple[np.ndarray, np.ndarray]] = []
    # Centres of kept blocks that fall on a grid node (every unclipped block
    # of 2 voxels or more): their tested values are node values, reused.
    known_index: list[np.ndarray] = []
    known_offset: list[np.ndarray] = []
    tested = 0
    while lo.shape[0]:
        centres = grid.node_points(0.5 * (lo + hi))
        half_diagonal = 0.5 * voxel_normalised * np.linalg.norm(hi - lo, axis=1)
        offset = sampler.values(centres) - level_normalised
        radius = sampler.zero_free_radius(centres, np.abs(offset))
        culled = radius > half_diagonal + ROUNDING_MARGIN_NORMALISED
        tested += lo.shape[0]
        inside = culled & (offset < 0.0)
        culled_inside.append((lo[inside], hi[inside]))
        kept = ~culled
        on_node = kept & ((lo + hi) % 2 == 0).all(axis=1)
        known_index.append(np.ravel_multi_index(((lo[on_node] + hi[on_node]) // 2).T, grid.node_shape))
        known_offset.append(offset[on_node])
        lo, hi = lo[kept], hi[kept]
        # Testing the children costs 8 evaluations per kept block, against
        # (size + 1)^3 nodes: negligible for large blocks (which are nearly
        # all kept even for a good field), a third of the nodes at the last
        # split. Only that split is skipped when culling is not paying.
        hopeless = size <= 2 * LEAF_BLOCK_CELLS and kept.mean() > 1.0 - MIN_CULLED_FRACTION
        if size <= LEAF_BLOCK_CELLS or hopeless:
            break
        lo, hi = _split_blocks(lo, hi, size)
        size //= 2

    volume = np.full(grid.node_shape, CULLED_FILL, dtype=np.float32)
    for block_lo, block_hi in culled_inside:
        _fill_blocks(volume, block_lo, block_hi, np.float32(-CULLED_FILL))

    reused = np.concatenate(known_index) if known_index else np.zeros(0, np.int64)
    volume.reshape(-1)[reused] = np.concatenate(known_offset) if known_offset else np.zeros(0)
    nodes = _block_nodes(grid, lo, hi, skip=reused)
    _evaluate_nodes(sampler, grid, nodes, level_normalised, volume)
    stats = {"evaluated_nodes": int(nodes.size) + tested, "block_centres_tested": tested,
             "kept_blocks": int(lo.shape[0]), "kept_block_cells": size}
    return volume, stats


def _block_nodes(grid: Grid, lo: np.ndarray, hi: np.ndarray, skip: np.ndarray) -> np.ndarray:
    """Sorted linear indices of the nodes of the blocks ``[lo, hi]`` (shared nodes once), less those in ``skip``."""
    marked = np.zeros(grid.node_shape, dtype=np.bool_)
    _fill_blocks(marked, lo, hi, True)
    marked.reshape(-1)[skip] = False
    return np.flatnonzero(marked)


def extract_mesh(model: SdfModel, resolution: int, *, level: float = 0.0, include_detail: bool = True,
                 dense: bool = False) -> ExtractedMesh:
    """Mesh of the level set ``F = level`` by marching cubes.

    Parameters
    ----------
    model : SdfModel
      Loaded model (``SdfModel(read_bundle(path), executor)``).
    resolution : int
      Voxels along the longest side of the padded bounding box, >= 2.
    level : float
      Iso-value, world units (0: the surface; > 0: an offset surface
      outside it).
    include_detail : bool
      False extracts the network f alone (no detail field).
    dense : bool
      Evaluate every node instead of culling (slow; the reference the
      narrow band is checked against).

    Returns
    -------
    ExtractedMesh
      World-unit vertices; no faces when the level set misses the grid.

    Raises
    ------
    InvalidInput
      Bad resolution or level.
    FeatureUnavailable
      scikit-image is not installed.
    """
    try:
        from skimage.measure import marching_cubes  # noqa: PLC0415 - only needed here
    except ImportError:
        raise FeatureUnavailable("mesh extraction needs scikit-image, which this installation lacks "
                                 "(pip install scikit-image)") from None

    level = _check_level(level)
    grid = extraction_grid(model, resolution, level)
    sampler = FieldSampler(model, include_detail)
    level_normalised = level / model.scale
    started = time.perf_counter()
    build = _dense_volume if dense else _narrow_band_volume
    volume, stats = build(sampler, grid, level_normalised)
    evaluated = time.perf_counter()
    vertices = np.zeros((0, 3))
    faces = np.zeros((0, 3), dtype=np.int64)
    if volume.min() < 0.0 < volume.max():
        try:
            # spacing 1: vertices stay in float32 grid indices (exact enough);
            # "descent" (with the axis order marching_cubes uses) orients the
            # faces outward for a field that grows outward.
            index_vertices, faces, _, _ = marching_cubes(volume, 0.0, gradient_direction="descent")
            vertices = grid.origin_world + index_vertices.astype(np.float64) * grid.voxel_world
            faces = faces.astype(np.int64)
        except RuntimeError:  # sign changes only through exact zeros: no surface
            pass
    del volume
    finished = time.perf_counter()
    stats.update({
        "grid_nodes": grid.node_count,
        "grid_cells": [int(c) for c in grid.cells],
        "voxel_world": grid.voxel_world,
        "method": "dense" if dense else "narrow-band",
        "seconds": {"evaluate": round(evaluated - started, 3), "marching_cubes": round(finished - evaluated, 3)},
    })
    return ExtractedMesh(vertices=vertices, faces=faces, grid=grid, level_world=level,
                         include_detail=include_detail, stats=stats)


def check_format(mesh_format: str) -> str:
    """Return the lower-cased format if it is one of ``MESH_FORMATS``, else raise InvalidInput."""
    name = str(mesh_format).lower().lstrip(".")
    if name not in MESH_FORMATS:
        raise InvalidInput(f"unknown mesh format {mesh_format!r}; expected one of {', '.join(MESH_FORMATS)}")
    return name


def mesh_bytes(mesh: ExtractedMesh, mesh_format: str) -> bytes:
    """The mesh encoded as a file: binary PLY (float64), text OBJ, binary STL, binary glTF (GLB).

    Written here rather than through a mesh library, so the service needs
    none. STL and glTF store float32 coordinates (their specifications).
    """
    mesh_format = check_format(mesh_format)
    vertices = np.ascontiguousarray(mesh.vertices, dtype=np.float64).reshape(-1, 3)
    faces = np.ascontiguousarray(mesh.faces, dtype=np.int64).reshape(-1, 3)
    return _ENCODERS[mesh_format](vertices, faces)


def _ply(vertices: np.ndarray, faces: np.ndarray) -> bytes:
    header = ("ply\nformat binary_little_endian 1.0\ncomment lipsdf level set, world units\n"
              f"element vertex {len(vertices)}\nproperty double x\nproperty double y\nproperty double z\n"
              f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n")
    records = np.empty(len(faces), dtype=[("count", "u1"), ("indices", "<i4", (3,))])
    records["count"] = 3
    records["indices"] = faces
    return header.encode("ascii") + vertices.astype("<f8").tobytes() + records.tobytes()


def _obj(vertices: np.ndarray, faces: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    buffer.write(b"# lipsdf level set, world units\n")
    np.savetxt(buffer, vertices, fmt="v %.10g %.10g %.10g")
    np.savetxt(buffer, faces + 1, fmt="f %d %d %d")
    return buffer.getvalue()


def _stl(vertices: np.ndarray, faces: np.ndarray) -> bytes:
    triangles = vertices[faces]
    normals = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
    lengths = np.linalg.norm(normals, axis=1, keepdims=True)
    normals = np.divide(normals, lengths, out=np.zeros_like(normals), where=lengths > 0.0)
    records = np.zeros(len(faces), dtype=[("normal", "<f4", (3,)), ("vertices", "<f4", (3, 3)), ("attribute", "<u2")])
    records["normal"] = normals
    records["vertices"] = triangles
    header = b"lipsdf level set, world units".ljust(80, b" ")
    return header + struct.pack("<I", len(faces)) + records.tobytes()


def _glb(vertices: np.ndarray, faces: np.ndarray) -> bytes:
    positions = vertices.astype("<f4").tobytes()
    indices = faces.astype("<u4").tobytes()
    document: dict = {"asset": {"version": "2.0", "generator": "lipsdf"}, "scene": 0, "scenes": [{"nodes": []}]}
    binary = b""
    if len(faces):
        binary = positions + indices
        document.update({
            "scenes": [{"nodes": [0]}],
            "nodes": [{"mesh": 0}],
            "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1, "mode": 4}]}],
            "buffers": [{"byteLength": len(binary)}],
            "bufferViews": [
                {"buffer": 0, "byteOffset": 0, "byteLength": len(positions), "target": 34962},
                {"buffer": 0, "byteOffset": len(positions), "byteLength": len(indices), "target": 34963},
            ],
            "accessors": [
                {"bufferView": 0, "componentType": 5126, "count": len(vertices), "type": "VEC3",
                 "min": vertices.astype(np.float32).min(axis=0).tolist(),
                 "max": vertices.astype(np.float32).max(axis=0).tolist()},
                {"bufferView": 1, "componentType": 5125, "count": faces.size, "type": "SCALAR"},
            ],
        })
    text = json.dumps(document, separators=(",", ":")).encode("utf-8")
    text += b" " * (-len(text) % 4)
    binary += b"\0" * (-len(binary) % 4)
    chunks = struct.pack("<II", len(text), 0x4E4F534A) + text
    if binary:
        chunks += struct.pack("<II", len(binary), 0x004E4942) + binary
    return struct.pack("<4sII", b"glTF", 2, 12 + len(chunks)) + chunks


_ENCODERS = {"ply": _ply, "obj": _obj, "stl": _stl, "glb": _glb}


def format_from_path(path: str | os.PathLike) -> str:
    """Mesh format named by a file's extension (``surface.ply`` -> ``ply``); raise InvalidInput otherwise."""
    suffix = Path(path).suffix
    if not suffix:
        raise InvalidInput(f"cannot tell the mesh format of {str(path)!r}: give a file extension or a format")
    return check_format(suffix)


def write_atomically(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to a temporary sibling of ``path``, then rename it into place."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(handle, "wb") as stream:
            stream.write(data)
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(temporary, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(temporary)
        raise
    return path


def stream_chunks(data: bytes, chunk_bytes: int = 1 << 20):
    """Yield ``data`` in pieces (for streamed HTTP responses)."""
    view = memoryview(data)
    for start in range(0, len(view), chunk_bytes):
        yield bytes(view[start:start + chunk_bytes])


__all__ = ["MESH_FORMATS", "MEDIA_TYPES", "ExtractedMesh", "FieldSampler", "Grid", "check_format",
           "extract_mesh", "extraction_grid", "format_from_path", "mesh_bytes", "model_box_world",
           "stream_chunks", "write_atomically"]
