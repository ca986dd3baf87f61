"""Reading meshes: every listed format, ASCII and binary, any text encoding; junk is refused as junk, and a
module missing from the installation is a server-side fault (503 / exit 3), never the user's bad input."""

from __future__ import annotations

import sys

import httpx
import numpy as np
import pytest
import trimesh

from lipsdf.service.api import create_app
from lipsdf.service.config import Settings
from lipsdf.service.core.errors import FeatureUnavailable
from lipsdf.service.core.mesh_input import MESH_SUFFIXES, MeshError, load_mesh_bytes
from lipsdf.worker.cli import main

from tests.jobs_fixtures import TINY_OPTIONS, submit
from tests.service_fixtures import running_server

LATIN_1 = "Créé par Blender".encode("latin-1")


def _box_files() -> dict[str, tuple[str, bytes, bytes]]:
    """Case -> (suffix, UTF-8 file, the same file with a Latin-1 comment or name where the format allows one)."""
    box = trimesh.creation.box(extents=(1.0, 2.0, 3.0))
    obj = box.export(file_type="obj").encode()
    stl_ascii = trimesh.exchange.stl.export_stl_ascii(box).encode()
    ply_ascii = trimesh.exchange.ply.export_ply(box, encoding="ascii")
    ply_binary = trimesh.exchange.ply.export_ply(box, encoding="binary")
    off = box.export(file_type="off").encode()
    gltf = trimesh.exchange.gltf.export_gltf(box, embed_buffers=True)["model.gltf"]
    stl_binary = box.export(file_type="stl")
    glb = box.export(file_type="glb")
    return {
        "obj": (".obj", obj, b"# " + LATIN_1 + b"\n" + obj),
        "stl ascii": (".stl", stl_ascii, stl_ascii.replace(b"solid", b"solid " + LATIN_1, 1)),
        "stl binary": (".stl", stl_binary, LATIN_1 + stl_binary[len(LATIN_1):]),
        "ply ascii": (".ply", ply_ascii, ply_ascii.replace(b"ascii 1.0\n", b"ascii 1.0\ncomment " + LATIN_1 + b"\n", 1)),
        "ply binary": (".ply", ply_binary,
                       ply_binary.replace(b"binary_little_endian 1.0\n",
                                          b"binary_little_endian 1.0\ncomment " + LATIN_1 + b"\n", 1)),
        "off": (".off", off, off.replace(b"OFF\n", b"OFF\n# " + LATIN_1 + b"\n", 1)),
        "glb": (".glb", glb, glb),
        "gltf": (".gltf", gltf, gltf.replace(b'"asset":{', b'"asset":{"copyright":"' + LATIN_1 + b'",', 1)),
    }


BOX_FILES = _box_files()


def test_every_listed_suffix_is_covered():
    assert {suffix for suffix, _, _ in BOX_FILES.values()} == set(MESH_SUFFIXES)


@pytest.mark.parametrize("case", sorted(BOX_FILES))
@pytest.mark.parametrize("encoding", ["utf-8", "latin-1"])
def test_each_format_reads_in_any_text_encoding(case, encoding):
    suffix, utf8, latin1 = BOX_FILES[case]
    data = utf8 if encoding == "utf-8" else latin1
    if encoding == "latin-1" and case not in ("glb",):
        assert LATIN_1 in data, "the Latin-1 variant must really carry non-UTF-8 bytes"
    mesh = load_mesh_bytes(data, "box" + suffix)
    assert len(mesh.faces) == 12
    assert mesh.source["watertight"]
    np.testing.assert_allclose(mesh.source["bounds_world"]["max"], [0.5, 1.0, 1.5], atol=1e-6)


@pytest.mark.parametrize("suffix", MESH_SUFFIXES)
def test_random_bytes_are_refused_as_not_a_mesh(suffix):
    data = np.random.default_rng(7).bytes(5000)
    with pytest.raises(MeshError):
        load_mesh_bytes(data, "noise" + suffix)


def _without_charset_normalizer(monkeypatch):
    monkeypatch.setitem(sys.modules, "charset_normalizer", None)


def test_a_missing_loader_module_is_an_installation_fault(monkeypatch):
    _without_charset_normalizer(monkeypatch)
    _, _, latin1 = BOX_FILES["obj"]
    with pytest.raises(FeatureUnavailable, match="charset_normalizer"):
        load_mesh_bytes(latin1, "box.obj")


def test_a_missing_loader_module_answers_503_not_422(tmp_path, monkeypatch):
    _without_charset_normalizer(monkeypatch)
    settings = Settings(store=tmp_path / "store", query_threads=1, workers=0)
    with running_server(create_app(settings)) as url, httpx.Client(base_url=url, timeout=30) as client:
        response = submit(client, BOX_FILES["obj"][2], TINY_OPTIONS, file_name="box.obj")
        assert response.status_code == 503, response.text
        assert "charset_normalizer" in response.json()["error"]["message"]
        assert client.get("/v1/jobs").json()["jobs"] == []


def test_a_missing_loader_module_exits_3_in_the_cli(tmp_path, monkeypatch, capsys):
    _without_charset_normalizer(monkeypatch)
    path = tmp_path / "box.obj"
    path.write_bytes(BOX_FILES["obj"][2])
    out = tmp_path / "model"
    assert main(["fit", str(path), "--out", str(out), "--quiet"]) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "charset_normalizer" in err[0] and err[0].startswith("lipsdf fit: error:")
    assert not out.exists()
