"""Local supports on the finest level: radii that follow the centres' density, solved and bounded exactly.

Unit checks on a plane of centres whose right half is twice as dense as its left, then a fit of a sphere
under the exact sphere network (f = |x| - 0.5, 1-Lipschitz) with a refinement round, whose extra centres make
the density uneven, with and without local supports.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
import trimesh
from scipy.spatial.distance import cdist

from lipsdf.service.core.bundle import Level, read_bundle
from lipsdf.service.core.engine import SdfModel
from lipsdf.service.core.fit_config import FitConfig, preset
from lipsdf.service.core.kernels import phi
from lipsdf.service.core.mesh_input import NormalisedMesh
from lipsdf.service.core.multilevel import MultilevelDetail
from lipsdf.worker import local_supports
from lipsdf.worker.detail import lipschitz_bound, rbf_matrix
from lipsdf.worker.export import onnx_session
from lipsdf.worker.fit import Reporter, _onnx_field, fit_detail_field
from lipsdf.worker.sampling import sample_surface
from tests.service_fixtures import SPHERE_RADIUS, ball_samples, sphere_network

SPACING = 0.02
SIGMA = 5 * SPACING


def _uneven_plane(rng: np.random.Generator) -> np.ndarray:
    """Jittered grid centres on z = 0: spacing SPACING for x < 0, SPACING / sqrt(2) (twice as dense) for x >= 0."""
    def grid(step, x0, x1):
        xs, ys = np.meshgrid(np.arange(x0, x1, step), np.arange(-0.6, 0.6, step), indexing="ij")
        points = np.stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)], axis=1)
        return points + rng.uniform(-0.2, 0.2, size=points.shape) * step * np.array([1, 1, 0])
    return np.concatenate([grid(SPACING, -0.6, 0.0), grid(SPACING / np.sqrt(2), 0.0, 0.6)])


def test_denser_centres_get_smaller_supports_with_the_target_neighbour_count():
    centers = _uneven_plane(np.random.default_rng(0))
    counts = np.diff(rbf_matrix(centers, SIGMA, "wendland-c2").indptr)
    left_count = np.median(counts[(np.abs(centers[:, 0] + 0.3) < 0.1) & (np.abs(centers[:, 1]) < 0.3)])
    plan = local_supports.support_classes(centers, SIGMA, "wendland-c2", float(left_count), np.zeros(len(centers)),
                                          support_scale=1.1)
    radii = np.asarray(plan.sigmas)[plan.classes]
    assert plan.sigmas == sorted(plan.sigmas, reverse=True) and plan.sigmas[0] == SIGMA
    interior = np.abs(centers[:, 1]) < 0.6 - SIGMA  # the plane's edges have fewer neighbours
    left = interior & (centers[:, 0] < -2 * SIGMA) & (centers[:, 0] > -0.6 + SIGMA)
    right = interior & (centers[:, 0] > 2 * SIGMA) & (centers[:, 0] < 0.6 - SIGMA)
    assert np.all(radii[left] == SIGMA)
    # twice the density: the radius shrinks by about sqrt(2) (the ladder's rung sigma / 2^(3/6), or the one
    # above where the count falls short of twice the target)
    assert np.median(radii[right]) == pytest.approx(SIGMA / np.sqrt(2))
    assert radii[right].max() <= SIGMA / local_supports.CLASS_STEP ** 2 * (1 + 1e-12)
    # and each centre's own support then holds about as many centres on both sides
    matrix = rbf_matrix(centers, SIGMA, "wendland-c2", column_sigmas=radii)
    per_column = np.bincount(matrix.indices, minlength=len(centers))
    assert abs(np.median(per_column[right]) / np.median(per_column[left]) - 1.0) < 0.1
    assert plan.record["classes"][0]["count"] == int((plan.classes == 0).sum())


def test_only_centres_near_the_zero_set_shrink_when_an_offset_limit_is_set():
    centers = _uneven_plane(np.random.default_rng(0))
    distances = np.where(centers[:, 1] > 0.0, 3e-3, 1e-3)
    plan = local_supports.support_classes(centers, SIGMA, "wendland-c2", 60.0, distances, support_scale=1.1,
                                          max_offset=2e-3)
    radii = np.asarray(plan.sigmas)[plan.classes]
    dense = centers[:, 0] > 2 * SIGMA
    assert np.all(radii[dense & (distances > 2e-3)] == SIGMA)
    assert np.all(radii[dense & (distances < 2e-3) & (np.abs(centers[:, 1]) < 0.6 - SIGMA)
                        & (centers[:, 1] < -SIGMA)] < SIGMA)
    assert plan.record["kept_for_offset"] == int((distances > 2e-3).sum())


def test_a_support_never_shrinks_below_the_reach_of_its_centre_s_distance_to_the_zero_set():
    centers = _uneven_plane(np.random.default_rng(0))
    distances = np.where(centers[:, 0] > 0.3, SIGMA / 1.1 * 0.99, 0.0)  # these centres need the full radius
    plan = local_supports.support_classes(centers, SIGMA, "wendland-c2", 60.0, distances, support_scale=1.1)
    radii = np.asarray(plan.sigmas)[plan.classes]
    assert np.all(radii[centers[:, 0] > 0.3] == SIGMA)
    assert np.all(radii >= 1.1 * distances * (1 - 1e-12))
    assert (radii[(centers[:, 0] > 2 * SIGMA) & (centers[:, 0] < 0.3 - SIGMA)] < SIGMA).all()
    assert plan.record["limited_by_distance"] > 0


def test_the_variable_matrix_is_its_dense_definition_and_the_solve_interpolates_through_the_engine_s_levels():
    rng = np.random.default_rng(1)
    centers = rng.uniform(-1, 1, size=(500, 3))
    classes = rng.integers(0, 3, size=500)
    sigmas = [0.5, 0.42, 0.35]
    radii = np.asarray(sigmas)[classes]
    matrix = rbf_matrix(centers, 0.5, "wendland-c2", column_sigmas=radii)
    dense = phi(cdist(centers, centers) / radii[None, :], "wendland-c2")
    assert np.allclose(matrix.toarray(), dense, atol=1e-12)
    with pytest.raises(ValueError):
        rbf_matrix(centers, 0.5, "wendland-c2", column_sigmas=radii, upper=True)
    with pytest.raises(ValueError):
        rbf_matrix(centers, 0.4, "wendland-c2", column_sigmas=radii)  # a radius beyond the grid's cell
    plan = local_supports.SupportClasses(classes, sigmas, {})
    system = local_supports.LocalSupportSystem(centers, plan, "wendland-c2")
    rhs = rng.normal(size=500)
    solve = system.solve(rhs, tolerance=1e-9)
    assert np.linalg.norm(dense @ solve.weights - rhs) <= 1.01e-9 * np.linalg.norm(rhs)
    # the service sees the classes as levels: the sum of their fields interpolates the right-hand side
    order = np.argsort(classes, kind="stable")
    detail = MultilevelDetail(centers[order], solve.weights[order],
                              [Level(s, "wendland-c2", int((classes == c).sum())) for c, s in enumerate(sigmas)])
    assert np.allclose(detail.evaluate(centers[order]), rhs[order], atol=1e-7)


def test_a_solve_that_cannot_converge_is_reported_not_accepted():
    from lipsdf.worker.detail import SolverError

    rng = np.random.default_rng(2)
    centers = rng.uniform(-1, 1, size=(300, 3))
    centers[1] = centers[0] + 1e-13  # two centres at one place: the matrix is singular
    plan = local_supports.SupportClasses(np.zeros(300, dtype=np.int64), [0.6], {})
    system = local_supports.LocalSupportSystem(centers, plan, "wendland-c2")
    rhs = rng.normal(size=300)
    rhs[1] = -rhs[0]
    with pytest.raises(SolverError):
        system.solve(rhs, tolerance=1e-10)


def test_the_joint_bound_bounds_the_gradient_and_is_at_most_the_sum_of_the_classes_bounds():
    rng = np.random.default_rng(3)
    centers = rng.uniform(-1, 1, size=(600, 3)).astype(np.float32)
    weights = rng.normal(size=600).astype(np.float32)
    classes = (centers[:, 0] > 0).astype(np.int64) + (centers[:, 0] > 0.5)
    sigmas = [0.3, 0.25, 0.2]
    joint = local_supports.joint_lipschitz_term(centers, weights, classes, sigmas, "wendland-c2")
    separate = sum(lipschitz_bound(centers[classes == c], weights[classes == c], s, "wendland-c2") - 1.0
                   for c, s in enumerate(sigmas))
    assert joint <= separate * (1 + 1e-12)
    order = np.argsort(classes, kind="stable")
    detail = MultilevelDetail(centers[order], weights[order],
                              [Level(s, "wendland-c2", int((classes == c).sum())) for c, s in enumerate(sigmas)])
    points = np.concatenate([centers[rng.integers(600, size=40_000)] + rng.normal(scale=0.1, size=(40_000, 3)),
                             rng.uniform(-1.3, 1.3, size=(40_000, 3))])
    _, gradient = detail.evaluate(points, gradient=True)
    assert np.linalg.norm(gradient, axis=1).max() <= joint


# ------------------------------------------------------------------------------------------------ a fit
CONFIG = preset("fast").replace(centers=5000, refine_rounds=1, refine_fraction=0.5, zero_set_rounds=0,
                                quality_samples=2000, preview=False, threads=1, kernel="wendland-c2")


@pytest.fixture(scope="module")
def sphere():
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=SPHERE_RADIUS)
    return NormalisedMesh(vertices=np.asarray(mesh.vertices), faces=np.asarray(mesh.faces), center=np.zeros(3),
                          scale=1.0, source={"file_name": "sphere.obj", "faces": len(mesh.faces)})


@pytest.fixture(scope="module")
def network_field():
    network = sphere_network()
    return _onnx_field(onnx_session(network, threads=1), onnx_session(network, threads=1))


@pytest.fixture(scope="module")
def fits(sphere, network_field):
    def fit(config: FitConfig):
        return fit_detail_field(sphere, network_field, config, np.random.default_rng(0), Reporter())
    single = fit(CONFIG.replace(fine_neighbours=0.0))
    local = fit(CONFIG.replace(fine_neighbours=0.6 * single.mean_neighbours))
    return single, local


def _abs_F(fit, network_field, points):
    points = points.astype(np.float32)
    return np.abs(network_field.values(points) + fit.detail().evaluate(points))


def test_the_fit_shrinks_supports_where_the_refinement_made_centres_dense(fits, sphere, network_field):
    single, local = fits
    assert not single.fine_classes and single.local_supports is None
    assert len(local.fine_classes) >= 2
    radii = [sigma for sigma, _, _, _ in local.fine_classes]
    assert radii == sorted(radii, reverse=True) and radii[0] <= single.sigma
    assert sum(count for _, count, _, _ in local.fine_classes) == len(local.weights) == len(single.weights)
    assert local.local_supports["method"] == "BiCGSTAB"
    # the zero set was searched for strays the smaller supports could have made
    assert local.local_supports["checks"] and local.local_supports["checks"][0]["zero_set_points"] > 1000
    assert local.local_supports["relative_residual"] <= CONFIG.solver_tolerance
    # fewer neighbours at every query point near the surface, the field as accurate
    surface = sample_surface(sphere.trimesh, 20_000, np.random.default_rng(1))
    assert local.detail().neighbour_count(surface).mean() < 0.8 * single.detail().neighbour_count(surface).mean()
    assert local.mean_neighbours < 0.8 * single.mean_neighbours
    assert _abs_F(local, network_field, surface).mean() <= 1.3 * _abs_F(single, network_field, surface).mean()
    # F is pinned at every centre, whichever class holds it (to the value the fit carried there: its grid moved
    # the centres by up to half a step of the coarse grid this sparse a fit takes)
    pinned = network_field.values(local.centers.astype(np.float32)) + local.detail().evaluate(local.centers)
    assert local.center_bits < 16 and np.abs(pinned - local.targets).max() <= 1e-4


def test_the_fitted_classes_keep_every_bound(fits):
    _, local = fits
    detail = local.detail()
    rng = np.random.default_rng(4)
    points = np.concatenate([local.centers[rng.integers(len(local.centers), size=20_000)]
                             + rng.normal(scale=0.03, size=(20_000, 3)), rng.uniform(-1, 1, size=(5000, 3))])
    _, grad_d = detail.evaluate(points, gradient=True)
    grad_f = points / np.linalg.norm(points, axis=1, keepdims=True)
    assert np.linalg.norm(grad_f + grad_d, axis=1).max() <= local.lipschitz_bound
    inside = detail.support_mask(points)
    balls, radii = points[inside][:60], rng.uniform(0.0, 0.05, size=60)
    for centre, radius, bound in zip(balls, radii, detail.gradient_bound(balls, radii)):
        gradients = detail.evaluate(ball_samples(centre, radius, 300, rng), gradient=True)[1]
        assert np.linalg.norm(gradients, axis=1).max() <= bound + 1e-9


def test_a_bundle_with_local_supports_answers_what_the_fit_computed(tmp_path, monkeypatch):
    from tests.worker_fixtures import TINY, procedural_mesh
    from lipsdf.worker import fit as fit_module

    # the tiny network's zero set strays everywhere by more than the check's 1e-3 and the check would give
    # every centre its full support back: this test is about how classes are stored and served
    monkeypatch.setattr(fit_module, "LOCAL_SUPPORT_CHECKS", 0)
    monkeypatch.setattr(fit_module, "LOCAL_SUPPORT_FLAT", 0.0)
    monkeypatch.setattr(fit_module, "LOCAL_SUPPORT_MAX_OFFSET", np.inf)
    fit_mesh = fit_module.fit_mesh

    config = TINY.replace(refine_rounds=1, refine_fraction=0.5, min_support_spacing=5.0, kernel="wendland-c2",
                          fine_neighbours=40.0, threads=1)
    mesh = procedural_mesh("torus")
    fit_mesh(mesh, tmp_path / "torus", config)
    bundle = read_bundle(tmp_path / "torus")
    fine = [level for level in bundle.manifest["detail"]["levels"] if level["role"] == "fine"]
    assert len(fine) >= 2 and len(bundle.levels) == len(bundle.manifest["detail"]["levels"])
    record = bundle.manifest["fit"]["local_supports"]
    assert record["lipschitz_term_joint"] + 1.0 == pytest.approx(bundle.lipschitz_bound)
    assert bundle.manifest["quality"]["neighbours_near_surface"]["mean"] < record["neighbours_at_one_sigma"]
    with ThreadPoolExecutor(1) as pool:
        model = SdfModel(bundle, pool)
        centers = bundle.centers.astype(np.float64)
        world = centers * bundle.scale + bundle.center
        # F = 0 at the surface centres (the torus has no anchors: no zero-set rounds), whichever class holds them
        assert np.abs(model.value(world)).max() <= 1e-4 * bundle.scale
        assert model.detail.finest_sigma == pytest.approx(min(level["sigma_normalised"] for level in fine))


# the finest level's two neighbour options: local supports (classes) and the neighbour budget (a second pass)
NEIGHBOUR_OPTIONS = ("fine_neighbours", "neighbour_budget")


@pytest.mark.parametrize("option", NEIGHBOUR_OPTIONS)
@pytest.mark.parametrize("value", [5.0, -1.0, True, "58", float("nan"), 2000.0])
def test_neighbour_options_are_validated(option, value):
    from lipsdf.service.core.fit_config import config_from_options

    with pytest.raises(ValueError, match=option):
        config_from_options({option: value})


@pytest.mark.parametrize("option", NEIGHBOUR_OPTIONS)
def test_neighbour_options_are_options_of_the_cli_and_of_fit_jobs(option):
    from lipsdf.service.core.fit_config import config_from_options
    from lipsdf.worker.fit_cli import build_parser, config_from_args

    assert getattr(config_from_options({option: 40}), option) == 40.0
    assert getattr(config_from_options({option: 0}), option) == 0.0
    args = build_parser().parse_args(["mesh.obj", "--out", "x", "--" + option.replace("_", "-"), "45"])
    assert getattr(config_from_args(args), option) == 45.0
