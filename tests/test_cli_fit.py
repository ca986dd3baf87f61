"""`lipsdf fit` on the command line: bad input exits non-zero and writes nothing."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from lipsdf.worker.cli import main

REPO = Path(__file__).resolve().parents[1]
TINY_ARGS = ["--samples", "8000", "--epochs", "2", "--layers", "3", "--width", "16", "--centers", "800", "--quiet",
             "--no-preview"]


def _write(path: Path, content) -> Path:
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    return path


@pytest.fixture
def sphere_file(tmp_path):
    return _write(tmp_path / "ball.stl", trimesh.creation.icosphere(2).export(file_type="stl"))


def _bad_meshes(tmp_path):
    flat = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], [[0, 1, 2], [1, 3, 2]])
    return {
        "missing": (tmp_path / "nope.obj", "cannot read"),
        "empty": (_write(tmp_path / "empty.obj", b""), "empty"),
        "no faces": (_write(tmp_path / "points.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\n"), "no faces"),
        "nan": (_write(tmp_path / "nan.obj", "v 0 0 0\nv nan 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 3 4\n"), "NaN|infinite|no faces"),
        "flat": (_write(tmp_path / "flat.ply", flat.export(file_type="ply")), "degenerate"),
        "garbage": (_write(tmp_path / "junk.glb", b"\x00\x01garbage" * 10), "cannot read|no triangle|no faces"),
        "format": (_write(tmp_path / "mesh.xyz", "1 2 3\n"), "unsupported"),
    }


@pytest.mark.parametrize("case", ["missing", "empty", "no faces", "nan", "flat", "garbage", "format"])
def test_bad_mesh_exits_1_with_one_line_and_writes_nothing(tmp_path, capsys, case):
    path, reason = _bad_meshes(tmp_path)[case]
    out = tmp_path / "store" / "model"
    assert main(["fit", str(path), "--out", str(out), *TINY_ARGS]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("lipsdf fit: error:")
    import re

    assert re.search(reason, err[0]), err[0]
    assert not (tmp_path / "store").exists()


@pytest.mark.parametrize(
    "options",
    [
        ["--kernel", "gauss"],
        ["--preset", "slow"],
        ["--epochs", "0"],
        ["--centers", "-5"],
        ["--support-scale", "0"],
        ["--device", "tpu"],
        ["--region-box", "1", "1", "1", "0", "0", "0"],
        ["--epochs", "many"],
        ["--coarse-levels", "-1"],
        ["--coarse-levels", "9"],
        ["--center-bits", "7"],
        ["--center-bits", "12", "--detail-encoding", "float32"],
        ["--network-fallback", "big"],
        ["--network-fallback", "128x0"],
        ["--network-fallback-above", "-1"],
    ],
)
def test_bad_options_exit_2(tmp_path, capsys, sphere_file, options):
    out = tmp_path / "model"
    with pytest.raises(SystemExit) as exit_info:
        main(["fit", str(sphere_file), "--out", str(out), *TINY_ARGS, *options])
    assert exit_info.value.code == 2
    assert "error" in capsys.readouterr().err
    assert not out.exists()


def test_refuses_to_replace_a_directory_that_is_not_a_bundle(tmp_path, capsys, sphere_file):
    out = tmp_path / "documents"
    out.mkdir()
    (out / "thesis.tex").write_text("precious")
    assert main(["fit", str(sphere_file), "--out", str(out), *TINY_ARGS]) == 1
    assert (out / "thesis.tex").read_text() == "precious"


def test_fit_writes_bundle_and_prints_summary(tmp_path, sphere_file):
    out = tmp_path / "store" / "ball"
    result = subprocess.run(
        [sys.executable, "-m", "lipsdf.worker.cli", "fit", str(sphere_file), "--out", str(out), *TINY_ARGS,
         "--kernel", "wendland-c2", "--seed", "3", "--preview"],
        cwd=REPO, capture_output=True, text=True, timeout=600, env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    assert result.returncode == 0, result.stderr
    for key in ("sigma", "centres kept", "solver", "Lipschitz bound K", "|F| on surface", "zero set to mesh", "watertight"):
        assert key in result.stdout
    assert "wendland-c2 (requested)" in result.stdout
    from lipsdf.service.core.bundle import read_bundle

    bundle = read_bundle(out)
    # the default preset's refinement target (3e-5) is out of reach of 800 centres: rounds to the cap, summarised
    refinement = bundle.manifest["fit"]["refinement"]
    assert refinement["stopped"] == "centre cap 1200 reached" and len(bundle.centers) <= 1200 + 40
    assert "refinement target" in result.stdout and "centre cap 1200 reached" in result.stdout
    assert bundle.manifest["fit"]["zero_set_refinement"]["rounds"] == 1
    # the default preset's slope round ran: placed anchors or said why not, in the manifest and the summary
    slope = bundle.manifest["fit"]["slope_anchors"]
    assert slope["below_gradient"] == 0.7 and len(slope["added"]) == 1
    placed = slope["added"][0]
    summary = placed.get("skipped") or f"+{placed['centers']} off-surface centres"
    assert "slope anchors" in result.stdout and summary in result.stdout
    assert bundle.kernel == "wendland-c2"
    assert bundle.manifest["fit"]["config"]["seed"] == 3
    assert np.isfinite(bundle.lipschitz_bound)
    assert (out / "preview.png").read_bytes().startswith(b"\x89PNG")


def test_coarse_levels_reach_the_config_from_the_cli_and_a_job():
    from lipsdf.service.core.fit_config import config_from_options
    from lipsdf.worker.fit_cli import build_parser, config_from_args

    args = build_parser().parse_args(["mesh.obj", "--out", "x", "--coarse-levels", "0"])
    assert config_from_args(args).coarse_levels == 0
    assert config_from_options({"preset": "default"}).coarse_levels == 5
    assert config_from_options({"preset": "paper"}).coarse_levels == 0
    with pytest.raises(ValueError, match="coarse_levels"):
        config_from_options({"coarse_levels": 2.5})
    args = build_parser().parse_args(["mesh.obj", "--out", "x", "--surface-weight", "0.1"])
    assert config_from_args(args).surface_weight == 0.1
    assert config_from_options({"preset": "default"}).surface_weight == 0.3
    assert config_from_options({"preset": "paper"}).surface_weight == 0.0
    with pytest.raises(ValueError, match="surface_weight"):
        config_from_options({"surface_weight": -1.0})
    args = build_parser().parse_args(["mesh.obj", "--out", "x", "--network-encoding", "float32"])
    assert config_from_args(args).network_encoding == "float32"
    assert config_from_options({"preset": "default"}).network_encoding == "float16"
    assert config_from_options({"preset": "fast"}).network_encoding == "float16"
    assert config_from_options({"preset": "paper"}).network_encoding == "float32"
    with pytest.raises(ValueError, match="network_encoding"):
        config_from_options({"network_encoding": "int8"})
    args = build_parser().parse_args(["mesh.obj", "--out", "x", "--surface-slope-weight", "0.5"])
    assert config_from_args(args).surface_slope_weight == 0.5
    for bad in (-0.5, True, 101.0):
        with pytest.raises(ValueError, match="surface_slope_weight"):
            config_from_options({"surface_slope_weight": bad})
    with pytest.raises(ValueError, match="needs surface_weight"):
        config_from_options({"surface_slope_weight": 1.0, "surface_weight": 0.0})
    args = build_parser().parse_args(["mesh.obj", "--out", "x", "--solver-regularisation", "0.01"])
    assert config_from_args(args).solver_regularisation == 0.01
    assert config_from_options({"solver_regularisation": 0}).solver_regularisation == 0.0
    for bad in (-0.1, 2.0, True):
        with pytest.raises(ValueError, match="solver_regularisation"):
            config_from_options({"solver_regularisation": bad})


def test_the_network_and_its_fallback_reach_the_config_from_the_cli_and_a_job():
    from lipsdf.service.core.fit_config import config_from_options
    from lipsdf.worker.fit_cli import build_parser, config_from_args

    default = config_from_options({"preset": "default"})
    assert (default.width, default.layers, default.network_fallback) == (64, 6, ((64, 10),))
    parse = build_parser().parse_args
    assert config_from_args(parse(["m.obj", "--out", "x", "--network-fallback", "96x8", "128x10"])).network_fallback \
        == ((96, 8), (128, 10))
    assert config_from_args(parse(["m.obj", "--out", "x", "--network-fallback"])).network_fallback == ()
    # a size asked for is the size trained, unless a fallback is asked for too
    sized = config_from_args(parse(["m.obj", "--out", "x", "--width", "32"]))
    assert (sized.width, sized.layers, sized.network_fallback) == (32, 6, ())
    assert config_from_options({"layers": 4, "network_fallback": ["64x8"]}).network_fallback == ((64, 8),)
    assert config_from_options({"network_fallback": [[96, 8]], "network_fallback_above": 2e-3}).network_fallback_above \
        == 2e-3
    for bad in ("128x10", ["128by10"], [[3, 0]], [[2, 4]], [["a", 4]]):
        with pytest.raises(ValueError, match="network_fallback"):
            config_from_options({"network_fallback": bad})
