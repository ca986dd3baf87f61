"""The bundle format: round trips, and refusal of bad or tampered bundles."""

import dataclasses
import hashlib
import io
import json
import zipfile

import numpy as np
import pytest

from lipsdf.service.core.bundle import (
    CENTER_RANGE,
    FORMAT_VERSION,
    BundleError,
    encode_detail,
    quantise_centers,
    quantise_weights,
    bundle_from_zip,
    bundle_to_zip,
    read_bundle,
    same_field,
    write_bundle,
    write_bundle_files,
)
from tests.service_fixtures import level_rows, sphere_network


def _manifest():
    return {
        "name": "ball",
        "normalisation": {"center": [1.0, 2.0, 3.0], "scale": 2.5},
        "network": {"input": "points", "outputs": ["value", "gradient"]},
        "detail": {"kernel": "quadratic", "sigma_normalised": 0.1, "sigma_world": 0.25},
        "lipschitz_bound": 2.0,
    }


@pytest.fixture
def bundle_dir(tmp_path):
    rng = np.random.default_rng(0)
    centers = rng.normal(size=(50, 3))
    weights = rng.normal(size=50) * 0.01
    write_bundle(tmp_path / "ball", _manifest(), sphere_network(), centers, weights)
    return tmp_path / "ball"


def test_round_trip(bundle_dir):
    bundle = read_bundle(bundle_dir)
    assert bundle.name == "ball"
    assert bundle.scale == 2.5 and np.allclose(bundle.center, [1, 2, 3])
    assert bundle.centers.shape == (50, 3) and bundle.centers.dtype == np.float32
    assert bundle.weights.shape == (50,) and bundle.weights.dtype == np.float32
    assert bundle.manifest["format_version"] == FORMAT_VERSION == 4
    assert bundle.manifest["detail"]["encoding"] == "float32"
    assert bundle.manifest["detail"]["count"] == 50
    assert [(level.sigma, level.kernel, level.count) for level in bundle.levels] == [(0.1, "quadratic", 50)]
    files = bundle_from_zip(bundle_to_zip(bundle_dir))
    again = write_bundle_files(bundle_dir.parent / "copy", files)
    assert np.array_equal(again.weights, bundle.weights)
    assert not [p.name for p in bundle_dir.parent.iterdir() if p.name.startswith(".")]


def test_rewrite_replaces_whole_bundle(bundle_dir):
    manifest = _manifest() | {"name": "ball2"}
    write_bundle(bundle_dir, manifest, sphere_network(0.7), np.zeros((3, 3)), np.zeros(3))
    assert read_bundle(bundle_dir).name == "ball2"
    assert read_bundle(bundle_dir).centers.shape == (3, 3)


def _edit_manifest(path, change):
    manifest = json.loads((path / "manifest.json").read_text())
    change(manifest)
    (path / "manifest.json").write_text(json.dumps(manifest))


def _rewrite_detail(path, **arrays):
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    (path / "detail.npz").write_bytes(buffer.getvalue())
    import hashlib

    _edit_manifest(path, lambda m: m["detail"].update(sha256=hashlib.sha256(buffer.getvalue()).hexdigest()))


@pytest.mark.parametrize(
    "tamper, message",
    [
        (lambda p: _edit_manifest(p, lambda m: m.update(format_version=99)), "format_version"),
        (lambda p: _edit_manifest(p, lambda m: m["normalisation"].update(scale=-1)), "scale"),
        (lambda p: _edit_manifest(p, lambda m: m["detail"].update(kernel="gauss")), "kernel"),
        (lambda p: _edit_manifest(p, lambda m: m.update(lipschitz_bound=float("nan"))), "JSON|finite|number"),
        (lambda p: (p / "manifest.json").write_text("{not json"), "JSON"),
        (lambda p: (p / "network.onnx").write_bytes((p / "network.onnx").read_bytes()[:-10]), "checksum"),
        (lambda p: (p / "detail.npz").write_bytes((p / "detail.npz").read_bytes()[:100]), "checksum"),
        (lambda p: (p / "network.onnx").unlink(), "missing"),
        (lambda p: _rewrite_detail(p, centers=np.zeros((50, 2), np.float32), weights=np.zeros(50, np.float32)), "shape"),
        (lambda p: _rewrite_detail(p, centers=np.zeros((50, 3), np.float32),
                                   weights=np.full(50, np.nan, np.float32)), "finite"),
        (lambda p: _rewrite_detail(p, centers=np.zeros((50, 3)), weights=np.zeros(50)), "float32"),
        (lambda p: _rewrite_detail(p, centers=np.zeros((49, 3), np.float32), weights=np.zeros(49, np.float32)), "49"),
        (lambda p: _rewrite_detail(p, centers=np.array([object()] * 3), weights=np.zeros(3, np.float32)), "unreadable|pickle"),
    ],
)
def test_tampered_bundle_is_refused(bundle_dir, tamper, message):
    tamper(bundle_dir)
    with pytest.raises(BundleError, match=message):
        read_bundle(bundle_dir)


def test_onnx_with_wrong_outputs_is_refused(tmp_path):
    import onnx
    from onnx import TensorProto, helper

    graph = helper.make_graph(
        [helper.make_node("Identity", ["points"], ["distance"])], "g",
        [helper.make_tensor_value_info("points", TensorProto.FLOAT, ["n", 3])],
        [helper.make_tensor_value_info("distance", TensorProto.FLOAT, ["n", 3])])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    with pytest.raises(BundleError, match="outputs"):
        write_bundle(tmp_path / "bad", _manifest(), model.SerializeToString(), np.zeros((1, 3)), np.zeros(1))
    assert not (tmp_path / "bad").exists()


def _zip(entries):
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as archive:
        for name, data in entries.items():
            archive.writestr(name, data)
    return buffer.getvalue()


def test_zip_refuses_traversal_unknown_members_and_bombs(bundle_dir):
    files = {name: (bundle_dir / name).read_bytes() for name in ("manifest.json", "network.onnx", "detail.npz")}
    assert set(bundle_from_zip(_zip({f"ball/{k}": v for k, v in files.items()}))) == set(files)
    with pytest.raises(BundleError, match="unsafe|folder"):
        bundle_from_zip(_zip({**files, "../evil/manifest.json": b"{}"}))
    with pytest.raises(BundleError, match="unexpected"):
        bundle_from_zip(_zip({**files, "run.sh": b"rm -rf /"}))
    with pytest.raises(BundleError, match="exceeds"):
        bundle_from_zip(_zip(files), max_bytes=1000)
    with pytest.raises(BundleError, match="not a zip"):
        bundle_from_zip(b"PK\x03\x04garbage")


def _levels_manifest(levels):
    manifest = _manifest()
    manifest["detail"]["levels"] = levels
    manifest["detail"]["sigma_normalised"] = max(level["sigma_normalised"] for level in levels)
    return manifest


def test_levels_round_trip(tmp_path):
    levels = [{"sigma_normalised": 0.4, "kernel": "wendland-c2", "count": 10},
              {"sigma_normalised": 0.1, "kernel": "quadratic", "count": 40}]
    rng = np.random.default_rng(1)
    bundle = write_bundle(tmp_path / "b", _levels_manifest(levels), sphere_network(), rng.normal(size=(50, 3)),
                          rng.normal(size=50))
    again = read_bundle(tmp_path / "b")
    assert [(level.sigma, level.kernel, level.count) for level in again.levels] == [
        (0.4, "wendland-c2", 10), (0.1, "quadratic", 40)]
    assert again.sigma == 0.4 and bundle.manifest["detail"]["levels"] == levels


@pytest.mark.parametrize("levels, sigma, reason", [
    ([], None, "non-empty list"),
    ([{"sigma_normalised": 0.4, "kernel": "wendland-c2", "count": 10}], None, "hold 10 centres"),
    ([{"sigma_normalised": 0.4, "kernel": "gauss", "count": 50}], None, "kernel"),
    ([{"sigma_normalised": -1.0, "kernel": "quadratic", "count": 50}], 0.1, "sigma_normalised"),
    ([{"sigma_normalised": 0.4, "kernel": "quadratic", "count": 50}], 0.1, "largest level"),
    ([{"sigma_normalised": 0.4, "kernel": "quadratic", "count": True}], None, "count"),
    (["level"], 0.1, "must be an object"),
])
def test_bad_levels_are_refused(tmp_path, levels, sigma, reason):
    manifest = _manifest()
    manifest["detail"]["levels"] = levels
    if sigma is None and levels and isinstance(levels[0], dict) and levels[0].get("sigma_normalised", 0) > 0:
        manifest["detail"]["sigma_normalised"] = levels[0]["sigma_normalised"]
    rng = np.random.default_rng(2)
    with pytest.raises(BundleError, match=reason):
        write_bundle(tmp_path / "b", manifest, sphere_network(), rng.normal(size=(50, 3)), rng.normal(size=50))
    assert not (tmp_path / "b").exists()


def _two_levels(rng):
    centers = np.concatenate([rng.uniform(-1.5, 1.5, size=(40, 3)), rng.uniform(-1, 1, size=(300, 3))])
    weights = np.concatenate([rng.normal(size=40) * 0.2, rng.normal(size=300) * 0.003])
    manifest = _manifest()
    manifest["detail"]["levels"] = [{"sigma_normalised": 0.5, "kernel": "wendland-c2", "count": 40},
                                    {"sigma_normalised": 0.1, "kernel": "quadratic", "count": 300}]
    manifest["detail"]["sigma_normalised"] = 0.5
    return centers, weights, manifest


def _same_field(bundle, centers, weights, counts) -> bool:
    return all(np.array_equal(a, b) for a, b in zip(level_rows(bundle.centers, bundle.weights, counts),
                                                   level_rows(centers, weights, counts)))


def test_quantised_bundles_pack_their_centres_and_decode_to_what_was_bounded(tmp_path):
    rng = np.random.default_rng(1)
    centers, weights, manifest = _two_levels(rng)
    snapped = quantise_centers(centers)
    rounded = quantise_weights(weights, [40, 300])
    # the grids: half a step of 2 R / 65535 for centres, half a power-of-two step per level for weights
    assert np.abs(snapped - centers).max() <= CENTER_RANGE / 65535 + 1e-7
    assert np.abs(rounded[:40] - weights[:40]).max() <= np.abs(weights[:40]).max() / 32767
    assert np.abs(rounded[40:] - weights[40:]).max() <= np.abs(weights[40:]).max() / 32767
    # idempotent: snapping what was snapped changes nothing
    assert np.array_equal(quantise_centers(snapped), snapped)
    assert np.array_equal(quantise_weights(rounded, [40, 300]), rounded)
    bundle = write_bundle(tmp_path / "q", manifest, sphere_network(), snapped, rounded, encoding="quantised-16")
    assert bundle.manifest["detail"]["encoding"] == "quantised-16"
    again = read_bundle(tmp_path / "q")
    assert _same_field(again, snapped, rounded, [40, 300])
    assert again.centers.dtype == np.float32 and again.weights.dtype == np.float32
    # centres on a surface (as a fit's are) pack to well under the 8 bytes of plain 16-bit arrays
    directions = rng.normal(size=(50_000, 3))
    on_sphere = quantise_centers(0.8 * directions / np.linalg.norm(directions, axis=1, keepdims=True))
    sphere_weights = quantise_weights(rng.normal(size=50_000) * 0.003, [50_000])
    packed_bytes = len(encode_detail(on_sphere, sphere_weights, "quantised-16"))
    assert packed_bytes < 5.5 * 50_000 and packed_bytes < 0.35 * len(encode_detail(on_sphere, sphere_weights))
    # zip round trip keeps the encoding
    files = bundle_from_zip(bundle_to_zip(tmp_path / "q"))
    assert _same_field(write_bundle_files(tmp_path / "copy", files), snapped, rounded, [40, 300])


def test_a_coarser_centre_grid_is_the_same_format_in_fewer_bytes(tmp_path):
    """quantise_centers(bits=12): the nearest point of every 16th grid step; stored and read back unchanged by
    the same format 4 bundle, whose packed codes then have low bits of zero and take fewer bytes."""
    rng = np.random.default_rng(5)
    directions = rng.normal(size=(20_000, 3))
    on_sphere = 0.8 * directions / np.linalg.norm(directions, axis=1, keepdims=True)
    step = 2.0 * CENTER_RANGE / 65535
    coarse = quantise_centers(on_sphere, bits=12)
    assert np.abs(coarse - on_sphere).max() <= 8 * step + 1e-7
    codes = (coarse.astype(np.float64) + CENTER_RANGE) / step
    assert np.allclose(codes, 16 * np.rint(codes / 16), atol=1e-2)
    assert np.array_equal(quantise_centers(coarse), coarse)  # a point of the coarse grid is one of the fine grid
    assert np.array_equal(quantise_centers(coarse, bits=12), coarse)
    weights = quantise_weights(rng.normal(size=20_000) * 0.003, [20_000])
    fine_bytes = len(encode_detail(quantise_centers(on_sphere), weights, "quantised-16"))
    assert len(encode_detail(coarse, weights, "quantised-16")) < fine_bytes - 20_000  # >= 1 byte a centre fewer
    manifest = _two_levels(rng)[2]
    manifest["detail"]["levels"] = [dict(manifest["detail"]["levels"][1], count=20_000)]
    manifest["detail"]["count"], manifest["detail"]["sigma_normalised"] = 20_000, 0.1
    write_bundle(tmp_path / "c", manifest, sphere_network(), coarse, weights, encoding="quantised-16")
    assert _same_field(read_bundle(tmp_path / "c"), coarse, weights, [20_000])
    with pytest.raises(ValueError, match="bits"):
        quantise_centers(on_sphere, bits=0)


def _with_detail(stored_manifest: dict, data: bytes, version: int | None = None) -> dict:
    """Bundle files of ``data`` as detail.npz under a copy of ``stored_manifest`` (checksum matching)."""
    manifest = json.loads(json.dumps(stored_manifest))
    manifest["detail"]["sha256"] = hashlib.sha256(data).hexdigest()
    if version is not None:
        manifest["format_version"] = version
    return {"manifest.json": json.dumps(manifest).encode(), "network.onnx": sphere_network(), "detail.npz": data}


def _stored_quantised(path, rng):
    """A quantised two-level bundle written at ``path``: (its manifest as stored, centres, weights)."""
    centers, weights, manifest = _two_levels(rng)
    snapped, rounded = quantise_centers(centers), quantise_weights(weights, [40, 300])
    stored = write_bundle(path, manifest, sphere_network(), snapped, rounded, encoding="quantised-16").manifest
    return stored, snapped, rounded


def test_format_3_quantised_bundles_with_plain_arrays_still_load(tmp_path):
    stored, snapped, rounded = _stored_quantised(tmp_path / "q", np.random.default_rng(3))
    step = 2.0 * CENTER_RANGE / 65535
    scales = [2.0 ** np.ceil(np.log2(np.abs(part).max() / 32767)) for part in (rounded[:40], rounded[40:])]
    buffer = io.BytesIO()
    np.savez(buffer, centers_q=np.rint((snapped.astype(np.float64) + CENTER_RANGE) / step).astype(np.uint16),
             center_range=np.float64(CENTER_RANGE),
             weights_q=np.rint(rounded / np.repeat(scales, [40, 300])).astype(np.int16),
             weight_scales=np.asarray(scales, dtype=np.float64))
    old = write_bundle_files(tmp_path / "old", _with_detail(stored, buffer.getvalue(), version=3))
    assert old.manifest["format_version"] == 3
    # a format 3 bundle's arrays are in the order they were written
    assert np.array_equal(old.centers, snapped) and np.array_equal(old.weights, rounded)
    # the same plain arrays under format 4 are not what format 4 stores
    with pytest.raises(BundleError, match="detail.npz"):
        write_bundle_files(tmp_path / "bad", _with_detail(stored, buffer.getvalue()))


def test_truncated_or_altered_packed_centres_are_refused(tmp_path):
    rng = np.random.default_rng(4)
    stored, _, _ = _stored_quantised(tmp_path / "q", rng)
    with np.load(tmp_path / "q" / "detail.npz", allow_pickle=False) as archive:
        arrays = {key: archive[key] for key in archive.files}
    codes = arrays["centers_packed"]
    other_level = codes_of(quantise_centers(rng.uniform(-1, 1, size=(341, 3))), [341])
    for label, blob in (("truncated", codes[:-7]), ("not xz", np.zeros(len(codes), np.uint8)),
                        ("one centre more", other_level), ("wrong dtype", codes.astype(np.int16))):
        buffer = io.BytesIO()
        np.savez(buffer, **dict(arrays, centers_packed=blob))
        with pytest.raises(BundleError, match="detail.npz"):
            write_bundle_files(tmp_path / label.replace(" ", "-"), _with_detail(stored, buffer.getvalue()))
        assert not (tmp_path / label.replace(" ", "-")).exists()


def test_a_manifest_claiming_more_centres_than_a_bundle_may_decode_to_is_refused(tmp_path):
    stored, _, _ = _stored_quantised(tmp_path / "q", np.random.default_rng(5))
    huge = 200_000_000  # 3.2 GB as float32: a few MB of xz could claim it
    stored["detail"]["count"] = huge
    stored["detail"]["levels"][0]["count"] = huge - 300
    files = _with_detail(stored, (tmp_path / "q" / "detail.npz").read_bytes())
    with pytest.raises(BundleError, match="would decode to more than"):
        write_bundle_files(tmp_path / "bad", files)


def codes_of(quantised_centers, counts) -> np.ndarray:
    """The packed centre codes of float centres on the grid (zero weights), as a uint8 array."""
    with np.load(io.BytesIO(encode_detail(quantised_centers, np.zeros(sum(counts), np.float32), "quantised-16",
                                          counts)), allow_pickle=False) as archive:
        return archive["centers_packed"]


def test_a_quantised_bundle_refuses_arrays_off_its_grid_and_tampered_arrays(tmp_path):
    rng = np.random.default_rng(2)
    centers, weights, manifest = _two_levels(rng)
    with pytest.raises(ValueError, match="not on the quantised grids"):
        write_bundle(tmp_path / "q", manifest, sphere_network(), centers, weights, encoding="quantised-16")
    with pytest.raises(ValueError, match="beyond the quantised range"):
        quantise_centers([[2.5, 0.0, 0.0]])
    assert not (tmp_path / "q").exists()
    snapped, rounded = quantise_centers(centers), quantise_weights(weights, [40, 300])
    write_bundle(tmp_path / "q", manifest, sphere_network(), snapped, rounded, encoding="quantised-16")
    stored = json.loads((tmp_path / "q" / "manifest.json").read_text())
    # arrays of the wrong dtype or shape, with a matching checksum (a crafted bundle), are refused
    for arrays in ({"centers_q": np.zeros((340, 3), np.float32), "center_range": np.float64(2.0),
                    "weights_q": np.zeros(340, np.int16), "weight_scales": np.ones(2)},
                   {"centers_q": np.zeros((340, 3), np.uint16), "center_range": np.float64(-1.0),
                    "weights_q": np.zeros(340, np.int16), "weight_scales": np.ones(2)},
                   {"centers_q": np.zeros((340, 3), np.uint16), "center_range": np.float64(2.0),
                    "weights_q": np.zeros(340, np.int16), "weight_scales": np.ones(3)},
                   {"centers": np.zeros((340, 3), np.float32), "weights": np.zeros(340, np.float32)}):
        buffer = io.BytesIO()
        np.savez(buffer, **arrays)
        data = buffer.getvalue()
        manifest_copy = json.loads(json.dumps(stored))
        manifest_copy["detail"]["sha256"] = hashlib.sha256(data).hexdigest()
        manifest_copy["format_version"] = 3  # the plain arrays' format: its own checks refuse them
        files = {"manifest.json": json.dumps(manifest_copy).encode(), "network.onnx": sphere_network(),
                 "detail.npz": data}
        with pytest.raises(BundleError, match="detail.npz"):
            write_bundle_files(tmp_path / "bad", files)
    # an unknown encoding name, and quantised in an older format, are refused
    for version, encoding in ((3, "float8"), (2, "quantised-16")):
        manifest_copy = json.loads(json.dumps(stored))
        manifest_copy["format_version"], manifest_copy["detail"]["encoding"] = version, encoding
        files = {"manifest.json": json.dumps(manifest_copy).encode(), "network.onnx": sphere_network(),
                 "detail.npz": (tmp_path / "q" / "detail.npz").read_bytes()}
        with pytest.raises(BundleError, match="encoding"):
            write_bundle_files(tmp_path / "bad", files)


def test_same_field_compares_each_level_as_a_set(tmp_path):
    _, snapped, rounded = _stored_quantised(tmp_path / "q", np.random.default_rng(6))
    bundle = read_bundle(tmp_path / "q")
    order = np.concatenate([np.random.default_rng(7).permutation(40), 40 + np.arange(300)[::-1]])
    shuffled = dataclasses.replace(bundle, centers=bundle.centers[order], weights=bundle.weights[order])
    assert same_field(bundle, shuffled)
    changed = bundle.weights.copy()
    changed[5] += 2.0 ** -20
    assert not same_field(bundle, dataclasses.replace(bundle, weights=changed))
    # a centre moved from one level to the other is another field, though the union is the same
    swap = np.arange(340)
    swap[[39, 40]] = [40, 39]
    assert not same_field(bundle, dataclasses.replace(bundle, centers=bundle.centers[swap],
                                                      weights=bundle.weights[swap]))
