"""``lipsdf fit MESH --out BUNDLE_DIR [options]``.

Exit codes: 0 success; 1 the mesh or the fit failed (unreadable or degenerate
mesh, solver failure); 2 bad command-line options. Every failure prints one
line ``lipsdf fit: error: <reason>`` on stderr and leaves BUNDLE_DIR untouched.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from lipsdf.service.core.bundle import MANIFEST_FILE
from lipsdf.service.core.kernels import FIT_KERNELS

from lipsdf.service.core.fit_config import DEVICES, PRESETS, USER_OPTIONS, config_from_options

from lipsdf.service.cli_support import EXIT_FAILED, EXIT_INSTALLATION, OneLineParser


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="lipsdf fit", description="Fit a triangle mesh into a lipsdf model bundle.")
    parser.add_argument("mesh", help="input mesh (.obj .stl .ply .off .glb .gltf)")
    parser.add_argument("--out", required=True, help="bundle directory to write (replaced atomically if it is a bundle)")
    parser.add_argument("--name", help="model name in the manifest (default: the --out directory's name)")
    parser.add_argument("--preset", choices=tuple(PRESETS), default="default",
                        help="base settings: fast (previews, <= 90 s), default (<= 5 min), paper (the paper's)")
    parser.add_argument("--samples", type=int, help="training points")
    parser.add_argument("--centers", type=int, help="RBF centres on the surface")
    parser.add_argument("--epochs", type=int, help="training epochs")
    parser.add_argument("--layers", type=int, help="SLL layers")
    parser.add_argument("--width", type=int, help="hidden width")
    parser.add_argument("--network-fallback", nargs="*", metavar="WIDTHxLAYERS",
                        help="other (deeper or wider) networks to train instead, in turn, while the last one's mean |f| on the surface "
                             "exceeds --network-fallback-above (default preset: 64x10; none: off; --width or --layers "
                             "alone turn it off)")
    parser.add_argument("--network-fallback-above", type=float,
                        help="mean |f| on the separating surface above which the next network is trained (1.2e-3)")
    parser.add_argument("--groupsort", action=argparse.BooleanOptionalAction, default=None,
                        help="GroupSort2 between layers")
    parser.add_argument("--kernel", choices=FIT_KERNELS,
                        help="radial kernel of the detail field (auto: Wendland C2 unless sigma is many spacings)")
    parser.add_argument("--support-scale", type=float, help="sigma = S x max distance of a centre to f's zero set (1.1)")
    parser.add_argument("--prune", type=float, help="drop centres with |w| below this and re-solve (0 = off)")
    parser.add_argument("--solver-regularisation", type=float, metavar="LAMBDA",
                        help="finest level: solve (A + LAMBDA I) w = -f, damping the weights' oscillation that "
                             "loosens every certified bound, at LAMBDA |w| of error at the centres (default and fast 0.01; 0 = exact)")
    parser.add_argument("--refine-rounds", type=int,
                        help="rounds that place centres where |F| is still largest (0 = uniform centres only)")
    parser.add_argument("--refine-target", type=float,
                        help="then more refinement rounds while mean |F| on the surface exceeds this "
                             "(normalised units; default preset 3e-5, 0 = off)")
    parser.add_argument("--refine-cap", type=float,
                        help="those extra rounds stop when the centres reach this x --centers (1.5)")
    parser.add_argument("--zero-set-rounds", type=int,
                        help="rounds that add centres where F's zero set strays from the mesh (0 = off)")
    parser.add_argument("--zero-set-anchors", action=argparse.BooleanOptionalAction, default=None,
                        help="zero-set rounds also pin F to the mesh's signed distance at the stray points")
    parser.add_argument("--slope-anchors", type=float,
                        help="one round of off-surface anchor pairs (exact signed distance, one centre spacing out) "
                             "where |grad F| on the surface is below this, on a field flat somewhere (default "
                             "preset 0.7; 0 = off)")
    parser.add_argument("--coarse-levels", type=int,
                        help="up to this many coarser detail levels where centres are too far from f = 0 for the "
                             "finest support (default preset 3; 0 = the paper's single sigma)")
    parser.add_argument("--coarse-level-ratio", type=float,
                        help="each coarse level but the last corrects only the centres within this factor of the "
                             "farthest one's distance, a ladder of sigmas (0 = all far centres in the first level)")
    parser.add_argument("--fine-neighbours", type=float,
                        help="finest level: supports shrink, in classes, where a centre's support holds more than "
                             "about this many centres (e.g. 52; 0 = one sigma, the presets')")
    parser.add_argument("--neighbour-budget", type=float,
                        help="finest level: fitted again with a smaller support (one sigma still) when the "
                             "refinement rounds leave its centres more than this many neighbours each (0 = off)")
    parser.add_argument("--surface-weight", type=float,
                        help="weight (x the hinge weight) of mean |f| on the mesh's separating surface in the "
                             "training loss: pulls f's zero set onto the mesh (0 = off, the presets' value)")
    parser.add_argument("--surface-slope-weight", type=float,
                        help="weight (x the hinge weight) of how far f falls short of slope 1 across the separating "
                             "surface, in the surface term's phases (needs --surface-weight > 0): steepens f at its zero set (0 = off)")
    parser.add_argument("--region-box", type=float, nargs=6, metavar=("XMIN", "YMIN", "ZMIN", "XMAX", "YMAX", "ZMAX"),
                        help="partial detail field: centres only in this box (mesh units)")
    parser.add_argument("--bf16", action=argparse.BooleanOptionalAction, default=None, help="bf16 autocast in training")
    parser.add_argument("--seed", type=int, help="random seed")
    parser.add_argument("--device", choices=DEVICES, help="training device")
    parser.add_argument("--threads", type=int, help="CPU threads (0 = all)")
    parser.add_argument("--preview", action=argparse.BooleanOptionalAction, default=None,
                        help="render preview.png into the bundle (default on)")
    parser.add_argument("--detail-encoding", choices=("quantised-16", "float32"),
                        help="storage of the detail field: quantised-16 (16-bit grids packed "
                             "losslessly, 4.3-4.6 bytes a centre, the default; the fit solves and bounds the "
                             "decoded field) or float32 (16 bytes)")
    parser.add_argument("--center-bits", type=int, metavar="BITS",
                        help="bits of the quantised centre grid the finest level's centres keep: 0 = the coarsest "
                             "grid within a sixth of their spacing (the default and fast presets), 16 = steps of "
                             "6.1e-5 normalised; each bit fewer doubles the step and saves about 0.36 bytes a centre, "
                             "and each centre carries d's value from where it was placed")
    parser.add_argument("--network-encoding", choices=("float16", "float32"),
                        help="storage of the network's weight matrices: float16 (half the bytes, the default and "
                             "fast presets'; rounded after training, still 1-Lipschitz, the detail field fitted on "
                             "the rounded network) or float32 (the paper preset's)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars, summary only")
    return parser


def config_from_args(args: argparse.Namespace):
    """The preset with every given option applied; raise ValueError if invalid."""
    return config_from_options({"preset": args.preset, **{name: getattr(args, name) for name in USER_OPTIONS}})


class _Bars:
    """One tqdm bar per stage."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self.bar = None
        self.stage = None

    def __call__(self, stage: str, fraction: float, overall: float, message: str) -> None:
        if not self.enabled:
            return
        from tqdm import tqdm

        if stage != self.stage:
            self.close()
            self.stage = stage
            self.bar = tqdm(total=1000, desc=f"{stage:<10}", bar_format="{desc} {percentage:3.0f}%|{bar}| {elapsed} {postfix}",
                            file=sys.stderr, leave=True)
        self.bar.n = int(1000 * min(max(fraction, 0.0), 1.0))
        self.bar.set_postfix_str(message[:60], refresh=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.n = self.bar.total
            self.bar.refresh()
            self.bar.close()
            self.bar = None


def _fmt(value, digits: int = 3) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.{digits}g}"
    return str(value)


def _network_line(network: dict) -> str:
    """``64 x 6 SLL`` and, when a fallback rule chose it, what each tried network measured."""
    line = f"{network['layers']} x {network['width']} SLL ({network['parameters']:,} parameters)"
    tried = (network.get("choice") or {}).get("tried") or []
    measured = [t for t in tried if "surface_abs_f_mean" in t]
    if measured:
        line += "; mean |f| on the surface " + ", ".join(
            f"{t['layers']} x {t['width']} {_fmt(t['surface_abs_f_mean'])}" for t in measured)
    return line


def summary_lines(manifest: dict) -> list[str]:
    """The human summary table printed at the end of a fit."""
    fit, detail, quality, source = manifest["fit"], manifest["detail"], manifest["quality"], manifest["source"]
    rows = [("model", manifest["name"]),
            ("mesh", f"{source['file_name']}: {source['faces']} faces, "
                     f"{'watertight' if source['watertight'] else 'NOT watertight (open or non-manifold; labels from winding numbers)'}")]
    rows += [(f"time {stage}", f"{seconds:.2f} s") for stage, seconds in fit["timings_s"].items()]
    rows += [
        ("time total", f"{sum(fit['timings_s'].values()):.2f} s"),
        ("device", f"{fit['device']} ({fit['threads']} threads)"),
        ("network", _network_line(manifest["network"])),
        ("|grad f| on surface", f"mean {_fmt(fit['training']['surface_grad_norm']['mean'])}, "
                                f"min {_fmt(fit['training']['surface_grad_norm']['min'])}"),
        ("projection", f"{fit['projection']['steps']} steps, {100 * fit['projection']['converged_fraction']:.2f}% converged, "
                       f"max |f| {_fmt(fit['projection']['max_residual_normalised'])}"),
        ("centre distance to f=0", ", ".join(f"{k} {_fmt(v)}" for k, v in fit["projection"]["distance_normalised"].items())),
        ("sigma", f"{_fmt(detail.get('fine_sigma_normalised', detail['sigma_normalised']), 4)} normalised, finest level "
                  f"({detail['sigma_rule']}); largest {_fmt(detail['sigma_normalised'], 4)} normalised = "
                  f"{_fmt(detail['sigma_world'], 4)} world"),
        ("kernel", f"{detail['kernel']} ({detail.get('kernel_rule', 'requested')})"),
        ("centres kept", f"{detail['count']} (placed {fit['centers_placed']}), {_fmt(detail['mean_neighbours'])} neighbours each"),
        ("solver", f"final solve {fit['solver']['iterations']} CG iterations "
                   f"({fit['solver'].get('total_iterations', fit['solver']['iterations'])} in all), "
                   f"relative residual {_fmt(fit['solver']['relative_residual'])}"
                   + (f", regularisation {_fmt(fit['solver']['regularisation'])}"
                      if fit['solver'].get('regularisation') else "")),
    ]
    for number, level in enumerate(fit.get("coarse_levels") or []):
        rows.append((f"coarse level {number + 1}" + (" (stragglers past the cap)" if level.get("stragglers") else ""),
                     f"sigma {_fmt(level['sigma_normalised'], 4)}, {level['count']} centres ({_fmt(level['mean_neighbours'])} "
                     f"neighbours each) for {level['far_centers']} centres farther than {_fmt(level['reach_normalised'])} "
                     f"from the zero set; max distance {_fmt(level['max_distance_before_normalised'])} -> "
                     f"{_fmt(level['max_distance_after_normalised'])}, {level['iterations']} CG iterations"))
    supports = fit.get("local_supports")
    if supports and supports.get("method"):
        classes = ", ".join(f"{c['count']} at {_fmt(c['sigma_normalised'], 4)}" for c in supports["classes"])
        rows.append(("local supports", f"{classes}; {_fmt(supports['mean_neighbours_one_sigma'])} -> "
                                       f"{_fmt(detail['mean_neighbours'])} neighbours each, {supports['iterations']} "
                                       f"BiCGSTAB iterations, {len(supports['checks'])} zero-set checks"))
    elif supports and supports.get("kept_one_sigma"):
        rows.append(("local supports", supports["kept_one_sigma"]))
    if "distance_after_coarse_levels_normalised" in fit["projection"] and fit.get("coarse_levels"):
        rows.append(("distance under the finest", ", ".join(
            f"{k} {_fmt(v)}" for k, v in fit["projection"]["distance_after_coarse_levels_normalised"].items())))
    if fit.get("thinned_for_memory"):
        thinned = fit["thinned_for_memory"]
        rows.append(("centres thinned", f"{thinned['placed']} -> {thinned['kept']}: {thinned['reason']}"))
    if fit.get("slope_anchors") and fit["slope_anchors"]["added"]:
        slope = fit["slope_anchors"]["added"][0]
        rows.append(("slope anchors", slope.get("skipped") or
                     f"+{slope['centers']} off-surface centres where |grad F| < "
                     f"{_fmt(fit['slope_anchors']['below_gradient'])} ({slope['flat_share']:.1%} of the surface)"))
    if fit.get("refinement"):
        refine = fit["refinement"]
        added = ", ".join(str(r["centers"]) for r in refine["added"])
        rows.append(("refinement", f"{refine['uniform_centers']} uniform + {added} where |F| was largest "
                                   f"({len(refine['added'])} round(s))"))
        if refine.get("target_mean_abs_F_normalised"):
            estimates = ", ".join(_fmt(r["mean_abs_F_normalised"], 2) for r in refine["added"])
            final = refine.get("final_estimate")
            if final:
                estimates += f", {_fmt(final['mean_abs_F_normalised'], 2)}"
            rows.append(("refinement target", f"mean |F| {_fmt(refine['target_mean_abs_F_normalised'])}: estimates "
                                              f"{estimates}; stopped: {refine.get('stopped', '-')}"))
    if fit.get("zero_set_refinement"):
        zero_set = fit["zero_set_refinement"]
        added = ", ".join(str(r["centers"]) for r in zero_set["added"])
        rows.append(("zero-set refinement", f"+{added} centres where F = 0 strayed more than "
                                            f"{_fmt(zero_set['deviation_normalised'])} from the mesh"))
    if fit.get("pruning"):
        prune = fit["pruning"]
        rows.append(("pruning", f"|w| < {prune['threshold']}: dropped {prune['dropped']}, re-solved in {prune['iterations']} iterations"))
    rows += [
        ("Lipschitz bound K", _fmt(manifest["lipschitz_bound"], 4)),
        ("sizes", f"network {manifest['network']['bytes']} B + detail {detail['bytes']} B vs mesh {quality['mesh_bytes']} B "
                  f"(ratio {_fmt(quality['compression_ratio'])})"),
        ("|F| on surface", ", ".join(f"{k} {_fmt(v)}" for k, v in quality["surface_abs_F"].items())),
        ("|F|/|grad F| on surface", ", ".join(f"{k} {_fmt(v)}" for k, v in quality["surface_distance_estimate"].items())),
        ("|f| on surface (net only)", ", ".join(f"{k} {_fmt(v)}" for k, v in quality["network_surface_abs_f"].items())),
        ("zero set to mesh", ", ".join(f"{k} {_fmt(quality['zero_set_to_mesh'][k])}" for k in ("mean", "p99", "max"))),
        ("sign agreement", f"{100 * quality['sign_agreement']:.2f}%"),
        ("far-field rel. error", ", ".join(f"{k} {_fmt(quality['far_field_relative_error'][k])}" for k in ("mean", "p99", "max"))),
        ("max |grad F| off support", _fmt(quality["max_grad_outside_support"], 5)),
        *([("overestimation", f"{100 * quality['overestimation']['fraction']:.3f}% of box points with |F| > |SDF| + "
                              f"{_fmt(quality['overestimation']['slack_normalised'])}")] if "overestimation" in quality else []),
        *([("neighbours near surface", ", ".join(f"{k} {_fmt(v)}" for k, v in quality["neighbours_near_surface"].items()))]
          if "neighbours_near_surface" in quality else []),
        *_meaningful_rows(manifest),
        ("units", "lengths normalised (longest bbox side = 2) unless marked world"),
    ]
    width = max(len(key) for key, _ in rows)
    return [f"{key:<{width}}  {value}" for key, value in rows]


def _meaningful_rows(manifest: dict) -> list[tuple[str, str]]:
    """An open mesh's statistics where it defines inside and outside (closed meshes: none, they are the same)."""
    meaningful = manifest["quality"].get("where_meaningful")
    if manifest["source"].get("watertight") or not meaningful:
        return []
    zero_set = meaningful["zero_set_to_mesh"]
    return [("where meaningful (open)",
             f"{100 * meaningful['separating_share']:.1f}% of the surface separates inside from outside: |F| mean "
             f"{_fmt(meaningful['surface_abs_F']['mean'])}, |F|/|grad F| mean "
             f"{_fmt(meaningful['surface_distance_estimate']['mean'])}; zero set p99 {_fmt(zero_set['p99'])} "
             f"without {zero_set['undecided_points']} points where the mesh leaves inside and outside undecided")]


def _check_destination(out: Path) -> None:
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not (out / MANIFEST_FILE).is_file())):
        raise ValueError(f"--out {out} exists and is not a bundle directory; refusing to replace it")


def fit_main(argv: list[str]) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        config = config_from_args(args)
    except ValueError as exc:
        parser.error(str(exc))
    out = Path(args.out)
    from .fit import FitError, Reporter, fit_file
    from lipsdf.service.core.errors import FeatureUnavailable, StorageFull
    from lipsdf.service.core.mesh_input import MeshError

    bars = _Bars(enabled=not args.quiet)
    try:
        _check_destination(out)
        result = fit_file(args.mesh, out, config, name=args.name, reporter=Reporter(bars))
    except (MeshError, FitError, ValueError, RuntimeError, StorageFull) as exc:
        bars.close()
        print(f"lipsdf fit: error: {exc}", file=sys.stderr)
        return EXIT_FAILED
    except FeatureUnavailable as exc:
        bars.close()
        print(f"lipsdf fit: error: {exc}", file=sys.stderr)
        return EXIT_INSTALLATION
    except KeyboardInterrupt:
        bars.close()
        print("lipsdf fit: error: interrupted; nothing written", file=sys.stderr)
        return 130
    bars.close()
    print("\n".join(summary_lines(result.bundle.manifest)))
    print(f"bundle written to {out}")
    return 0
