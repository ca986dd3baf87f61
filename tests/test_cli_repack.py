"""``lipsdf repack``: older bundles rewritten in today's format, the same field, nothing lost on failure."""

from __future__ import annotations

import hashlib
import io
import json

import numpy as np
import pytest

from lipsdf.service.core.bundle import (CENTER_RANGE, FORMAT_VERSION, quantise_centers, quantise_weights,
                                        read_bundle, write_bundle, write_bundle_files)
from lipsdf.worker.cli import main
from tests.service_fixtures import level_rows, sphere_network

COUNTS = [60, 20_000]


def _manifest() -> dict:
    return {"name": "ball", "created": "2024-01-01T00:00:00Z",
            "normalisation": {"center": [0.0, 0.0, 0.0], "scale": 1.0},
            "network": {"input": "points", "outputs": ["value", "gradient"]},
            "detail": {"kernel": "wendland-c2", "sigma_normalised": 0.3,
                       "levels": [{"sigma_normalised": 0.3, "kernel": "wendland-c2", "count": COUNTS[0]},
                                  {"sigma_normalised": 0.05, "kernel": "wendland-c2", "count": COUNTS[1]}]},
            "lipschitz_bound": 50.0}


def format_3_bundle(path, seed: int = 0):
    """A quantised bundle as format 3 stored it (plain uint16 / int16 arrays), with a preview; its field."""
    rng = np.random.default_rng(seed)
    directions = rng.normal(size=(sum(COUNTS), 3))
    centers = quantise_centers(0.5 * directions / np.linalg.norm(directions, axis=1, keepdims=True))
    weights = quantise_weights(rng.normal(scale=1e-3, size=sum(COUNTS)), COUNTS)
    current = write_bundle(path, _manifest(), sphere_network(), centers, weights, encoding="quantised-16")
    scales = [2.0 ** np.ceil(np.log2(np.abs(part).max() / 32767)) for part in (weights[:COUNTS[0]],
                                                                               weights[COUNTS[0]:])]
    buffer = io.BytesIO()
    np.savez(buffer, centers_q=np.rint((centers.astype(np.float64) + CENTER_RANGE) / (2 * CENTER_RANGE / 65535))
             .astype(np.uint16), center_range=np.float64(CENTER_RANGE),
             weights_q=np.rint(weights / np.repeat(scales, COUNTS)).astype(np.int16),
             weight_scales=np.asarray(scales, dtype=np.float64))
    manifest = json.loads(json.dumps(current.manifest))
    manifest["format_version"] = 3
    manifest["detail"]["sha256"] = hashlib.sha256(buffer.getvalue()).hexdigest()
    write_bundle_files(path, {"manifest.json": json.dumps(manifest).encode(), "network.onnx": sphere_network(),
                              "detail.npz": buffer.getvalue(), "preview.png": b"\x89PNG picture"})
    return centers, weights


def test_repack_rewrites_a_format_3_bundle_smaller_with_the_same_field(tmp_path, capsys):
    centers, weights = format_3_bundle(tmp_path / "ball")
    before = (tmp_path / "ball" / "detail.npz").stat().st_size
    assert read_bundle(tmp_path / "ball").manifest["format_version"] == 3
    assert main(["repack", str(tmp_path / "ball")]) == 0
    assert "format 3 -> 4" in capsys.readouterr().out
    repacked = read_bundle(tmp_path / "ball")
    assert repacked.manifest["format_version"] == FORMAT_VERSION
    for got, expected in zip(level_rows(repacked.centers, repacked.weights, COUNTS),
                             level_rows(centers, weights, COUNTS)):
        np.testing.assert_array_equal(got, expected)
    assert (tmp_path / "ball" / "detail.npz").stat().st_size < 0.75 * before
    assert (tmp_path / "ball" / "preview.png").read_bytes() == b"\x89PNG picture"
    assert repacked.network == sphere_network()
    # a second run finds nothing to do
    assert main(["repack", str(tmp_path / "ball")]) == 0
    assert "already format 4" in capsys.readouterr().out


def test_repack_goes_on_past_a_broken_bundle_and_leaves_it_untouched(tmp_path, capsys):
    format_3_bundle(tmp_path / "good")
    format_3_bundle(tmp_path / "broken", seed=1)
    detail = tmp_path / "broken" / "detail.npz"
    detail.write_bytes(detail.read_bytes()[:-100])
    damaged = detail.read_bytes()
    assert main(["repack", str(tmp_path / "broken"), str(tmp_path / "good"), str(tmp_path / "missing")]) == 1
    captured = capsys.readouterr()
    assert "checksum mismatch" in captured.err and "missing" in captured.err
    assert detail.read_bytes() == damaged
    assert read_bundle(tmp_path / "good").manifest["format_version"] == FORMAT_VERSION
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no staging left behind


def test_float32_bundles_are_left_as_they_are(tmp_path, capsys):
    rng = np.random.default_rng(2)
    current = write_bundle(tmp_path / "plain", _manifest(), sphere_network(),
                           rng.uniform(-0.5, 0.5, size=(sum(COUNTS), 3)), rng.normal(scale=1e-3, size=sum(COUNTS)))
    manifest = dict(current.manifest, format_version=3)  # float32 arrays are stored alike in formats 3 and 4
    (tmp_path / "plain" / "manifest.json").write_text(json.dumps(manifest))
    assert read_bundle(tmp_path / "plain").manifest["format_version"] == 3
    files = {p.name: p.read_bytes() for p in (tmp_path / "plain").iterdir()}
    assert main(["repack", str(tmp_path / "plain")]) == 0
    assert "nothing to pack" in capsys.readouterr().out
    assert {p.name: p.read_bytes() for p in (tmp_path / "plain").iterdir()} == files


def test_repack_without_a_bundle_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as stopped:
        main(["repack"])
    assert stopped.value.code == 2
    assert "lipsdf repack: error:" in capsys.readouterr().err
