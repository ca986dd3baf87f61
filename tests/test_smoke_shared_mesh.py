"""End-to-end smoke test on a real shared mesh with the `fast` preset (about a minute on 2 cores)."""

from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from lipsdf.service.core.bundle import read_bundle
from lipsdf.service.core.engine import SdfModel
from lipsdf.service.core.fit_config import preset
from lipsdf.worker.fit import fit_file
from lipsdf.worker.quality import signed_mesh_distance

SPOT = Path(__file__).resolve().parents[2] / "shared" / "meshes" / "spot.obj"


@pytest.mark.slow
@pytest.mark.skipif(not SPOT.is_file(), reason=f"shared mesh {SPOT} not present")
def test_fast_preset_on_spot_gives_an_accurate_queryable_model(tmp_path):
    result = fit_file(SPOT, tmp_path / "spot", preset("fast"))
    manifest = read_bundle(tmp_path / "spot").manifest
    quality = manifest["quality"]
    assert quality["sign_agreement"] > 0.995
    assert quality["zero_set_to_mesh"]["p99"] < 5e-3
    assert quality["surface_abs_F"]["mean"] < 0.2 * quality["network_surface_abs_f"]["mean"]
    assert manifest["fit"]["training"]["surface_grad_norm"]["mean"] > 0.5

    # world-unit queries against the exact signed distance of the input mesh
    from lipsdf.service.core.mesh_input import load_mesh

    mesh = load_mesh(SPOT)
    rng = np.random.default_rng(0)
    normalised = rng.uniform(-1.1, 1.1, size=(5000, 3))
    reference = mesh.scale * signed_mesh_distance(mesh.trimesh, normalised)
    with ThreadPoolExecutor(2) as executor:
        model = SdfModel(result.bundle, executor)
        distance = model.value(mesh.center + mesh.scale * normalised)
    assert np.mean(np.sign(distance) == np.sign(reference)) > 0.995
    # Off the detail support F = f is 1-Lipschitz: |f(x)| <= dist(x, f = 0) <= |SDF(x)| + dist(p, f = 0) for
    # the closest mesh point p, and the latter is below sigma (1.1 x the largest such distance of a centre).
    sigma_world = manifest["detail"]["sigma_world"]
    far = np.abs(reference) > 3 * sigma_world
    assert far.sum() > 1000
    assert (np.abs(distance[far]) <= np.abs(reference[far]) + sigma_world).all()
