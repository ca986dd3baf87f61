"""End-to-end tiny fits of procedural meshes: the detail field, K, pruning, partial fields."""

import math
import re

import numpy as np
import onnx
import pytest

from lipsdf.service.core.bundle import CENTER_RANGE, read_bundle
from lipsdf.service.core.detail import DetailField
from lipsdf.worker.detail import lipschitz_bound, project_to_zero_set, prune_mask, rbf_matrix, solve_weights
from lipsdf.worker.export import onnx_session
from lipsdf.worker.fit import FitCancelled, Reporter, fit_mesh
from lipsdf.worker.muon import orthogonalisation_dtype
from lipsdf.worker.quality import mesh_distance

from tests.worker_fixtures import TINY, procedural_mesh, random_surface_points


def _fields(bundle):
    session = onnx_session(bundle.network, threads=2)
    detail = DetailField(bundle.centers, bundle.weights, bundle.sigma, bundle.kernel)

    def network(points):
        value, gradient = session.run(["value", "gradient"], {"points": np.asarray(points, dtype=np.float32)})
        return value[:, 0].astype(np.float64), gradient.astype(np.float64)

    def full(points):
        value, gradient = network(points)
        d_value, d_gradient = detail.evaluate(points, gradient=True)
        return value + d_value, gradient + d_gradient

    return network, full, detail


@pytest.fixture(scope="module")
def torus_fit(tmp_path_factory):
    mesh = procedural_mesh("torus")
    stages = []
    reporter = Reporter(lambda stage, fraction, overall, message: stages.append((stage, overall, message)))
    result = fit_mesh(mesh, tmp_path_factory.mktemp("fits") / "torus", TINY.replace(preview=True), reporter=reporter)
    return mesh, result.bundle, stages


def test_progress_covers_every_stage_and_never_decreases(torus_fit):
    _, _, stages = torus_fit
    names = [stage for stage, _, _ in stages]
    for stage in ("sampling", "labelling", "training", "exporting", "detail", "quality", "writing"):
        assert stage in names
    overall = [value for _, value, _ in stages]
    assert overall == sorted(overall) and overall[-1] == pytest.approx(1.0)


def test_progress_messages_name_the_lambda_phase_and_no_path(torus_fit, tmp_path):
    _, bundle, stages = torus_fit
    epochs = [message for stage, _, message in stages if stage == "training" and message.startswith("epoch ")]
    assert len(epochs) == TINY.epochs
    phases = [re.search(r"\(lambda ([\d.e+]+), phase (\d)/3\)", message) for message in epochs]
    assert all(phases), epochs
    assert [float(match.group(1)) for match in phases] == [TINY.lambdas[int(match.group(2)) - 1] for match in phases]
    assert [int(match.group(2)) for match in phases] == sorted(int(match.group(2)) for match in phases)
    assert not any(str(bundle.path.parent) in message or ".tmp-" in message for _, _, message in stages)


def test_bundle_reads_back_and_records_the_fit(torus_fit, tmp_path):
    _, bundle, _ = torus_fit
    again = read_bundle(bundle.path)
    manifest = again.manifest
    assert manifest["detail"]["count"] == len(again.centers) > 1000
    assert manifest["detail"]["sigma_world"] == pytest.approx(manifest["detail"]["sigma_normalised"] * again.scale)
    assert manifest["fit"]["solver"]["relative_residual"] <= TINY.solver_tolerance
    assert manifest["fit"]["projection"]["converged_fraction"] > 0.99
    assert manifest["source"]["watertight"] is True
    assert set(manifest["fit"]["timings_s"]) >= {"training", "detail", "quality"}
    assert manifest["fit"]["training"]["newton_schulz_dtype"] == str(orthogonalisation_dtype("cpu")).split(".")[-1]
    png = (bundle.path / "preview.png").read_bytes()
    assert png.startswith(b"\x89PNG\r\n\x1a\n") and len(png) > 10_000


def test_F_at_the_stored_centres_is_f_s_change_over_the_grid_s_offset(torus_fit):
    """Each centre is solved where the bundle stores it (up to half a grid step from where it was placed on
    the mesh) carrying the value d takes where it was placed, so F there is f's change over the offset: at most
    the offset (f is 1-Lipschitz), and the fit's own check of F at the centres is the solver's residual."""
    mesh, bundle, _ = torus_fit
    _, full, _ = _fields(bundle)
    values, _ = full(bundle.centers)
    half_diagonal = math.sqrt(3.0) * CENTER_RANGE / 65535
    assert mesh_distance(mesh.trimesh, bundle.centers.astype(np.float64)).max() <= half_diagonal
    # float32 weights and network: a few 1e-6 of the solver's 1e-6 relative residual
    assert np.abs(values).max() < half_diagonal + 2e-5
    assert bundle.manifest["fit"]["max_abs_F_at_centers_normalised"] < 2e-5


def test_a_coarser_centre_grid_packs_smaller_at_the_same_accuracy(torus_fit, tmp_path):
    """center_bits: centres on every 2^(16 - bits)-th step of the grid, 16x farther off the surface at 12 bits
    than at 16, each carrying d's value from where it was placed: F on fresh surface points and its zero set as
    accurate as on the fine grid, for at least a byte a centre less."""
    mesh, fine, _ = torus_fit
    coarse = fit_mesh(mesh, tmp_path / "coarse", TINY.replace(center_bits=12)).bundle
    assert coarse.manifest["fit"]["config"]["center_bits"] == 12
    steps = (coarse.centers.astype(np.float64) + CENTER_RANGE) / (2.0 * CENTER_RANGE / 65535)
    assert np.allclose(steps, 16.0 * np.rint(steps / 16.0), atol=1e-2)
    assert len(np.unique(coarse.centers, axis=0)) == len(coarse.centers)
    assert mesh_distance(mesh.trimesh, coarse.centers.astype(np.float64)).max() > 4 * CENTER_RANGE / 65535
    assert coarse.manifest["fit"]["max_abs_F_at_centers_normalised"] < 2e-5
    assert coarse.manifest["detail"]["bytes_per_center"] < fine.manifest["detail"]["bytes_per_center"] - 1.0
    coarse_quality, fine_quality = coarse.manifest["quality"], fine.manifest["quality"]
    assert coarse_quality["surface_abs_F"]["mean"] <= 1.1 * fine_quality["surface_abs_F"]["mean"]
    assert coarse_quality["zero_set_to_mesh"]["p99"] <= 1.1 * fine_quality["zero_set_to_mesh"]["p99"]


def test_detail_field_corrects_the_network_on_fresh_surface_points(torus_fit):
    mesh, bundle, _ = torus_fit
    network, full, _ = _fields(bundle)
    surface = random_surface_points(mesh, 5000, seed=11)
    f_values, _ = network(surface)
    F_values, _ = full(surface)
    assert np.abs(F_values).mean() < 0.25 * np.abs(f_values).mean()
    quality = bundle.manifest["quality"]
    assert quality["surface_abs_F"]["mean"] < quality["network_surface_abs_f"]["mean"]
    assert quality["sign_agreement"] > 0.97
    assert quality["max_grad_outside_support"] <= 1.0 + 1e-4


def test_lipschitz_bound_holds_on_dense_samples(torus_fit):
    mesh, bundle, _ = torus_fit
    _, full, detail = _fields(bundle)
    rng = np.random.default_rng(3)
    near = random_surface_points(mesh, 40000, seed=4) + rng.normal(0, bundle.sigma, size=(40000, 3))
    _, gradient = full(near)
    norms = np.linalg.norm(gradient, axis=1)
    assert norms.max() <= bundle.lipschitz_bound
    # difference quotients too (the gradient is exact only where F is smooth)
    step = rng.normal(size=(40000, 3))
    step *= (bundle.sigma * rng.uniform(0.01, 1.0, size=(40000, 1))) / np.linalg.norm(step, axis=1, keepdims=True)
    a, _ = full(near)
    b, _ = full(near + step)
    assert (np.abs(a - b) / np.linalg.norm(step, axis=1)).max() <= bundle.lipschitz_bound


def test_zero_set_stays_close_to_the_mesh(torus_fit):
    mesh, bundle, _ = torus_fit
    quality = bundle.manifest["quality"]["zero_set_to_mesh"]
    assert quality["points"] > 1000
    # a 4 x 32 network after 6 epochs: across seeds the p99 ranged 0.008-0.054 (normalised; the tube's radius is 0.29)
    assert quality["mean"] < 0.01
    assert quality["p99"] < 0.08


def test_same_seed_same_bundle(tmp_path):
    mesh = procedural_mesh("sphere")
    config = TINY.replace(samples=8000, epochs=2, centers=1500, quality_samples=1000)
    first = fit_mesh(mesh, tmp_path / "a", config).bundle
    second = fit_mesh(mesh, tmp_path / "b", config).bundle
    assert first.manifest["network"]["sha256"] == second.manifest["network"]["sha256"]
    assert first.manifest["detail"]["sha256"] == second.manifest["detail"]["sha256"]
    third = fit_mesh(mesh, tmp_path / "c", config.replace(seed=1)).bundle
    assert third.manifest["network"]["sha256"] != first.manifest["network"]["sha256"]


def test_partial_field_leaves_F_equal_to_f_outside_the_region(tmp_path):
    mesh = procedural_mesh("torus")
    # world coordinates: the box covers the +x part of the torus only
    lower = mesh.center + mesh.scale * np.array([0.3, -1.0, -1.0])
    upper = mesh.center + mesh.scale * np.array([1.0, 1.0, 1.0])
    config = TINY.replace(epochs=3, region_box=tuple(lower) + tuple(upper))
    bundle = fit_mesh(mesh, tmp_path / "partial", config).bundle
    assert bundle.centers[:, 0].min() >= 0.3 - 1e-6
    assert bundle.manifest["detail"]["region_box_world"] == pytest.approx(list(config.region_box))
    network, full, detail = _fields(bundle)
    rng = np.random.default_rng(0)
    points = rng.uniform(-1.1, 1.1, size=(20000, 3))
    far = points[points[:, 0] < 0.3 - bundle.sigma]
    assert np.array_equal(full(far)[0], network(far)[0])
    inside = random_surface_points(mesh, 4000, seed=1)
    inside = inside[inside[:, 0] > 0.3 + bundle.sigma]
    assert np.abs(full(inside)[0]).mean() < 0.3 * np.abs(network(inside)[0]).mean()


def test_cancel_stops_the_fit_and_writes_nothing(tmp_path):
    mesh = procedural_mesh("sphere")
    reporter = Reporter(should_stop=lambda: reporter.stage == "training")
    with pytest.raises(FitCancelled):
        fit_mesh(mesh, tmp_path / "never", TINY, reporter=reporter)
    assert list(tmp_path.iterdir()) == []


def _sphere_field(points):
    points = np.asarray(points, dtype=np.float64)
    norm = np.linalg.norm(points, axis=1)
    return norm - 0.5, points / norm[:, None]


def test_safe_projection_lands_on_the_nearest_part_of_the_zero_set():
    rng = np.random.default_rng(0)
    start = rng.normal(size=(2000, 3))
    start *= rng.uniform(0.05, 1.5, size=(2000, 1)) / np.linalg.norm(start, axis=1, keepdims=True)
    # the field is evaluated in float32, like the ONNX network
    result = project_to_zero_set(_sphere_field, start, tolerance=1e-6)
    assert result.converged.all()
    assert np.allclose(np.linalg.norm(result.points, axis=1), 0.5, atol=1e-6)
    assert np.allclose(result.distances, np.abs(np.linalg.norm(start, axis=1) - 0.5), atol=2e-6)
    # the projection keeps direction: the nearest point, not some far part of the sphere
    cosine = np.einsum("ij,ij->i", result.points, start) / (0.5 * np.linalg.norm(start, axis=1))
    assert cosine.min() > 1 - 1e-6


def test_rbf_matrix_matches_dense_definition_and_solve_interpolates():
    from scipy.spatial.distance import cdist

    from lipsdf.service.core.kernels import phi

    rng = np.random.default_rng(1)
    centers = rng.uniform(-1, 1, size=(400, 3))
    for kernel in ("quadratic", "wendland-c2"):
        matrix = rbf_matrix(centers, 0.4, kernel)
        dense = phi(cdist(centers, centers) / 0.4, kernel)
        assert np.allclose(matrix.toarray(), dense, atol=1e-12)
        rhs = rng.normal(size=400)
        solve = solve_weights(matrix, rhs, tolerance=1e-8)
        assert np.linalg.norm(dense @ solve.weights - rhs) <= 1e-8 * np.linalg.norm(rhs) * 1.01
        detail = DetailField(centers, solve.weights, 0.4, kernel, index="kdtree")
        assert np.allclose(detail.evaluate(centers), rhs, atol=1e-6)


def test_lipschitz_bound_bounds_the_detail_gradient():
    rng = np.random.default_rng(2)
    centers = rng.uniform(-1, 1, size=(300, 3))
    weights = rng.normal(size=300)
    bound = lipschitz_bound(centers, weights, 0.3, "wendland-c2")
    detail = DetailField(centers, weights, 0.3, "wendland-c2")
    _, gradient = detail.evaluate(rng.uniform(-1.3, 1.3, size=(50000, 3)), gradient=True)
    # K bounds |grad f + grad d| <= 1 + |grad d|
    assert np.linalg.norm(gradient, axis=1).max() <= bound - 1.0


def test_pruning_drops_small_and_isolated_centres():
    centers = np.array([[0, 0, 0], [0.05, 0, 0], [0.1, 0, 0], [5, 5, 5], [0.5, 0.5, 0.5]], dtype=float)
    weights = np.array([1.0, 1e-6, 1.0, 1.0, 1.0])
    keep = prune_mask(centers, weights, sigma=0.2, threshold=1e-3)
    assert keep.tolist() == [True, False, True, False, False]


def test_pruning_keeps_accuracy(tmp_path, torus_fit):
    mesh, full_bundle, _ = torus_fit
    weights = np.abs(full_bundle.weights)
    threshold = float(np.quantile(weights, 0.3))
    pruned = fit_mesh(mesh, tmp_path / "pruned", TINY.replace(prune=threshold)).bundle
    assert len(pruned.centers) < 0.8 * len(full_bundle.centers)
    assert pruned.manifest["fit"]["pruning"]["relative_residual"] <= TINY.solver_tolerance
    surface = random_surface_points(mesh, 5000, seed=8)
    error_full = np.abs(_fields(full_bundle)[1](surface)[0]).mean()
    error_pruned = np.abs(_fields(pruned)[1](surface)[0]).mean()
    error_network = np.abs(_fields(pruned)[0](surface)[0]).mean()
    assert error_pruned < 3 * error_full
    assert error_pruned < 0.5 * error_network
    # on the surface, up to the quantised grid's half-diagonal (sqrt(3) R / 65535)
    assert np.abs(mesh_distance(mesh.trimesh, pruned.centers)).max() < 1e-5 + math.sqrt(3) * 2.0 / 65535


@pytest.mark.parametrize("refine", [False, True])
def test_the_matrix_memory_cap_degrades_the_field_smoothly(tmp_path, refine):
    """The cap thins uniform centres first; refinement and the zero-set round still run, within the budget."""
    mesh = procedural_mesh("sphere")
    config = TINY.replace(epochs=2, max_matrix_entries=20_000, coarse_levels=0, zero_set_rounds=1,
                          refine_rounds=1 if refine else 0, refine_fraction=0.25)
    bundle = fit_mesh(mesh, tmp_path / "capped", config).bundle
    fit = bundle.manifest["fit"]
    thinned = fit["thinned_for_memory"]
    assert thinned["kept"] < thinned["placed"] and str(thinned["max_centers"]) in thinned["reason"]
    assert len(bundle.centers) <= thinned["max_centers"]
    assert fit["zero_set_refinement"] is not None, "no stage is dropped"
    if refine:
        assert fit["refinement"]["added"] and fit["refinement"]["added"][0]["centers"] > 0
        assert thinned["kept"] < 0.8 * thinned["max_centers"], "room is left for centres where |F| is largest"
    else:
        assert thinned["kept"] == thinned["max_centers"]
    # the matrix of the kept centres respects the cap (up to the sampling error of the estimate)
    assert rbf_matrix(bundle.centers, bundle.sigma, bundle.kernel).nnz < 1.5 * 20_000
    assert fit["solver"]["relative_residual"] <= TINY.solver_tolerance


def test_block_jacobi_blocks_are_the_matrix_blocks_and_the_symmetric_product_is_the_matrix_product():
    from lipsdf.worker.detail import RbfSystem, block_jacobi, symmetric_operator
    from lipsdf.worker.sampling import blue_noise_centers

    # well-spread centres keep A well-conditioned enough to compare inverses
    # (shifted into the positive octant: a cell of side 100 then holds them all)
    centers = blue_noise_centers(procedural_mesh("torus").trimesh, 300, np.random.default_rng(2)) + 10.0
    rng = np.random.default_rng(2)
    vector = rng.normal(size=len(centers))
    for kernel in ("quadratic", "wendland-c2"):
        matrix = rbf_matrix(centers, 0.5, kernel)
        upper = rbf_matrix(centers, 0.5, kernel, upper=True)
        assert upper.nnz == (matrix.nnz + len(centers)) // 2
        np.testing.assert_allclose(symmetric_operator(upper) @ vector, matrix @ vector, rtol=1e-12, atol=1e-12)
        # the system reorders rows internally; weights come back in the centres' order
        system = RbfSystem(centers, 0.5, kernel)
        solve = system.solve(vector, tolerance=1e-9)
        assert np.linalg.norm(matrix @ solve.weights - vector) <= 1e-9 * np.linalg.norm(vector)
        assert system.mean_neighbours == pytest.approx(matrix.nnz / len(centers) - 1.0)
        # one cell holding every centre: the preconditioner is the exact inverse
        whole = block_jacobi(centers, 0.5, kernel, cell=100.0, max_block=len(centers))
        np.testing.assert_allclose(whole @ (matrix @ vector), vector, rtol=1e-6, atol=1e-6)
        # blocks of 40: the inverse of A's principal submatrix on each block's rows
        split = block_jacobi(centers, 0.5, kernel, cell=100.0, max_block=40)
        order = np.argsort(np.zeros(len(centers)), kind="stable")
        for start in (0, 40, 280):
            rows = order[start:start + 40]
            probe = np.zeros(len(centers))
            probe[rows] = vector[rows]
            expected = np.linalg.solve(matrix[rows][:, rows].toarray(), vector[rows])
            np.testing.assert_allclose((split @ probe)[rows], expected, rtol=1e-8, atol=1e-8)


def test_block_jacobi_preconditioner_gives_the_same_weights_in_fewer_iterations():
    from scipy.spatial import cKDTree

    from lipsdf.worker.detail import block_jacobi

    mesh = procedural_mesh("sphere")
    rng = np.random.default_rng(5)
    centers = random_surface_points(mesh, 6000, seed=5).astype(np.float64)
    # close pairs are what make RBF matrices ill-conditioned
    spacing = float(np.median(cKDTree(centers).query(centers, k=2)[0][:, 1]))
    centers = centers[cKDTree(centers).query(centers, k=2)[0][:, 1] > 0.2 * spacing]
    sigma = 5.0 * spacing
    matrix = rbf_matrix(centers, sigma, "wendland-c2")
    rhs = np.sin(7.0 * centers[:, 0]) + 0.1 * rng.normal(size=len(centers))
    plain = solve_weights(matrix, rhs, tolerance=1e-8, max_iterations=20_000)
    preconditioned = solve_weights(matrix, rhs, tolerance=1e-8, max_iterations=20_000,
                                   preconditioner=block_jacobi(centers, sigma, "wendland-c2"))
    assert np.linalg.norm(matrix @ preconditioned.weights - rhs) <= 1e-8 * np.linalg.norm(rhs)
    assert preconditioned.iterations < 0.5 * plain.iterations
    # same system, same solution (up to the conditioning times the tolerance)
    assert np.abs(preconditioned.weights - plain.weights).max() < 1e-3 * np.abs(plain.weights).max()


def test_regularised_system_solves_the_shifted_matrix_and_damps_the_weights():
    from scipy.spatial import cKDTree
    from scipy.spatial.distance import cdist

    from lipsdf.service.core.kernels import phi
    from lipsdf.worker.detail import RbfSystem

    mesh = procedural_mesh("sphere")
    rng = np.random.default_rng(8)
    centers = random_surface_points(mesh, 3000, seed=8).astype(np.float64)
    sigma = 5.0 * float(np.median(cKDTree(centers).query(centers, k=2)[0][:, 1]))
    dense = phi(cdist(centers, centers) / sigma, "wendland-c2")
    # a smooth signal plus noise at the spacing's scale: the noise is what makes the exact weights oscillate
    rhs = 1e-3 * np.sin(5.0 * centers[:, 0]) + 1e-4 * rng.normal(size=len(centers))
    exact = RbfSystem(centers, sigma, "wendland-c2").solve(rhs, tolerance=1e-9)
    shifted = RbfSystem(centers, sigma, "wendland-c2", regularisation=0.03).solve(rhs, tolerance=1e-9)
    assert np.linalg.norm(dense @ exact.weights - rhs) <= 1.01e-9 * np.linalg.norm(rhs)
    assert np.linalg.norm((dense + 0.03 * np.eye(len(centers))) @ shifted.weights - rhs) <= 1.01e-9 * np.linalg.norm(rhs)
    # what the certificates pay for (a sum of |w|) drops; what is given up at the centres is lambda w
    assert np.abs(shifted.weights).sum() < 0.7 * np.abs(exact.weights).sum()
    assert np.allclose(rhs - dense @ shifted.weights, 0.03 * shifted.weights, atol=1e-12)
    # the smooth part is still interpolated closely
    smooth = 1e-3 * np.sin(5.0 * centers[:, 0])
    assert np.abs(dense @ shifted.weights - smooth).mean() < np.abs(rhs - smooth).mean()
    # one lambda per centre: rows with 0 (the fit's zero-set centres and anchors) are interpolated exactly
    per_centre = np.where(np.arange(len(centers)) % 10 == 0, 0.0, 0.03)
    mixed = RbfSystem(centers, sigma, "wendland-c2", regularisation=per_centre).solve(rhs, tolerance=1e-10)
    residual = rhs - dense @ mixed.weights
    assert np.allclose(residual, per_centre * mixed.weights, atol=1e-12)
    assert np.abs(residual[per_centre == 0.0]).max() < 1e-11
    with pytest.raises(ValueError, match="regularisation"):
        RbfSystem(centers, sigma, "wendland-c2", regularisation=-per_centre)


def test_select_refinement_takes_the_worst_candidates_and_keeps_them_apart():
    from scipy.spatial import cKDTree

    from lipsdf.worker.detail import select_refinement

    rng = np.random.default_rng(6)
    centers = rng.uniform(-1, 1, size=(500, 3))
    candidates = rng.uniform(-1, 1, size=(5000, 3))
    errors = rng.uniform(size=5000)
    chosen = select_refinement(candidates, errors, centers, separation=0.05, count=200)
    assert 0 < len(chosen) <= 200 and len(set(chosen.tolist())) == len(chosen)
    picked = candidates[chosen]
    assert cKDTree(centers).query(picked)[0].min() > 0.05
    assert len(cKDTree(picked).query_pairs(0.05)) == 0
    # every candidate that was eligible but left out has a smaller error than the chosen ones,
    # unless it was too close to a chosen one
    eligible = np.flatnonzero(cKDTree(centers).query(candidates)[0] > 0.05)
    skipped = np.setdiff1d(eligible, chosen)
    better = skipped[errors[skipped] > errors[chosen].min()]
    assert (cKDTree(picked).query(candidates[better])[0] <= 0.05).all()


def test_refinement_places_centres_where_F_was_worst(torus_fit):
    from lipsdf.worker.fit import _onnx_field, fit_detail_field

    mesh, bundle, _ = torus_fit
    network = _onnx_field(onnx_session(bundle.network, threads=2))
    surface = random_surface_points(mesh, 20000, seed=21)
    f_values, _ = network(surface)
    results = {}
    for rounds in (0, 2):
        config = TINY.replace(refine_rounds=rounds, refine_fraction=0.4)
        fit = fit_detail_field(mesh, network, config, np.random.default_rng(0), Reporter())
        detail = DetailField(fit.centers, fit.weights, fit.sigma, config.kernel)
        results[rounds] = (fit, np.abs(f_values + detail.evaluate(surface)))
    uniform, refined = results[0][0], results[2][0]
    assert uniform.refinement is None
    record = refined.refinement
    assert record["rounds"] == 2 and len(record["added"]) == 2
    assert len(refined.centers) == record["uniform_centers"] + sum(r["centers"] for r in record["added"])
    assert abs(len(refined.centers) - len(uniform.centers)) < 0.1 * len(uniform.centers)
    assert refined.solve.relative_residual <= TINY.solver_tolerance
    # the same number of centres, placed where the error was: a smaller worst-case error on fresh points
    assert np.quantile(results[2][1], 0.99) < np.quantile(results[0][1], 0.99)
    values, _ = network(refined.centers)
    at_centers = values + DetailField(refined.centers, refined.weights, refined.sigma, TINY.kernel).evaluate(refined.centers)
    assert np.abs(at_centers - refined.targets).max() < 2e-5  # the values the centres carried to the grid


def test_refinement_target_adds_rounds_until_met_or_the_cap(torus_fit):
    from lipsdf.worker.fit import _onnx_field, fit_detail_field

    mesh, bundle, _ = torus_fit
    network = _onnx_field(onnx_session(bundle.network, threads=2))
    surface = random_surface_points(mesh, 20000, seed=22)
    f_values, _ = network(surface)
    base = TINY.replace(refine_rounds=1, refine_fraction=0.25)

    def mean_abs_F(fit):
        return np.abs(f_values + DetailField(fit.centers, fit.weights, fit.sigma, TINY.kernel).evaluate(surface)).mean()

    plain = fit_detail_field(mesh, network, base, np.random.default_rng(0), Reporter())
    # a target nothing reaches: rounds of the same size until the centres reach refine_cap x centers
    capped = fit_detail_field(mesh, network, base.replace(refine_target=1e-12, refine_cap=1.5),
                              np.random.default_rng(0), Reporter())
    record = capped.refinement
    assert record["stopped"].startswith("centre cap") and record["max_centers"] == int(1.5 * TINY.centers)
    assert len(record["added"]) >= 3
    assert int(1.4 * TINY.centers) <= len(capped.centers) <= record["max_centers"]
    assert capped.solve.relative_residual <= TINY.solver_tolerance
    assert capped.total_iterations > capped.solve.iterations + sum(r["iterations"] for r in record["added"])
    # each round's estimate (mean |F| on its fresh candidates) falls, and so does the true error
    estimates = [r["mean_abs_F_normalised"] for r in record["added"]]
    assert estimates[-1] < estimates[0]
    assert mean_abs_F(capped) < mean_abs_F(plain)
    # a target already met after the configured round: one more scoring, no more centres
    met = fit_detail_field(mesh, network, base.replace(refine_target=1.0), np.random.default_rng(0), Reporter())
    assert met.refinement["stopped"] == "target met" and len(met.refinement["added"]) == 1
    assert len(met.centers) == len(plain.centers)
    assert met.refinement["final_estimate"]["mean_abs_F_normalised"] <= 1.0
    np.testing.assert_allclose(met.weights, plain.weights, rtol=1e-3, atol=1e-4 * np.abs(plain.weights).max())


def test_a_neighbour_budget_fits_the_finest_level_again_with_a_smaller_support(torus_fit):
    from lipsdf.worker.fit import _onnx_field, fit_detail_field

    mesh, bundle, _ = torus_fit
    network = _onnx_field(onnx_session(bundle.network, threads=2))
    surface = random_surface_points(mesh, 20000, seed=23)
    # refinement to 1.5x the centres under a support sized for the uniform ones: more neighbours a centre
    base = TINY.replace(refine_rounds=1, refine_fraction=0.25, refine_target=1e-12, refine_cap=1.5,
                        kernel="wendland-c2", min_support_spacing=5.0)
    plain = fit_detail_field(mesh, network, base, np.random.default_rng(0), Reporter())
    budget = 0.7 * plain.mean_neighbours
    fractions = []
    budgeted = fit_detail_field(mesh, network, base.replace(neighbour_budget=budget), np.random.default_rng(0),
                                Reporter(lambda stage, fraction, overall, message: fractions.append(fraction)))
    # two passes, each half of the stage: the stage's fraction never goes back
    assert fractions == sorted(fractions) and fractions[0] < 0.5 < fractions[-1] <= 1.0
    assert plain.neighbour_budget is None
    record = budgeted.neighbour_budget
    assert record["kept"] == "second pass" and record["first_pass"]["mean_neighbours"] == plain.mean_neighbours
    assert 4.0 <= record["min_support_spacing"] < 5.0
    assert budgeted.sigma < 0.9 * plain.sigma
    assert budgeted.mean_neighbours <= 1.2 * budget
    assert budgeted.solve.relative_residual <= TINY.solver_tolerance

    def F(fit, points):
        values, gradients = network(points)
        detail = DetailField(fit.centers, fit.weights, fit.sigma, "wendland-c2")
        d_values, d_gradients = detail.evaluate(points, gradient=True)
        return values + d_values, gradients + d_gradients

    assert np.abs(F(budgeted, budgeted.centers)[0] - budgeted.targets).max() < 2e-5
    assert np.abs(F(budgeted, surface)[0]).mean() <= 1.5 * np.abs(F(plain, surface)[0]).mean()
    rng = np.random.default_rng(5)
    near = surface + rng.normal(0, budgeted.sigma, size=surface.shape)
    assert np.linalg.norm(F(budgeted, near)[1], axis=1).max() <= budgeted.lipschitz_bound
    # within the budget already: the first pass is kept, and says so
    kept = fit_detail_field(mesh, network, base.replace(neighbour_budget=2.0 * plain.mean_neighbours),
                            np.random.default_rng(0), Reporter())
    assert kept.neighbour_budget is None and kept.sigma == plain.sigma


@pytest.mark.parametrize("changes", [{"refine_target": -1.0}, {"refine_target": float("nan")},
                                     {"refine_cap": 0.5}, {"refine_cap": True}])
def test_refinement_target_options_are_validated(changes):
    with pytest.raises(ValueError, match=next(iter(changes))):
        TINY.replace(**changes).validate()


def test_auto_kernel_takes_wendland_for_a_few_spacings_and_quadratic_beyond():
    from scipy.spatial import cKDTree

    from lipsdf.worker.fit import AUTO_WENDLAND_MAX_SPACINGS, _choose_kernel

    centers = random_surface_points(procedural_mesh("sphere"), 3000, seed=30).astype(np.float64)
    spacing = float(np.median(cKDTree(centers).query(centers, k=2)[0][:, 1]))
    auto = TINY.replace(kernel="auto")
    assert _choose_kernel(spacing, 5.0 * spacing, auto)[0] == "wendland-c2"
    kernel, rule = _choose_kernel(spacing, 2.0 * AUTO_WENDLAND_MAX_SPACINGS * spacing, auto)
    assert kernel == "quadratic" and rule.startswith("auto")
    assert _choose_kernel(spacing, 50.0 * spacing, TINY.replace(kernel="wendland-c2")) == ("wendland-c2", "requested")


def test_auto_kernel_is_resolved_in_the_bundle(tmp_path):
    mesh = procedural_mesh("sphere")
    bundle = fit_mesh(mesh, tmp_path / "auto", TINY.replace(kernel="auto", epochs=2, centers=2000,
                                                            min_support_spacing=5.0)).bundle
    detail = bundle.manifest["detail"]
    assert bundle.kernel in ("quadratic", "wendland-c2") and detail["kernel"] == bundle.kernel
    assert detail["kernel_rule"].startswith("auto")
    assert bundle.manifest["fit"]["config"]["kernel"] == "auto"


def test_zero_set_refinement_adds_centres_where_F_strays_from_the_mesh(torus_fit):
    from lipsdf.worker.fit import ZERO_SET_DEVIATION, _onnx_field, fit_detail_field
    from lipsdf.worker.quality import mesh_distance

    mesh, bundle, _ = torus_fit
    network = _onnx_field(onnx_session(bundle.network, threads=2))
    config = TINY.replace(zero_set_rounds=1)
    plain = fit_detail_field(mesh, network, TINY, np.random.default_rng(0), Reporter())
    refined = fit_detail_field(mesh, network, config, np.random.default_rng(0), Reporter())
    record = refined.zero_set_refinement
    added = record["added"][0]["centers"]
    assert plain.zero_set_refinement is None and added > 0
    assert len(refined.centers) == len(plain.centers) + added
    assert record["added"][0]["max_deviation_normalised"] > ZERO_SET_DEVIATION
    new = refined.centers[len(plain.centers):]
    # the new centres lie on the mesh (up to the quantised grid's half-diagonal)
    assert mesh_distance(mesh.trimesh, new).max() < 1e-5 + math.sqrt(3) * 2.0 / 65535
    assert refined.solve.relative_residual <= TINY.solver_tolerance
    values, _ = network(new)
    at_new = values + DetailField(refined.centers, refined.weights, refined.sigma, TINY.kernel).evaluate(new)
    assert np.abs(at_new).max() < 2e-5


def test_zero_set_refinement_brings_F_s_zero_set_closer_to_the_mesh(torus_fit):
    from lipsdf.worker.detail import plus_detail
    from lipsdf.worker.fit import ZERO_SET_DEVIATION, _onnx_field, _step_bound, fit_detail_field
    from lipsdf.worker.quality import mesh_distance

    mesh, bundle, _ = torus_fit
    network = _onnx_field(onnx_session(bundle.network, threads=2))
    rng = np.random.default_rng(40)
    starts = random_surface_points(mesh, 6000, seed=41) + rng.normal(0.0, 0.02, size=(6000, 3))
    deviations = []
    for rounds in (0, 1):
        fit = fit_detail_field(mesh, network, TINY.replace(zero_set_rounds=rounds), np.random.default_rng(0), Reporter())
        detail = DetailField(fit.centers, fit.weights, fit.sigma, TINY.kernel)
        landed = project_to_zero_set(plus_detail(network, detail), starts, tolerance=1e-6, max_steps=120,
                                     step_bound=_step_bound(detail, fit.lipschitz_bound))
        deviation = np.full(len(starts), np.nan)
        deviation[landed.converged] = mesh_distance(mesh.trimesh, landed.points[landed.converged])
        deviations.append(deviation)
    # the same starts, paired: where the zero set strayed far (50x the round's trigger) they land closer on
    # average after the round, and no closer start is bought with a farther one elsewhere. (The p99 over all
    # starts, tested before, fell 10%+ with one CPU's tiny network and 3% with another's, where the strayed
    # starts' mean fell 9% and the mean over all 5%: the tiny fit's zero set strays a little almost everywhere,
    # which one round is not meant to fix.)
    strayed = np.isfinite(deviations[0]) & np.isfinite(deviations[1]) & (deviations[0] > 50 * ZERO_SET_DEVIATION)
    assert strayed.sum() > 50
    assert deviations[1][strayed].mean() < 0.95 * deviations[0][strayed].mean()
    assert np.nanmean(deviations[1]) < np.nanmean(deviations[0])


def test_zero_set_anchors_pin_F_to_the_signed_distance_off_the_surface(torus_fit):
    """Anchors: the stray zero-set points themselves become centres, pinned to the mesh's exact signed distance
    (negative inside); they keep their distance from every centre, F still matches the surface centres' pins, and
    the worst stray of the zero set shrinks."""
    from scipy.spatial import cKDTree

    from lipsdf.worker.detail import plus_detail
    from lipsdf.worker.fit import ZERO_SET_DEVIATION, ZERO_SET_SEPARATION, _median_spacing, _onnx_field, _step_bound
    from lipsdf.worker.fit import fit_detail_field
    from lipsdf.worker.quality import mesh_distance, signed_mesh_distance

    mesh, bundle, _ = torus_fit
    network = _onnx_field(onnx_session(bundle.network, threads=2))
    fits = {anchors: fit_detail_field(mesh, network, TINY.replace(zero_set_rounds=1, zero_set_anchors=anchors),
                                      np.random.default_rng(0), Reporter())
            for anchors in (False, True)}
    plain, anchored = fits[False], fits[True]
    record = anchored.zero_set_refinement["added"][0]
    assert plain.zero_set_refinement["added"][0]["anchors"] == 0 and record["anchors"] > 0
    # surface centres are pinned to a few 1e-5 (the grid's offset), anchors to more than the deviation
    is_anchor = np.abs(anchored.targets) > ZERO_SET_DEVIATION
    assert is_anchor.sum() == record["anchors"]
    anchors = anchored.centers[is_anchor].astype(np.float64)
    assert mesh_distance(mesh.trimesh, anchors).min() > ZERO_SET_DEVIATION
    # the target is the exact signed distance where the anchor was placed, negative inside, plus f's change over
    # the move to where it is stored: within twice the grid's half-diagonal of the distance there
    stored_distance = signed_mesh_distance(mesh.trimesh, anchors)
    assert np.allclose(anchored.targets[is_anchor], stored_distance, rtol=0.0,
                       atol=2.0 * math.sqrt(3.0) * CENTER_RANGE / 65535)
    assert (np.sign(anchored.targets[is_anchor]) == np.sign(stored_distance)).all()
    others = anchored.centers[~is_anchor].astype(np.float64)
    separation = ZERO_SET_SEPARATION * _median_spacing(plain.centers.astype(np.float64))
    assert cKDTree(others).query(anchors)[0].min() >= 0.99 * separation
    detail = DetailField(anchored.centers, anchored.weights, anchored.sigma, TINY.kernel)
    values = network(anchored.centers)[0] + detail.evaluate(anchored.centers)
    assert np.abs(values - anchored.targets).max() < 2e-5
    rng = np.random.default_rng(40)
    starts = random_surface_points(mesh, 6000, seed=41) + rng.normal(0.0, 0.02, size=(6000, 3))
    worst = []
    for fit in (plain, anchored):
        field = DetailField(fit.centers, fit.weights, fit.sigma, TINY.kernel)
        landed = project_to_zero_set(plus_detail(network, field), starts, tolerance=1e-6, max_steps=120,
                                     step_bound=_step_bound(field, fit.lipschitz_bound))
        worst.append(mesh_distance(mesh.trimesh, landed.points[landed.converged]).max())
    assert worst[1] < 0.7 * worst[0]


def test_a_regularised_fit_lowers_K_keeps_accuracy_and_pins_anchors_exactly(torus_fit):
    """solver_regularisation: with the default's kernel and support (Wendland C2, 5 spacings) the weights and K
    fall and F on fresh surface points stays as accurate; ordinary centres are off their target by lambda w (no
    more), while anchors and zero-set centres are met exactly."""
    from lipsdf.worker.fit import _onnx_field, fit_detail_field

    mesh, bundle, _ = torus_fit
    network = _onnx_field(onnx_session(bundle.network, threads=2))
    wendland = TINY.replace(kernel="wendland-c2", min_support_spacing=5.0, detail_encoding="float32")
    exact, shifted = (fit_detail_field(mesh, network, wendland.replace(solver_regularisation=lam),
                                       np.random.default_rng(0), Reporter()) for lam in (0.0, 0.03))
    assert np.abs(shifted.weights).sum() < 0.85 * np.abs(exact.weights).sum()
    assert shifted.lipschitz_bound < 0.85 * exact.lipschitz_bound
    fresh = random_surface_points(mesh, 5000, seed=77)
    surface = {}
    for name, fit in (("exact", exact), ("shifted", shifted)):
        field = DetailField(fit.centers, fit.weights, fit.sigma, fit.kernel)
        surface[name] = np.abs(network(fresh)[0] + field.evaluate(fresh)).mean()
    assert surface["shifted"] < 1.2 * surface["exact"]

    pinning = fit_detail_field(mesh, network, TINY.replace(zero_set_rounds=1, zero_set_anchors=True,
                                                           detail_encoding="float32", solver_regularisation=0.03),
                               np.random.default_rng(0), Reporter())
    detail = DetailField(pinning.centers, pinning.weights, pinning.sigma, pinning.kernel)
    off_target = network(pinning.centers)[0] + detail.evaluate(pinning.centers) - pinning.targets
    pinned = np.arange(len(pinning.centers)) >= len(pinning.centers) - sum(
        record["centers"] for record in pinning.zero_set_refinement["added"])
    assert pinned.any() and (pinning.targets[pinned] != 0.0).any()
    assert np.abs(off_target[pinned]).max() < 2e-5
    # the rest: F = target - lambda w (to the float32 rounding of the stored field)
    assert np.abs(off_target[~pinned] + 0.03 * pinning.weights[~pinned]).max() < 2e-5
    assert np.abs(pinning.weights[~pinned]).max() * 0.03 > 2e-5  # the shift is really there


def test_a_quantised_bundle_is_half_the_detail_bytes_and_as_accurate(torus_fit, tmp_path):
    """The default quantised-16 encoding against float32, same fit otherwise: the field is solved and bounded
    where it is stored, so it interpolates as well and K bounds the decoded field."""
    mesh, quantised, _ = torus_fit
    plain = fit_mesh(mesh, tmp_path / "plain", TINY.replace(detail_encoding="float32")).bundle
    assert quantised.manifest["detail"]["encoding"] == "quantised-16"
    assert plain.manifest["detail"]["encoding"] == "float32"
    q_bytes, p_bytes = quantised.manifest["detail"]["bytes"], plain.manifest["detail"]["bytes"]
    assert q_bytes < 0.52 * p_bytes and quantised.manifest["detail"]["bytes_per_center"] < 8.3
    # what was read back is what was bounded: K recomputed from the decoded arrays equals the manifest's
    from lipsdf.worker.detail import lipschitz_bound

    levels = quantised.levels
    start, recomputed = 0, 1.0
    for level in levels:
        stop = start + level.count
        recomputed += lipschitz_bound(quantised.centers[start:stop], quantised.weights[start:stop], level.sigma,
                                      level.kernel) - 1.0
        start = stop
    assert recomputed == pytest.approx(quantised.lipschitz_bound, rel=1e-9)
    q_quality, p_quality = quantised.manifest["quality"], plain.manifest["quality"]
    assert q_quality["surface_abs_F"]["mean"] <= p_quality["surface_abs_F"]["mean"] * 1.1 + 2e-6
    assert quantised.manifest["fit"]["max_abs_F_at_centers_normalised"] < 2e-5


def test_float16_network_weights_halve_the_network_and_the_field_is_fitted_on_them(torus_fit, tmp_path):
    """network_encoding float16 (the default and fast presets): the stored network is the rounded one, and the
    detail field was solved on it, so F at the centres of the bundle as read back is what the fit pinned there
    (f's change over the grid's offset: at most the offset), and the fit's own check of it passes."""
    mesh, plain, _ = torus_fit
    half = fit_mesh(mesh, tmp_path / "half", TINY.replace(network_encoding="float16")).bundle
    assert plain.manifest["network"]["weights"] == "float32"
    assert half.manifest["network"]["weights"] == half.manifest["network"]["weights_requested"] == "float16"
    assert half.manifest["network"]["bytes"] == len(half.network) < 0.62 * len(plain.network)
    graph = onnx.load_model_from_string(half.network).graph
    square = [t for t in graph.initializer if list(t.dims) == [TINY.width, TINY.width]]
    assert len(square) == TINY.layers and all(t.data_type == onnx.TensorProto.FLOAT16 for t in square)
    _, full, _ = _fields(read_bundle(half.path))
    assert np.abs(full(half.centers)[0]).max() < math.sqrt(3.0) * CENTER_RANGE / 65535 + 2e-5
    assert half.manifest["fit"]["max_abs_F_at_centers_normalised"] < 2e-5
    quality = half.manifest["quality"]["surface_abs_F"]["mean"]
    assert quality <= plain.manifest["quality"]["surface_abs_F"]["mean"] * 1.5 + 2e-6


@pytest.mark.parametrize("above, kept", [(0.0, (16, 3)), (10.0, (8, 2))])
def test_a_larger_network_is_trained_when_the_first_is_far_off_the_surface(tmp_path, above, kept):
    """network_fallback: the next size is trained while the last one's mean |f| on the surface exceeds the
    threshold (0: always; 10: never, a normalised |f| is at most ~2); the manifest says what was tried and why,
    the bundle holds the kept network, and progress never goes back."""
    mesh = procedural_mesh("torus")
    stages = []
    reporter = Reporter(lambda stage, fraction, overall, message: stages.append((stage, overall, message)))
    config = TINY.replace(width=8, layers=2, epochs=2, centers=1500, quality_samples=1000,
                          network_fallback=((16, 3),), network_fallback_above=above)
    bundle = fit_mesh(mesh, tmp_path / "m", config, reporter=reporter).bundle
    network = bundle.manifest["network"]
    assert (network["width"], network["layers"]) == kept
    # SLL layers: W (H x H), b (H) and q (H) each, then the output layer (H weights + bias)
    width, layers = kept
    assert network["parameters"] == layers * (width * width + 2 * width) + width + 1
    choice = network["choice"]
    assert choice["kept"] == {"width": kept[0], "layers": kept[1]}
    assert [(t["width"], t["layers"]) for t in choice["tried"]] == ([(8, 2), (16, 3)] if above == 0.0 else [(8, 2)])
    assert all(t["surface_abs_f_mean"] > above for t in choice["tried"][:-1])
    assert "2 x 8, then 3 x 16 (layers x width) while the mean |f|" in choice["rule"]
    overall = [value for _, value, _ in stages]
    assert overall == sorted(overall)
    messages = [message for stage, _, message in stages if stage == "training"]
    assert any(message.startswith("3 x 16: epoch") for message in messages) == (above == 0.0)


@pytest.mark.parametrize("spacing", [3e-4, 1e-3, 3.5e-3, 5.1e-3, 1.3e-2, 4e-2])
def test_the_centre_grid_from_the_spacing_is_the_coarsest_within_a_sixth_of_it(spacing):
    from lipsdf.worker.detail import CENTER_GRID_SPACINGS, center_grid_bits

    bits = center_grid_bits(0, spacing)
    step = 2.0 * CENTER_RANGE / 65535 * 2 ** (16 - bits)
    assert 8 <= bits <= 16
    assert step <= spacing / CENTER_GRID_SPACINGS or bits == 16  # no finer grid than the format's
    assert 2.0 * step > spacing / CENTER_GRID_SPACINGS or bits == 8
    assert center_grid_bits(14, spacing) == 14
