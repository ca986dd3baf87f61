"""Fit configuration: one frozen dataclass, and the presets."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from .kernels import FIT_KERNELS

DEVICES = ("auto", "cpu", "cuda")


@dataclass(frozen=True)
class FitConfig:
    # --- training samples (paper 4.1) ---
    samples: int = 500_000  # training points per epoch
    uniform_fraction: float = 0.2  # share drawn uniformly in the padded box; the rest near the surface
    surface_noise: float = 0.02  # std of the Gaussian offset of near-surface samples (normalised units)
    # --- network (paper 3.1) ---
    layers: int = 10  # SLL layers
    width: int = 128  # hidden width H; inputs are zero-padded to H
    groupsort: bool = False  # GroupSort2 between layers (the paper's code); plain SLL otherwise
    network_fallback: tuple[tuple[int, int], ...] = ()  # other (width, layers) networks trained instead, in turn, while the last one's mean |f| on the mesh's separating surface exceeds network_fallback_above
    network_fallback_above: float = 1.2e-3  # ...this, normalised units
    # --- training ---
    epochs: int = 300  # passes over the samples
    batch_size: int = 1000  # points per optimiser step
    muon_lr: float = 1e-4  # Muon learning rate for the square weight matrices
    adam_lr: float = 1e-4  # AdamW learning rate for biases, q and the output layer
    lr_decay: float = 0.0  # share of the steps at the end over which both learning rates decay linearly
    margin: float = 0.01  # hKR hinge margin m (normalised units)
    lambdas: tuple[float, ...] = (10.0, 100.0, 1000.0)  # hKR hinge weight, one per equal share of the epochs
    surface_weight: float = 0.0  # weight (x lambda) of mean |f| on separating surface samples in the loss: pulls f's zero set onto the mesh (0 = the paper's hKR only)
    surface_phases: int = 3  # ...in the last this many lambda phases (the zero set settles in the last)
    surface_slope_weight: float = 0.0  # weight (x lambda) of how far f falls short of rising 2 eps across the separating surface, mean relu(eps - (f(x + eps n) - f(x - eps n)) / 2) with n outward, in the surface term's phases: steepens f toward slope 1 at its zero set (0 = off)
    surface_slope_offset: float = 2e-3  # ...eps, normalised units
    bf16: bool = False  # bf16 autocast of matmuls on CPU (AMX) / CUDA
    # --- detail field (paper 3.2-3.4) ---
    centers: int = 100_000  # RBF centres sampled on the surface (in all, refinement included)
    refine_rounds: int = 0  # rounds that add centres where |F| on fresh surface samples is largest (0 = off)
    refine_fraction: float = 0.2  # share of `centers` placed by those rounds rather than spread uniformly
    refine_target: float = 0.0  # then more rounds of the same size while mean |F| on the surface exceeds this (normalised; 0 = off)
    refine_cap: float = 1.5  # ...until the centres reach this x `centers`
    zero_set_rounds: int = 0  # then rounds that add centres where F's zero set strays from the mesh (0 = off)
    zero_set_anchors: bool = False  # ...and also pin F to the mesh's exact signed distance at the stray zero-set points themselves (off-surface centres)
    slope_anchors: float = 0.0  # then one round of off-surface anchor pairs (one centre spacing out, exact signed distance) where |grad F| on fresh surface samples is below this, if over 1% of them are below 0.3 (0 = off)
    blue_noise: bool = True  # thin random surface samples to well-spread centres (False: plain random samples)
    kernel: str = "quadratic"  # radial kernel: quadratic (paper), wendland-c2, or auto (Wendland unless sigma is many spacings)
    support_scale: float = 1.1  # sigma = support_scale * max distance of a centre to f's zero set
    min_support_spacing: float = 3.0  # ...but at least this x the median centre spacing, so supports overlap (0 = off)
    coarse_levels: int = 0  # up to this many coarser levels under the finest, only where centres are too far from f = 0 for it (0 = the paper's one sigma); past it, up to 2 more for a few stragglers (worker/coarse_levels.py)
    coarse_level_ratio: float = 0.0  # each coarse level but the last corrects only the centres within this factor of the farthest one's distance, so a smaller sigma serves the rest (0 = every far centre in the first level)
    fine_neighbours: float = 0.0  # finest level: supports shrink, in classes, where a centre's support holds more than about this many centres (0 = one sigma)
    neighbour_budget: float = 0.0  # finest level: fitted again with a smaller spacing floor (one sigma still) when its centres hold more than this many neighbours each (0 = off)
    prune: float = 0.0  # drop centres with |w| below this, then isolated ones, and re-solve (0 = off)
    region_box: tuple[float, float, float, float, float, float] | None = None  # partial field, world units
    solver_tolerance: float = 1e-6  # relative residual of conjugate gradients
    solver_regularisation: float = 0.0  # lambda of the finest level's (A + lambda I) w = -f (zero-set centres and anchors keep 0): damps the weights' oscillation that loosens every certified bound, at lambda |w| of error at the centres (0 = exact interpolation)
    max_matrix_entries: int = 40_000_000  # memory cap on A's non-zeros (~0.5 GB); beyond it centres are thinned
    projection_steps: int = 200  # cap on safe projection steps onto f's zero set
    network_encoding: str = "float32"  # bundle storage of the network's square weight matrices: float32, or float16 (half the bytes: W rounded after training, so the network stays 1-Lipschitz and the detail field is fitted on the rounded one)
    detail_encoding: str = "quantised-16"  # bundle storage of centres and weights: quantised-16 (16-bit grids packed losslessly, 4.3-4.6 bytes a centre; the fit solves and bounds the decoded field) or float32 (16)
    center_bits: int = 16  # quantised-16 only: bits of the 16-bit centre grid the finest level's centres keep (coarse levels keep 16) (16: steps of 6.1e-5 normalised; each bit fewer doubles the step and saves about 0.36 bytes a centre), 0 = from the centres' spacing (the coarsest grid whose step is at most 1/6 of it); each centre carries d's value from where it was placed, so the grid moves the centres, not the field
    # --- quality report ---
    quality_samples: int = 50_000  # fresh points per quality measure
    preview: bool = True  # render preview.png (cutting plane, support, |grad F|, shaded surface) into the bundle
    # --- run ---
    seed: int = 0  # seeds sampling, initialisation and batching
    device: str = "auto"  # auto (cuda if available), cpu or cuda
    threads: int = 0  # torch CPU threads; 0 = all cores

    def validate(self) -> "FitConfig":
        """Return self, or raise ValueError naming the first bad option."""
        positive_ints = ("samples", "layers", "width", "epochs", "batch_size", "centers", "projection_steps",
                         "quality_samples", "max_matrix_entries")
        for name in positive_ints:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if self.width < 3 or (self.groupsort and self.width % 2):
            raise ValueError("width must be >= 3, and even with groupsort")
        for size in self.network_fallback:
            if not (isinstance(size, tuple) and len(size) == 2
                    and all(isinstance(v, int) and not isinstance(v, bool) for v in size)
                    and size[0] >= 3 and size[1] >= 1 and not (self.groupsort and size[0] % 2)):
                raise ValueError(f"network_fallback must hold (width >= 3, layers >= 1) pairs, got {size!r}")
        if not (isinstance(self.network_fallback_above, (int, float)) and not isinstance(self.network_fallback_above, bool)
                and 0.0 <= self.network_fallback_above < float("inf")):
            raise ValueError(f"network_fallback_above must be a non-negative number, got {self.network_fallback_above!r}")
        if self.kernel not in FIT_KERNELS:
            raise ValueError(f"kernel must be one of {', '.join(FIT_KERNELS)}, got {self.kernel!r}")
        if self.detail_encoding not in ("float32", "quantised-16"):
            raise ValueError(f"detail_encoding must be float32 or quantised-16, got {self.detail_encoding!r}")
        if (isinstance(self.center_bits, bool) or not isinstance(self.center_bits, int)
                or not (self.center_bits == 0 or 8 <= self.center_bits <= 16)):
            raise ValueError(f"center_bits must be 0 (from the spacing) or an integer in [8, 16], got {self.center_bits!r}")
        if self.center_bits != 16 and self.detail_encoding != "quantised-16":
            raise ValueError("center_bits below 16 needs detail_encoding quantised-16 (float32 centres have no grid)")
        if self.network_encoding not in ("float32", "float16"):
            raise ValueError(f"network_encoding must be float32 or float16, got {self.network_encoding!r}")
        if self.device not in DEVICES:
            raise ValueError(f"device must be one of {', '.join(DEVICES)}, got {self.device!r}")
        positive_floats = ("muon_lr", "adam_lr", "margin", "support_scale", "solver_tolerance", "surface_noise")
        for name in positive_floats:
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not value > 0 or value != value or value == float("inf"):
                raise ValueError(f"{name} must be a positive finite number, got {value!r}")
        if not (isinstance(self.surface_weight, (int, float)) and not isinstance(self.surface_weight, bool)
                and 0.0 <= self.surface_weight <= 100.0):
            raise ValueError(f"surface_weight must be a number in [0, 100], got {self.surface_weight!r}")
        if not (isinstance(self.surface_slope_weight, (int, float)) and not isinstance(self.surface_slope_weight, bool)
                and 0.0 <= self.surface_slope_weight <= 100.0):
            raise ValueError(f"surface_slope_weight must be a number in [0, 100], got {self.surface_slope_weight!r}")
        if self.surface_slope_weight > 0.0 and not self.surface_weight > 0.0:
            raise ValueError("surface_slope_weight needs surface_weight > 0: it runs on the surface term's samples")
        if not (isinstance(self.surface_slope_offset, (int, float)) and not isinstance(self.surface_slope_offset, bool)
                and 0.0 < self.surface_slope_offset <= 0.1):
            raise ValueError(f"surface_slope_offset must be a number in (0, 0.1], got {self.surface_slope_offset!r}")
        if isinstance(self.surface_phases, bool) or not isinstance(self.surface_phases, int) \
                or self.surface_phases < 1:
            raise ValueError(f"surface_phases must be a positive integer, got {self.surface_phases!r}")
        if not (isinstance(self.lr_decay, (int, float)) and 0.0 <= self.lr_decay <= 1.0):
            raise ValueError("lr_decay must be in [0, 1]")
        if not 0.0 <= self.uniform_fraction <= 1.0:
            raise ValueError("uniform_fraction must be in [0, 1]")
        if not (isinstance(self.min_support_spacing, (int, float)) and 0.0 <= self.min_support_spacing < 100.0):
            raise ValueError("min_support_spacing must be in [0, 100)")
        if isinstance(self.refine_rounds, bool) or not isinstance(self.refine_rounds, int) or self.refine_rounds < 0:
            raise ValueError(f"refine_rounds must be a non-negative integer, got {self.refine_rounds!r}")
        if isinstance(self.coarse_levels, bool) or not isinstance(self.coarse_levels, int) \
                or not 0 <= self.coarse_levels <= 8:
            raise ValueError(f"coarse_levels must be an integer in [0, 8], got {self.coarse_levels!r}")
        if not (isinstance(self.coarse_level_ratio, (int, float)) and not isinstance(self.coarse_level_ratio, bool)
                and (self.coarse_level_ratio == 0.0 or 1.0 < self.coarse_level_ratio <= 100.0)):
            raise ValueError(f"coarse_level_ratio must be 0 or a number in (1, 100], got {self.coarse_level_ratio!r}")
        if isinstance(self.zero_set_rounds, bool) or not isinstance(self.zero_set_rounds, int) \
                or self.zero_set_rounds < 0:
            raise ValueError(f"zero_set_rounds must be a non-negative integer, got {self.zero_set_rounds!r}")
        if not (isinstance(self.slope_anchors, (int, float)) and not isinstance(self.slope_anchors, bool)
                and 0.0 <= self.slope_anchors <= 1.0):
            raise ValueError(f"slope_anchors must be a number in [0, 1], got {self.slope_anchors!r}")
        if not (isinstance(self.fine_neighbours, (int, float)) and not isinstance(self.fine_neighbours, bool)
                and (self.fine_neighbours == 0.0 or 8.0 <= self.fine_neighbours <= 1000.0)):
            raise ValueError(f"fine_neighbours must be 0 or a number in [8, 1000], got {self.fine_neighbours!r}")
        if not (isinstance(self.neighbour_budget, (int, float)) and not isinstance(self.neighbour_budget, bool)
                and (self.neighbour_budget == 0.0 or 8.0 <= self.neighbour_budget <= 1000.0)):
            raise ValueError(f"neighbour_budget must be 0 or a number in [8, 1000], got {self.neighbour_budget!r}")
        if not (isinstance(self.refine_fraction, (int, float)) and 0.0 <= self.refine_fraction < 1.0):
            raise ValueError("refine_fraction must be in [0, 1)")
        if not (isinstance(self.refine_target, (int, float)) and not isinstance(self.refine_target, bool)
                and 0.0 <= self.refine_target < float("inf")):
            raise ValueError(f"refine_target must be a non-negative finite number, got {self.refine_target!r}")
        if not (isinstance(self.refine_cap, (int, float)) and not isinstance(self.refine_cap, bool)
                and 1.0 <= self.refine_cap <= 10.0):
            raise ValueError(f"refine_cap must be a number in [1, 10], got {self.refine_cap!r}")
        if not (isinstance(self.prune, (int, float)) and 0.0 <= self.prune < float("inf")):
            raise ValueError(f"prune must be a non-negative number, got {self.prune!r}")
        if not (isinstance(self.solver_regularisation, (int, float)) and not isinstance(self.solver_regularisation, bool)
                and 0.0 <= self.solver_regularisation <= 1.0):
            raise ValueError(f"solver_regularisation must be a number in [0, 1], got {self.solver_regularisation!r}")
        if not self.lambdas or any(not value > 0 for value in self.lambdas):
            raise ValueError("lambdas must be positive")
        if self.region_box is not None:
            box = tuple(float(v) for v in self.region_box)
            if len(box) != 6 or any(v != v or abs(v) == float("inf") for v in box):
                raise ValueError("region_box must be 6 finite numbers XMIN YMIN ZMIN XMAX YMAX ZMAX")
            if any(box[i] >= box[i + 3] for i in range(3)):
                raise ValueError("region_box minimum must be below its maximum on every axis")
        if self.threads < 0:
            raise ValueError("threads must be >= 0")
        return self

    def replace(self, **changes) -> "FitConfig":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        data = dataclasses.asdict(self)
        data["lambdas"] = list(self.lambdas)
        data["region_box"] = None if self.region_box is None else list(self.region_box)
        return data


PAPER = FitConfig()

# Measured on 2 CPU cores (bench/results/fit.md): the number of optimiser steps
# is what buys accuracy, so the presets keep small batches, train on fewer
# samples for more epochs, and use a Muon learning rate ~100x the paper's
# (which left |grad f| near 0.15 after 30 epochs and inflated sigma).
# Detail field: between centres an RBF interpolant ripples by a share of the
# residual that depends only on sigma / spacing and the kernel (reproducing
# a constant: quadratic 10% at 3 spacings, 2.4% at 5; Wendland C2 0.8% at 5),
# so the default takes Wendland C2 with sigma >= 5 spacings. A quarter of its
# 200k centres go where |F| is still largest after a first solve; then rounds
# of the same size continue while mean |F| on fresh surface samples exceeds
# 3e-5, up to 300k centres (a scan's fine detail, the bunny, needs them: the
# error left is the mesh's detail between centres, 5.5e-5 in distance at 200k
# whatever the network), and one zero-set round puts centres where F = 0
# strays from the mesh (fandisk's sharp edges: zero set p99 1.19e-3 -> 8.3e-4).
# Where the distance rule makes sigma many spacings (an open mesh's
# outliers), Wendland's matrix is too ill-conditioned for CG and the
# quadratic kernel ripples little: "auto" switches to it.
# The surface term in the last lambda phase (weight 0.3) pulls f's zero set
# onto the mesh: overestimation 0.26-0.68% -> 0-0.16% of box points on every
# shared mesh, mean |F| and K lower everywhere, at a slightly flatter network
# (bench/results/fit.md, session 5).
# The network: 6 x 64 (6.7x fewer FLOPs a point than 10 x 128) where its mean |f| on the surface is at most
# 1.2e-3 after training, 10 x 64 trained instead where it is not: on spot, fandisk and rocker-arm 6 x 64
# meets the goals 10 x 128 meets and answers near-surface values 3-4x faster (bench/results/network-default.md,
# session 7). Where it does not (the bunny, a scan, and the thin or open meshes), 10 x 64 measured within a few
# percent of 10 x 128 with 4x fewer FLOPs a point and a third of the training time (99-108 s against 300-470 s):
# beast, suzanne and the ogre miss the same goals with either; the bunny's |F| / |grad F| is 4.1e-5 against
# 3.9e-5 (goal 4e-5). Depth, not width, is what the bunny needed: 8 x 96 and 6 x 128 left mean |F| at 3.1-3.2e-5
# (session 10). `network_fallback=((128, 10),)` restores the larger network.
# The finest level solves (A + 0.01 I) w = -f: the exact interpolant's weights oscillate between neighbouring
# centres, which every certified bound pays for (their per-centre sums of |w| are 30-40x the true |grad d| near
# the surface); 0.01 left mean |F|, p99, the zero set and overestimation where they were on every shared mesh
# (three seeds on beast) and lowered K 8-30% with a 10-30% faster solve; 0.03 cost the bunny 9% of mean |F|
# (bench/results/bound-tightness.md, session 11).
DEFAULT = PAPER.replace(samples=200_000, epochs=30, batch_size=1024, muon_lr=0.02, adam_lr=1e-3, lr_decay=0.3,
                        width=64, layers=6, network_fallback=((64, 10),), network_fallback_above=1.2e-3,
                        centers=200_000, kernel="auto", min_support_spacing=5.0, refine_rounds=1,
                        refine_fraction=0.25, refine_target=3e-5, refine_cap=1.5, zero_set_rounds=1,
                        zero_set_anchors=True, slope_anchors=0.7, coarse_levels=5, surface_weight=0.3,
                        surface_phases=1, solver_regularisation=0.01, prune=1e-5,
                        network_encoding="float16", center_bits=0)
# The network's weight matrices are stored in float16 (network_encoding): rounded right after training, so the
# export check, the detail field and every bound are computed on the network the bundle holds, which stays
# 1-Lipschitz (each normaliser follows from its rounded W). Rounding moves f by 2e-5 on average (1.4e-4 at most);
# against float32 in the same run, `fast` kept its accuracy on every shared mesh to the digits reported with
# bundles 23-25% smaller (the bunny 0.25x -> 0.19x of its binary PLY), `default` on every mesh with bundles 5-9%
# smaller, at the same query speed (onnxruntime folds the Cast at load). Up to 5 coarse levels, not 3: the ogre
# and suzanne needed all 3 and ended 1-2% inside the finest support's reach, so on the ogre the rounded network
# left 4 centres beyond it after the third level, and those 4 set the finest sigma of 298k centres (0.0204 ->
# 0.0237: K 771 -> 1117, neighbours near the surface 140 -> 180); a fourth level of 67 centres serves them and
# the fit is the float32 one's again (K 767, 140 neighbours). A fit that needs at most 3 levels is unchanged
# (bench/results/fit.md, session 27).
# Centres on a grid of about a sixth of their spacing (center_bits 0: 13 of the grid's 16 bits on the shared meshes'
# `default` fits), each carrying d's value from where it was placed plus the last solve's change of d over the move:
# on spot mean |F| 2.39e-5 at 16 bits, 2.40e-5 at 13, for 3.5 bytes a centre instead of 4.6. Before, each centre
# pinned F to 0 where it was stored, up to half a 16-bit step off the surface, which cost 11% of mean |F| (2.69e-5)
# (bench/results/fit.md, session 29).
# Pruning (paper 3.4) at |w| < 1e-5 drops 1-6% of the centres (fandisk 6.2%, the others 0.8-1.8%) with mean and
# p99 |F|, the zero set, overestimation and K unchanged on every shared mesh, for up to 9 s more detail stage;
# 3e-5 drops 2-17% but costs fandisk 5.6% of its mean |F|, 1e-4 drops 8-39% and doubles it (2.2 -> 4.6e-5)
# (bench/results/fit.md, session 16).
# Local supports on the finest level (fine_neighbours, e.g. 52) are not in the presets: they cut the bunny's
# neighbours near the surface 78 -> 57 and K 101 -> 82 at unchanged accuracy, but a query still visits the
# centres of cells sized for the largest radius: with the classes in one lookup the bunny's queries ran
# 0.97-1.16x the one-sigma bundle's, spot's, fandisk's and rocker-arm's 0.87-0.96x, and the detail stage takes
# 12-76 s longer (bench/results/local-supports.md).
# A neighbour budget (neighbour_budget 60: the finest level fitted again at up to 4 spacings when the refinement
# rounds left more neighbours) cut beast's neighbours near the surface 90 -> 65 and the ogre's 143 -> 116 and K
# by a third, at accuracy within a few percent (the bunny 77 -> 58, its queries 1.03-1.16x), but where coarse
# levels hold many of the neighbours the queries ran 0.8-1.3x by query and run, for a detail stage run twice
# (bench/results/fit.md, session 18): an option.
# Previews: a quarter of the training steps and a fixed 30k centres, no refinement target; a 10 x 64 network
# and one zero-set round with anchors. Against session 10's fast (10 x 128, no zero-set round) on every shared
# mesh, same run: 44-65 s instead of 73-88 s, bundles 0.43 MB instead of 0.91 MB, mean |F| within -10%..+20%,
# the zero set p99 lower on six meshes (beast 1.1e-2 -> 1.9e-3; the bunny 2.3e-3 -> 2.5e-3); the ogre's
# overestimation 0% -> 0.15% and K higher where anchors land (bench/results/fit.md, session 11). 10 x 64 without
# the zero-set round left stray zero-set pieces on the thin meshes (suzanne 3.3e-2, the ogre 4.6e-2).
FAST = DEFAULT.replace(samples=100_000, epochs=12, centers=30_000, quality_samples=20_000, refine_target=0.0,
                       width=64, layers=10, network_fallback=(), slope_anchors=0.0, prune=0.0)

PRESETS: dict[str, FitConfig] = {
    # The paper's settings (section 4.1): 500k samples, 10 x 128, 300 epochs, batch 1000, Muon lr 1e-4,
    # 100k centres.
    "paper": PAPER,
    "default": DEFAULT,
    "fast": FAST,
}


def preset(name: str) -> FitConfig:
    """The named preset; raise ValueError for an unknown name."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; expected one of {', '.join(PRESETS)}")
    return PRESETS[name]


# Options a user may set, by the CLI or in a fit job's JSON, with their types.
USER_OPTIONS = {
    "samples": int, "centers": int, "epochs": int, "layers": int, "width": int, "groupsort": bool,
    "network_fallback": list, "network_fallback_above": float,
    "kernel": str, "support_scale": float, "prune": float, "solver_regularisation": float, "refine_rounds": int,
    "refine_target": float, "refine_cap": float,
    "zero_set_rounds": int, "zero_set_anchors": bool, "slope_anchors": float, "coarse_levels": int, "coarse_level_ratio": float, "fine_neighbours": float, "neighbour_budget": float, "surface_weight": float, "surface_slope_weight": float, "region_box": list, "bf16": bool,
    "seed": int, "device": str, "threads": int, "preview": bool, "detail_encoding": str, "center_bits": int,
    "network_encoding": str,
}


def config_from_options(options: dict | None) -> FitConfig:
    """A validated FitConfig from ``{"preset": ..., option: value}`` (CLI flags or job JSON).

    Same rules for both: unknown names, wrong types and out-of-range values
    raise ValueError naming the option.
    """
    options = dict(options or {})
    base = preset(options.pop("preset", "default"))
    unknown = sorted(set(options) - set(USER_OPTIONS))
    if unknown:
        raise ValueError(f"unknown option(s) {', '.join(unknown)}; expected preset or {', '.join(USER_OPTIONS)}")
    changes = {}
    for name, value in options.items():
        if value is None:
            continue
        kind = USER_OPTIONS[name]
        if kind is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if name == "network_fallback":
            value = parse_network_sizes(value)
        elif kind is list:
            if not isinstance(value, (list, tuple)) or len(value) != 6 or not all(
                    isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
                raise ValueError("region_box must be 6 numbers XMIN YMIN ZMIN XMAX YMAX ZMAX")
            value = tuple(float(v) for v in value)
        elif not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
            raise ValueError(f"{name} must be of type {kind.__name__}, got {value!r}")
        changes[name] = value
    if ("width" in changes or "layers" in changes) and "network_fallback" not in changes:
        changes["network_fallback"] = ()  # a size asked for is the size trained
    return base.replace(**changes).validate()


def parse_network_sizes(value) -> tuple[tuple[int, int], ...]:
    """``["128x10", ...]`` (or ``[[128, 10], ...]``) -> ``((128, 10), ...)``; ValueError naming the option."""
    if isinstance(value, str) or not isinstance(value, (list, tuple)):
        raise ValueError(f"network_fallback must be a list of WIDTHxLAYERS sizes such as 128x10, got {value!r}")
    sizes = []
    for item in value:
        if isinstance(item, str):
            parts = item.lower().split("x")
            if len(parts) != 2 or not all(part.isdigit() for part in parts):
                raise ValueError(f"network_fallback sizes are WIDTHxLAYERS such as 128x10, got {item!r}")
            sizes.append((int(parts[0]), int(parts[1])))
        elif isinstance(item, (list, tuple)) and len(item) == 2 and all(
                isinstance(v, int) and not isinstance(v, bool) for v in item):
            sizes.append((int(item[0]), int(item[1])))
        else:
            raise ValueError(f"network_fallback sizes are WIDTHxLAYERS such as 128x10, got {item!r}")
    return tuple(sizes)
