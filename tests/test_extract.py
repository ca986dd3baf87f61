"""Narrow-band marching cubes against analytic sphere and torus bundles."""

from __future__ import annotations

import contextlib
import io
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
import trimesh

from lipsdf.service.core.engine import SdfModel
from lipsdf.service.core.errors import InvalidInput
from lipsdf.service.core.extract import (MESH_FORMATS, check_format, extract_mesh, format_from_path, mesh_bytes,
                                  write_atomically)
from tests.service_fixtures import SPHERE_RADIUS, bumpy_detail, make_sphere_bundle, oracle_field
from tests.visual_fixtures import make_torus_bundle, torus_sdf

CENTER = np.array([1.0, -2.0, 0.5])
SCALE = 2.0


@pytest.fixture(scope="module")
def executor():
    with ThreadPoolExecutor(2) as pool:
        yield pool


@pytest.fixture(scope="module")
def sphere(tmp_path_factory, executor):
    bundle = make_sphere_bundle(tmp_path_factory.mktemp("sphere") / "sphere", center=CENTER, scale=SCALE)
    return SdfModel(bundle, executor)


@pytest.fixture(scope="module")
def bumpy(tmp_path_factory, executor):
    centers, weights, sigma = bumpy_detail(count=150, amplitude=0.04)
    bundle = make_sphere_bundle(tmp_path_factory.mktemp("bumpy") / "bumpy", center=CENTER, scale=SCALE,
                                centers=centers, weights=weights, sigma=sigma)
    return SdfModel(bundle, executor), (centers, weights, sigma)


@pytest.fixture(scope="module")
def torus(tmp_path_factory, executor):
    bundle = make_torus_bundle(tmp_path_factory.mktemp("torus") / "torus", center=CENTER, scale=SCALE)
    return SdfModel(bundle, executor)


def normalised(vertices):
    return (vertices - CENTER) / SCALE


def assert_same_mesh(a, b):
    assert np.array_equal(a.vertices, b.vertices)
    assert np.array_equal(a.faces, b.faces)


def test_sphere_vertices_on_the_surface_and_outward(sphere):
    mesh = extract_mesh(sphere, 40)
    voxel = mesh.grid.voxel_world
    assert voxel == pytest.approx((2 * SPHERE_RADIUS + 2 * 0.1) * SCALE / 40)
    radii = np.linalg.norm(mesh.vertices - CENTER, axis=1)
    assert len(radii) > 1000
    assert np.abs(radii - SPHERE_RADIUS * SCALE).max() < voxel
    surface = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    assert surface.is_watertight
    assert surface.volume == pytest.approx(4 / 3 * np.pi * (SPHERE_RADIUS * SCALE) ** 3, rel=0.02)
    outward = np.einsum("ij,ij->i", surface.face_normals, surface.triangles_center - CENTER)
    assert (outward > 0).all()


def test_torus_vertices_on_the_surface(torus):
    mesh = extract_mesh(torus, 48)
    assert mesh.grid.cells[2] < mesh.grid.cells[0] == 48  # cubic voxels, flat box
    distance = np.abs(torus_sdf(normalised(mesh.vertices))) * SCALE
    assert distance.max() < mesh.grid.voxel_world
    surface = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    assert surface.is_watertight and surface.euler_number == 0  # genus one


@pytest.mark.parametrize("options", [{}, {"level": 0.1}, {"level": -0.2}, {"include_detail": False}])
def test_narrow_band_equals_dense(bumpy, options):
    model, _ = bumpy
    narrow = extract_mesh(model, 36, **options)
    dense = extract_mesh(model, 36, dense=True, **options)
    assert len(narrow.faces) > 500
    assert_same_mesh(narrow, dense)
    assert narrow.stats["evaluated_nodes"] < dense.stats["evaluated_nodes"]


def test_narrow_band_skips_most_of_a_fine_grid(sphere):
    mesh = extract_mesh(sphere, 96)
    assert mesh.stats["evaluated_nodes"] < 0.2 * mesh.stats["grid_nodes"]


def test_level_offsets_the_surface(sphere):
    level = 0.15  # world
    mesh = extract_mesh(sphere, 40, level=level)
    radii = np.linalg.norm(mesh.vertices - CENTER, axis=1)
    assert np.abs(radii - (SPHERE_RADIUS * SCALE + level)).max() < mesh.grid.voxel_world
    assert mesh.grid.voxel_world > extract_mesh(sphere, 40).grid.voxel_world  # the box grew with the level


def test_detail_moves_the_surface_and_no_detail_is_the_network(bumpy):
    model, (centers, weights, sigma) = bumpy
    with_detail = extract_mesh(model, 40)
    network_only = extract_mesh(model, 40, include_detail=False)
    voxel = with_detail.grid.voxel_world
    sphere_error = np.abs(np.linalg.norm(network_only.vertices - CENTER, axis=1) - SPHERE_RADIUS * SCALE)
    assert sphere_error.max() < voxel
    field = oracle_field(normalised(with_detail.vertices), centers, weights, sigma) * SCALE
    assert np.abs(field).max() < voxel
    displaced = np.abs(np.linalg.norm(with_detail.vertices - CENTER, axis=1) - SPHERE_RADIUS * SCALE)
    assert displaced.max() > voxel


def test_level_set_missing_the_grid_gives_an_empty_mesh(sphere):
    mesh = extract_mesh(sphere, 16, level=-5.0)
    assert mesh.vertices.shape == (0, 3) and mesh.faces.shape == (0, 3)
    assert mesh_bytes(mesh, "ply").startswith(b"ply")
    for mesh_format in MESH_FORMATS:
        assert mesh_bytes(mesh, mesh_format)


@pytest.mark.parametrize("mesh_format", MESH_FORMATS)
def test_every_format_round_trips(sphere, mesh_format):
    mesh = extract_mesh(sphere, 16)
    data = mesh_bytes(mesh, mesh_format)
    back = trimesh.load(io.BytesIO(data), file_type=mesh_format, force="mesh")
    assert len(back.faces) == len(mesh.faces)
    assert np.abs(back.bounds - trimesh.Trimesh(mesh.vertices, mesh.faces).bounds).max() < 1e-4


def test_bad_options_are_refused(sphere):
    for resolution in (1, 0, 2.5, True):
        with pytest.raises(InvalidInput):
            extract_mesh(sphere, resolution)
    with pytest.raises(InvalidInput):
        extract_mesh(sphere, 8, level=float("nan"))
    with pytest.raises(InvalidInput):
        check_format("fbx")
    with pytest.raises(InvalidInput):
        format_from_path("surface")
    assert format_from_path("out/Surface.PLY") == "ply"


def test_atomic_write_leaves_no_temporary(tmp_path):
    target = write_atomically(tmp_path / "sub" / "mesh.ply", b"abc")
    assert target.read_bytes() == b"abc"
    assert [p.name for p in target.parent.iterdir()] == ["mesh.ply"]


def test_mesh_cli_writes_the_mesh(tmp_path, capsys):
    from lipsdf.worker.cli import main

    make_sphere_bundle(tmp_path / "sphere", center=CENTER, scale=SCALE)
    out = tmp_path / "out" / "surface.obj"
    assert main(["mesh", str(tmp_path / "sphere"), "--out", str(out), "--resolution", "20"]) == 0
    assert "faces" in capsys.readouterr().out
    mesh = trimesh.load(out, force="mesh")
    assert np.abs(np.linalg.norm(mesh.vertices - CENTER, axis=1) - SPHERE_RADIUS * SCALE).max() < 0.15
    assert main(["mesh", str(tmp_path / "sphere"), "--out", str(tmp_path / "s.stl"), "--resolution", "12",
                 "--level", "0.1", "--no-detail", "--quiet"]) == 0
    assert capsys.readouterr().out == ""


@pytest.mark.parametrize(("arguments", "status", "message"), [
    (["NOWHERE", "--out", "{tmp}/a.ply"], 1, "is not a directory"),
    (["{bundle}", "--out", "{tmp}/a.fbx"], 2, "unknown mesh format"),
    (["{bundle}", "--out", "{tmp}/a"], 2, "cannot tell the mesh format"),
    (["{bundle}", "--out", "{tmp}/a.ply", "--format", "obj"], 2, "does not match"),
    (["{bundle}", "--out", "{tmp}/a.ply", "--resolution", "1"], 2, "at least 2"),
    (["{bundle}", "--out", "{tmp}/a.ply", "--level", "nan"], 2, "finite"),
    (["{bundle}"], 2, "--out"),
])
def test_mesh_cli_refuses_bad_input(tmp_path, capsys, arguments, status, message):
    from lipsdf.worker.cli import main

    make_sphere_bundle(tmp_path / "sphere")
    filled = [a.format(tmp=tmp_path, bundle=tmp_path / "sphere") for a in arguments]
    with pytest.raises(SystemExit) if status == 2 else contextlib.nullcontext() as exited:
        assert main(["mesh", *filled]) == status
    if status == 2:
        assert exited.value.code == 2
    error = capsys.readouterr().err
    assert error.startswith("lipsdf mesh: error:") and message in error
    assert not list(tmp_path.glob("a*"))
