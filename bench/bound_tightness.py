"""How tight the engine's certificates are near the surface, and what bounds them.

    python bench/bound_tightness.py BUNDLE_DIR MESH [--regularise 0.01 0.03 0.1] [--output FILE]

Every certified query (cover, clearance, collision, sweep, raycast steps) proves a ball free of F's zero set
from |F| at its centre and a bound on |grad F| in the ball. This measures, on points at normal offsets delta
from the mesh (normalised units):

- |F|, |grad F| and the certified zero-free radius (``SdfModel.zero_free_radius``) against delta: the radius
  over delta is what a certificate gets of the true room;
- the bound's pieces on the ball of radius |F| (``MultilevelDetail.step_terms``): the per-centre slope bound
  ``sum |w_i| max |phi'| / sigma`` and the Hessian bound, against the true |grad d|; the pointwise sums
  ``sum |w_i grad phi_i(x)|`` over single centres and over groups of centres in cells of 0.25-2 sigma show how
  much of the gap is cancellation between neighbouring weights (which no per-centre bound can see);
- with ``--regularise``: the finest level's weights re-solved from ``(A + lambda I) w = A w_0`` (the same right
  side): the slope bound and what it costs in |F| at the centres and on the surface.
"""

from __future__ import annotations

import argparse
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import scipy.sparse
import scipy.sparse.linalg
import trimesh
from scipy.spatial import cKDTree

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lipsdf.service.core.bundle import read_bundle  # noqa: E402
from lipsdf.service.core.detail import DetailField  # noqa: E402
from lipsdf.service.core.engine import SdfModel  # noqa: E402
from lipsdf.service.core.kernels import dphi_over_r  # noqa: E402
from lipsdf.worker.detail import rbf_matrix  # noqa: E402

OFFSETS = (0.0025, 0.005, 0.01, 0.02, 0.04, 0.08)


def surface_points(mesh: trimesh.Trimesh, bundle, count: int, seed: int):
    points, faces = trimesh.sample.sample_surface(mesh, count, seed=seed)
    return (points - bundle.center) / bundle.scale, mesh.face_normals[faces]


def certificate_rows(model: SdfModel, x0, normals) -> list[str]:
    rows = ["| delta | median \\|F\\| | median \\|grad F\\| | certified radius / delta (median, p10) | slope bound "
            "on B(x, \\|F\\|) | true \\|grad d\\| | Hessian bound x \\|F\\| |", "|---|---|---|---|---|---|---|"]
    for delta in OFFSETS:
        x = x0 + delta * normals
        value, gradient = model.field(x, gradient=True)
        radius = model.zero_free_radius(x, np.abs(value))
        _, _, terms = model.detail.step_terms(x, np.abs(value))
        room = radius / delta
        rows.append(f"| {delta:g} | {np.median(np.abs(value)):.4f} | {np.median(np.linalg.norm(gradient, axis=1)):.3f} "
                    f"| {np.median(room):.3f}, {np.quantile(room, 0.1):.3f} | {np.median(terms[:, 0]):.2f} "
                    f"| {np.median(terms[:, 1]):.3f} | {np.median(terms[:, 2] * np.abs(value)):.2f} |")
    return rows


def cancellation_rows(bundle, x, queries: int = 1000) -> list[str]:
    """Pointwise |grad d| against the sum of |grad| over centres and over groups of centres (finest level)."""
    level = bundle.levels[-1]
    start = sum(item.count for item in bundle.levels[:-1])
    centers = bundle.centers[start:].astype(np.float64)
    weights = bundle.weights[start:].astype(np.float64)
    sigma = level.sigma
    tree = cKDTree(centers)
    neighbours = tree.query_ball_point(x[:queries], sigma)
    rows = ["| grouping | median \\|grad d(x)\\| | median sum over groups of \\|grad\\| |", "|---|---|---|"]
    groupings = [("single centres", None)] + [(f"cells of {g:g} sigma", g) for g in (0.25, 0.5, 1.0, 2.0)]
    for label, cell in groupings:
        group = (np.arange(len(centers)) if cell is None
                 else np.unique(np.floor(centers / (cell * sigma)).astype(np.int64), axis=0, return_inverse=True)[1].ravel())
        totals, sums = [], []
        for point, index in zip(x[:queries], neighbours):
            index = np.asarray(index, dtype=np.int64)
            offset = point - centers[index]
            r = np.linalg.norm(offset, axis=1) / sigma
            grad = (weights[index] * dphi_over_r(r, level.kernel) / sigma**2)[:, None] * offset
            _, inverse = np.unique(group[index], return_inverse=True)
            per_group = np.zeros((inverse.max() + 1 if len(inverse) else 0, 3))
            np.add.at(per_group, inverse, grad)
            totals.append(np.linalg.norm(grad.sum(axis=0)))
            sums.append(np.linalg.norm(per_group, axis=1).sum())
        rows.append(f"| {label} | {np.median(totals):.3f} | {np.median(sums):.3f} |")
    return rows


def regularise_rows(model: SdfModel, bundle, x_surface, x_offset, lambdas) -> list[str]:
    """The finest level re-solved with Tikhonov regularisation: its slope bound and F on the surface."""
    level = bundle.levels[-1]
    start = sum(item.count for item in bundle.levels[:-1])
    centers = bundle.centers[start:].astype(np.float64)
    weights = bundle.weights[start:].astype(np.float64)
    matrix = rbf_matrix(centers, level.sigma, level.kernel)
    rhs = matrix @ weights
    reference = DetailField(centers, weights, level.sigma, level.kernel).evaluate(x_surface)
    # F without the finest level, on the surface: the network and the coarse levels
    rest = model.field(x_surface) - reference
    rows = ["| lambda | slope bound at delta 0.01 (r 0.0074) | \\|d\\| change at centres mean / p99 | on the surface "
            "mean / p99 | surface \\|F\\| mean / p99 |", "|---|---|---|---|---|"]
    for lam in (0.0, *lambdas):
        if lam:
            solved, info = scipy.sparse.linalg.cg(matrix + lam * scipy.sparse.identity(matrix.shape[0]), rhs,
                                                  rtol=1e-8, maxiter=4000)
            if info:
                rows.append(f"| {lam:g} | CG did not converge ({info}) | | |")
                continue
        else:
            solved = weights
        field = DetailField(centers, solved, level.sigma, level.kernel)
        at_centres = np.abs(matrix @ solved - rhs)
        detail = field.evaluate(x_surface)
        on_surface = np.abs(detail - reference)
        surface_value = np.abs(rest + detail)
        _, _, terms = field.step_terms(x_offset, 0.0074)
        rows.append(f"| {lam:g} | {np.median(terms[:, 0]):.2f} | {at_centres.mean():.1e} / "
                    f"{np.quantile(at_centres, 0.99):.1e} | {on_surface.mean():.1e} / {np.quantile(on_surface, 0.99):.1e} "
                    f"| {surface_value.mean():.2e} / {np.quantile(surface_value, 0.99):.2e} |")
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("bundle", type=Path)
    parser.add_argument("mesh", type=Path)
    parser.add_argument("--points", type=int, default=20_000)
    parser.add_argument("--regularise", type=float, nargs="*", default=[])
    parser.add_argument("--output", type=Path)
    args = parser.parse_args(argv)
    bundle = read_bundle(args.bundle)
    mesh = trimesh.load(args.mesh, force="mesh")
    x0, normals = surface_points(mesh, bundle, args.points, seed=1)
    with ThreadPoolExecutor(2) as executor:
        model = SdfModel(bundle, executor)
        lines = [f"## {args.bundle.name} ({len(bundle.centers)} centres, finest sigma {bundle.levels[-1].sigma:.4f}, "
                 f"K {bundle.lipschitz_bound:.0f})", "", "Certificates at normal offsets delta from the mesh:", "",
                 *certificate_rows(model, x0, normals), "",
                 "Cancellation, finest level, points at delta 0.01 (a group's gradient is summed before its norm):",
                 "", *cancellation_rows(bundle, x0 + 0.01 * normals), ""]
        if args.regularise:
            lines += ["Finest level re-solved with (A + lambda I) w = A w_0:", "",
                      *regularise_rows(model, bundle, x0, x0 + 0.01 * normals, args.regularise), ""]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.output:
        with args.output.open("a") as handle:
            handle.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
