"""examples/panda_planning_check.py on small analytic models: it runs, misses no contact pybullet finds, and agrees."""

from __future__ import annotations

import importlib.util
import re
import sys
from pathlib import Path

import pytest

pybullet = pytest.importorskip("pybullet", reason="pybullet (lipsdf[examples]) is not installed on this platform")
trimesh = pytest.importorskip("trimesh")

from lipsdf.service.api import create_app  # noqa: E402
from lipsdf.service.config import Settings  # noqa: E402
from tests.service_fixtures import make_sphere_bundle, running_server  # noqa: E402

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "panda_planning_check.py"


def load_example():
    spec = importlib.util.spec_from_file_location("panda_planning_check", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def obstacles(tmp_path_factory):
    """Two exact spheres (world radii 0.1 and 0.05 m) as models, and their meshes for pybullet."""
    root = tmp_path_factory.mktemp("panda")
    make_sphere_bundle(root / "store" / "ball", name="ball", scale=0.2)
    make_sphere_bundle(root / "store" / "small", name="small", scale=0.1)
    trimesh.creation.icosphere(subdivisions=4, radius=0.1).export(root / "ball.obj")
    trimesh.creation.icosphere(subdivisions=4, radius=0.05).export(root / "small.obj")
    return root


def test_the_panda_example_finds_every_contact_pybullet_finds(obstacles, capsys):
    example = load_example()
    with running_server(create_app(Settings(store=obstacles / "store", query_threads=2))) as url:
        code = example.main(["--url", url, "--steps", "24",
                             "--obstacle", f"ball={obstacles / 'ball.obj'}@0.55,0.0,0.45",
                             "--obstacle", f"small={obstacles / 'small.obj'}@0.3,0.45,0.5"])
    out = capsys.readouterr().out
    assert code == 0, out
    summary = re.search(r"pybullet contacts: (\d+); lipsdf not certified free: (\d+); verdicts agree on (\d+)%; "
                        r"missed contacts \(pybullet touching, lipsdf free\): (\d+)", out)
    assert summary, out
    contacts, flagged, agree, missed = map(int, summary.groups())
    assert contacts >= 4 and missed == 0 and flagged >= contacts and agree >= 80
    rows = [line.split() for line in out.splitlines() if re.match(r"^\s+\d+\s", line)]
    assert len(rows) == 24
    # where pybullet measures a separation, lipsdf's sphere clearance is at most it (the spheres enclose the
    # links) and within 0.1 m of it; where pybullet penetrates, lipsdf's clearance is not positive either
    # (penetration depths are measured differently, so only the sign is compared)
    for row in rows:
        if row[1].startswith(">"):
            continue
        pybullet_distance, clearance = float(row[1]), float(row[2])
        if pybullet_distance > 0:
            assert clearance <= pybullet_distance + 1e-3 and pybullet_distance - clearance < 0.1
        else:
            assert clearance <= 1e-3


def test_the_example_refuses_bad_obstacles_and_writes_meshes(tmp_path, capsys):
    example = load_example()
    with pytest.raises(SystemExit):
        example.main(["--obstacle", "nomesh"])
    with pytest.raises(SystemExit):
        example.main([])  # no obstacle
    assert example.main(["--write-obstacles", str(tmp_path)]) == 0
    for name in ("post", "shelf", "plate"):
        assert trimesh.load(tmp_path / f"{name}.obj").is_watertight


def test_the_example_prints_one_line_when_the_server_is_unreachable(tmp_path, capsys):
    example = load_example()
    mesh = tmp_path / "ball.obj"
    trimesh.creation.icosphere(radius=0.1).export(mesh)
    code = example.main(["--url", "http://127.0.0.1:9", "--obstacle", f"ball={mesh}@0.5,0,0.4", "--steps", "3"])
    err = capsys.readouterr().err
    assert code == 1 and len(err.strip().splitlines()) == 1 and err.startswith("lipsdf:")
