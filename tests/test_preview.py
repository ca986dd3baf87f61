"""Preview pictures: valid PNGs of the requested size that show what they claim."""

from __future__ import annotations

import io
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from PIL import Image
from scipy.spatial.distance import cdist

from lipsdf.service.core.bundle import PREVIEW_FILE, read_bundle
from lipsdf.service.core.engine import SdfModel
from lipsdf.service.core.errors import InvalidInput
from lipsdf.service.core.preview import (build_preview_figure, figure_png, quality_summary, render_preview_png,
                                  sample_slice, write_preview)
from tests.service_fixtures import SPHERE_RADIUS, bumpy_detail, make_sphere_bundle

CENTER = np.array([1.0, -2.0, 0.5])
SCALE = 2.0
FAST = {"slice_samples": 120, "render_resolution": 24}


@pytest.fixture(scope="module")
def executor():
    with ThreadPoolExecutor(2) as pool:
        yield pool


@pytest.fixture(scope="module")
def sphere(tmp_path_factory, executor):
    bundle = make_sphere_bundle(tmp_path_factory.mktemp("sphere") / "sphere", center=CENTER, scale=SCALE)
    return SdfModel(bundle, executor)


def decode(png: bytes) -> np.ndarray:
    assert png.startswith(b"\x89PNG\r\n\x1a\n")
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)


def pixels_of(axes, height, u, v):
    """PNG (row, column) of world points (u, v) in a panel."""
    display = axes.transData.transform(np.column_stack([u, v]))
    return np.rint(height - display[:, 1]).astype(int), np.rint(display[:, 0]).astype(int)


def darkest_near(image, rows, columns, reach=2):
    return np.array([image[r - reach:r + reach + 1, c - reach:c + reach + 1].sum(axis=2).min()
                     for r, c in zip(rows, columns)])


@pytest.mark.parametrize(("offset", "radius"), [(0.0, SPHERE_RADIUS * SCALE), (0.8, 0.6)])
def test_zero_contour_is_drawn_where_the_sphere_crosses_the_plane(sphere, offset, radius):
    figure, axes = build_preview_figure(sphere, axis="z", offset=offset, width=1200, height=480, **FAST)
    image = decode(figure_png(figure))
    assert image.shape == (480, 1200, 3)
    angles = np.linspace(0.0, 2 * np.pi, 24, endpoint=False)
    u, v = CENTER[0] + radius * np.cos(angles), CENTER[1] + radius * np.sin(angles)
    rows, columns = pixels_of(axes["field"], 480, u, v)
    assert (darkest_near(image, rows, columns) < 60).all()  # black zero contour all round
    off_rows, off_columns = pixels_of(axes["field"], 480, CENTER[0] + 0.5 * radius * np.cos(angles),
                                      CENTER[1] + 0.5 * radius * np.sin(angles))
    assert (darkest_near(image, off_rows, off_columns, reach=0) > 60).all()  # nothing black inside
    inside = image[pixels_of(axes["field"], 480, [CENTER[0]], [CENTER[1]])][0]
    outside = image[pixels_of(axes["field"], 480, [CENTER[0] + 0.95 * 1.2], [CENTER[1] + 0.95 * 1.2])][0]
    assert inside[2] > inside[0] + 20  # blue inside
    assert outside[0] > outside[2] + 20  # red outside


def test_png_has_the_requested_size_and_axis(sphere):
    for width, height, axis in [(640, 400, "x"), (999, 333, "y")]:
        png = render_preview_png(sphere, axis=axis, width=width, height=height, **FAST)
        assert decode(png).shape == (height, width, 3)


def test_slice_marks_support_and_steep_gradient(tmp_path, executor):
    centers, weights, sigma = bumpy_detail(count=150, amplitude=0.05)
    bundle = make_sphere_bundle(tmp_path / "bumpy", center=CENTER, scale=SCALE, centers=centers, weights=weights,
                                sigma=sigma)
    samples = sample_slice(SdfModel(bundle, executor), axis="z", samples=80)
    grid_u, grid_v = np.meshgrid(samples.u, samples.v)
    plane = np.column_stack([grid_u.ravel(), grid_v.ravel(), np.full(grid_u.size, samples.position_world)])
    nearest = cdist((plane - CENTER) / SCALE, centers).min(axis=1).reshape(grid_u.shape)
    assert samples.in_support.any()
    assert np.array_equal(samples.in_support, nearest < sigma)
    steep = samples.gradient_norm > 1.0 + 1e-4
    assert steep.any() and not (steep & ~samples.in_support).any()


def test_bad_options_are_refused(sphere):
    with pytest.raises(InvalidInput):
        render_preview_png(sphere, axis="w")
    with pytest.raises(InvalidInput):
        render_preview_png(sphere, width=50)
    with pytest.raises(InvalidInput):
        render_preview_png(sphere, height=100_000)
    with pytest.raises(InvalidInput):
        render_preview_png(sphere, offset=float("inf"))


def test_write_preview_keeps_the_bundle_valid(tmp_path):
    make_sphere_bundle(tmp_path / "sphere", center=CENTER, scale=SCALE)
    path = write_preview(tmp_path / "sphere", width=600, height=300, **FAST)
    assert path.name == PREVIEW_FILE
    assert decode(path.read_bytes()).shape == (300, 600, 3)
    assert read_bundle(tmp_path / "sphere").name == "sphere"
    assert sorted(p.name for p in (tmp_path / "sphere").iterdir()) == sorted(
        ["manifest.json", "network.onnx", "detail.npz", PREVIEW_FILE])


def test_quality_summary():
    manifest = {"quality": {"surface_abs_F": {"p99": 1.3e-4}, "zero_set_to_mesh": {"p99": 0.003, "max": 0.2},
                            "sign_agreement": 0.9977, "max_grad_outside_support": 0.099}}
    line = quality_summary(manifest)
    assert "0.00013" in line and "99.77%" in line and "0.099" in line
    assert quality_summary({}) == "quality: not recorded"
    assert quality_summary({"quality": {"note": "analytic"}}) == "quality: analytic"


def test_plot_cli(tmp_path, capsys):
    from lipsdf.worker.cli import main

    make_sphere_bundle(tmp_path / "sphere", center=CENTER, scale=SCALE)
    out = tmp_path / "slices.png"
    assert main(["plot", str(tmp_path / "sphere"), "--out", str(out), "--axis", "x", "--width", "640",
                 "--height", "320", "--render-resolution", "16"]) == 0
    assert decode(out.read_bytes()).shape == (320, 640, 3)
    assert "written to" in capsys.readouterr().out
    assert main(["plot", str(tmp_path / "missing"), "--out", str(tmp_path / "m.png")]) == 1
    assert capsys.readouterr().err.startswith("lipsdf plot: error:")
    for bad in (["--axis", "w"], ["--width", "10"], ["--offset", "inf"]):
        with pytest.raises(SystemExit) as exited:
            main(["plot", str(tmp_path / "sphere"), "--out", str(tmp_path / "b.png"), *bad])
        assert exited.value.code == 2
    assert not (tmp_path / "m.png").exists() and not (tmp_path / "b.png").exists()


def test_preview_of_an_unwritten_bundle_goes_into_write_bundle(tmp_path):
    """The fit-time path: render from the parts in memory, install it with the bundle in one step."""
    from lipsdf.service.core.bundle import Bundle, write_bundle

    written = make_sphere_bundle(tmp_path / "first", center=CENTER, scale=SCALE)
    in_memory = Bundle(path=None, manifest=written.manifest, network=written.network, centers=written.centers,
                       weights=written.weights)
    png = render_preview_png(in_memory, width=600, height=300, **FAST)
    write_bundle(tmp_path / "second", written.manifest, written.network, written.centers, written.weights,
                 extra_files={PREVIEW_FILE: png})
    assert (tmp_path / "second" / PREVIEW_FILE).read_bytes() == png
    assert read_bundle(tmp_path / "second").name == "sphere"
