"""Query engine: one loaded bundle answering batched queries in world units.

Numpy in, numpy out; no web framework. Inputs and outputs are in the mesh's
own ("world") coordinates: points are normalised on the way in
(``x = (X - center) / scale``), distances are scaled back on the way out
(``scale * F``), gradients and normals are unit-free.

The field is ``F = f + d``, negative inside: ``f`` is the 1-Lipschitz
network (onnxruntime), ``d`` the compactly supported detail field. The
geometric queries step only as far as a rigorous bound allows: the open ball
of radius ``a`` = the distance to the detail support (the nearest centre of
each level minus that level's sigma, the least over levels) misses it, so
``F = f`` is 1-Lipschitz there, and beyond it
``|grad F| <= Lambda = min(K, 1 + MultilevelDetail.gradient_bound)`` on the ball
the step stays in. The guarantees hold up to the float32 rounding of the
network.

Large batches are split into chunks of ``chunk_points`` rows that run on a
shared thread pool, so memory stays bounded and concurrent requests share the
configured number of cores.
"""

from __future__ import annotations

import math
import threading
import time
from concurrent.futures import Executor
from dataclasses import dataclass

import numpy as np

from .background_build import BackgroundBuild
from .bundle import ONNX_GRADIENT, ONNX_INPUT, ONNX_VALUE, Bundle
from .contact_witnesses import ContactWitnesses
from .load_limits import DeadlineExceeded, check_deadline, no_deadline, time_left
from .far_field import FAR_FIELDS, FarField
from .far_field_shortcut import FarFieldShortcut
from .nearest_point_search import CLOSEST_POINT_SEARCHES, CrossedLeafIndex, project_from_cover
from .detail import GridLookup
from .multilevel import MultilevelDetail
from .projection import NEWTON_MAX_STEP_FACTOR, NEWTON_ZONE_SIGMAS, PROJECTION_STEPS, project_to_zero_set
from .ray_march import march
from .spatial_order import morton_order
from .sweeps import sweep_segments
from .errors import InvalidInput
from .far_field_bound import FarFieldBound, build_far_field_bound
from .zero_set_cover import LEVELS as COVER_LEVELS
from .zero_set_cover import ZeroSetCover, build_cover, skip_free_leaves

# Closest point: default iteration cap and tolerance on |F| (normalised units,
# about 100x the float32 rounding of the network near unit coordinates).
DEFAULT_MAX_ITERATIONS = 64
MAX_ITERATIONS_LIMIT = 10_000
DEFAULT_TOLERANCE_NORMALISED = 1e-5

# Ray marching: steps per ray before giving up (reported as a miss).
MAX_RAY_STEPS = 2000
BISECTION_STEPS = 40
# Over-relaxed sphere tracing (Keinert et al. 2014): try steps a factor
# (fitted per ray to how fast |F| falls along it) times the certified radius;
# a step is kept only when the zero-free balls at both ends cover it,
# otherwise the ray falls back to one certified step.
RAY_OVERRELAXATION = 1.9  # the largest factor tried
RAY_RELAX_MARGIN = 0.9
# A step's slopes are bounded on a ball of at most this many times the ray's last certified radius (and |F|),
# and on the ball of |F| only where that cap binds: where the slopes bind (|F| about a support's size), the
# ball of |F| reaches centres a step never gets near, and its bound is looser. Network evaluations a ray on
# the default bundles: 6-27% fewer (ogre 26.7 -> 19.5, suzanne 23.0 -> 17.4, spot 14.0 -> 13.1), bound
# passes 2-20% fewer, second passes included (bench/results/query.md, session 16; 1.5 and 2 did a little
# less, 0.75 more passes).
RAY_BALL_GROWTH = 1.25
# Hits are searched in the model's domain: the box around the mesh bounds
# (or [-1, 1]^3 and the centres) padded by this much plus sigma, normalised.
DOMAIN_PADDING = 0.1

# Safe steps look for the local bound on balls at most this many sigmas
# beyond the support-free radius, keeping grid lookups small.
BOUND_REACH_SIGMAS = 2.0
# Where the slopes prove less than this share of |F|, zero-free balls of these shares of |F| are tried with the
# value bound of d on the ball (MultilevelDetail.ball_range), largest first; each try is one lookup pass. Sweeps
# use it between the sphere's radius and |F| (spot's default bundle: 64% -> 78% of the roomy segments
# certified, 4x the segments a second), the zero-set cover between 0 and |F|; the raycast does not: its
# over-relaxed steps already reach past the certified ball, so on the ogre it saved 15% of the evaluations
# (15.7 -> 13.4 a ray) for 19 extra passes a ray (bench/results/query.md, session 14).
VALUE_BOUND_BELOW = 0.75
VALUE_BOUND_SHARES = (0.8, 0.5)
# requests with fewer rows run in the caller's order: there the sort costs more than it saves
# (value near the surface: +7-20% time at 32-128 rows, -16% at 512, -32% at 8192; spot, 2 threads)
MIN_ORDERED_ROWS = 256
# Chunks of a query are cut no smaller than this to fill the executor's threads (each chunk pays a few
# onnxruntime calls and, in the marchers, per-step bookkeeping).
MIN_SPLIT_ROWS = 1024
# The certificates' builds (cover, contact witnesses, far field) evaluate millions of points once per model:
# their chunks follow this, not a deployment's query chunks (a few hundred rows would make a build minutes).
BUILD_CHUNK_POINTS = 16384


def build_value_only_network(network: bytes) -> bytes:
    """The network without the nodes that only feed its ``gradient`` output.

    onnxruntime runs every node of a graph whatever outputs are requested, so
    value-only queries get this pruned copy (about half the work).
    """
    import onnx  # noqa: PLC0415 - only needed at model load

    model = onnx.load_model_from_string(network)
    graph = model.graph
    if any(attribute.type in (onnx.AttributeProto.GRAPH, onnx.AttributeProto.GRAPHS)
           for node in graph.node for attribute in node.attribute):
        return network  # control flow: implicit inputs, keep the graph whole
    needed = {ONNX_VALUE}
    kept = []
    for node in reversed(graph.node):
        if needed.intersection(node.output):
            kept.append(node)
            needed.update(name for name in node.input if name)
    kept.reverse()
    value_output = [output for output in graph.output if output.name == ONNX_VALUE]
    initializers = [tensor for tensor in graph.initializer if tensor.name in needed]
    pruned = onnx.helper.make_graph(kept, graph.name + "_value", list(graph.input), value_output, initializers)
    pruned_model = onnx.helper.make_model(pruned, opset_imports=model.opset_import, ir_version=model.ir_version)
    return pruned_model.SerializeToString()


# Queries take points within this many normalised units (half the model's longest side) of its centre on
# every axis: beyond it float32, which the network computes in, cannot hold the offset to the model
# (1e6 model sizes: for a 1 cm part, 10 km), so there is no meaningful distance to give.
MAX_REACH_NORMALISED = 1e6


def check_array(values, columns: int, name: str) -> np.ndarray:
    """Validate a batch as a finite float64 ``(n, columns)`` array.

    An empty list or array is accepted as ``(0, columns)``.

    Raises
    ------
    InvalidInput
      Wrong shape, non-numeric or non-finite values.
    """
    try:
        array = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise InvalidInput(f"{name} must be an array of numbers with shape (n, {columns})") from None
    if array.size == 0 and array.ndim <= 2 and (array.ndim < 2 or array.shape[1] in (0, columns)):
        return np.zeros((0, columns))
    if array.ndim != 2 or array.shape[1] != columns:
        raise InvalidInput(f"{name} must have shape (n, {columns}), got {tuple(array.shape)}")
    if not np.isfinite(array).all():
        raise InvalidInput(f"{name} must be finite (no NaN or inf)")
    return array


def unit_directions(directions, shape: tuple) -> np.ndarray:
    """Ray directions (n, 3), checked against the origins' ``shape``, as unit vectors.

    Scaled by their largest component first, so that a direction of huge
    components has a finite length; a zero direction is refused.
    """
    directions = check_array(directions, 3, "directions")
    if directions.shape != shape:
        raise InvalidInput(f"origins and directions must have the same shape, got {shape} and {directions.shape}")
    largest = np.abs(directions).max(axis=1, initial=0.0)
    if (largest == 0.0).any():
        raise InvalidInput("directions must have non-zero length")
    directions = directions / largest[:, None]
    return directions / np.linalg.norm(directions, axis=1)[:, None]


def _positive_option(value, name: str, *, allow_none: bool = True) -> float | None:
    if value is None and allow_none:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise InvalidInput(f"{name} must be a number")
    number = float(value)
    if not (math.isfinite(number) and number > 0.0):
        raise InvalidInput(f"{name} must be a positive finite number, got {value!r}")
    return number


def _iterations_option(value) -> int:
    if value is None:
        return DEFAULT_MAX_ITERATIONS
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise InvalidInput("max_iterations must be an integer")
    if not 1 <= int(value) <= MAX_ITERATIONS_LIMIT:
        raise InvalidInput(f"max_iterations must be between 1 and {MAX_ITERATIONS_LIMIT}, got {value}")
    return int(value)


@dataclass(frozen=True)
class EngineConfig:
    """How a model runs.

    Attributes
    ----------
    onnx_threads : int
      onnxruntime intra-op threads per session (chunks already run in
      parallel on the executor, so 1 is usually best).
    chunk_points : int
      Rows per chunk of value and gradient queries. 1024 until session 28,
      when small chunks kept the 10 x 128 network's activations in cache
      (1.2-1.3x faster than 8192, session 6); with today's 6 x 64 and 10 x 64
      networks 4096 answers every value and gradient query 1.01-1.29x faster
      than 1024 on the default bundles, 8192 as fast, 16384 slower
      (bench/results/query.md, session 28).
    march_chunk_points : int
      Rows per chunk of the iterative queries (raycast, closest point,
      sweep), whose per-iteration overhead favours larger chunks.
    sphere_chunk_points : int
      Rows per chunk of clearance and collision: their certificates are
      many small array operations per chunk, which larger chunks amortise
      (session 28: at 16384 rows instead of 1024, collision 1.7-2.1x and
      clearance 1.1-1.7x faster on the default bundles).
    detail_index : str
      ``"grid"`` or ``"kdtree"`` (see ``DetailField``).
    zero_set_cover : bool
      Let raycast and clearance skip certified-free space with the model's
      :class:`ZeroSetCover` (built on their first call); off, they certify
      every step and sphere with the network (the reference behaviour).
    chunks_per_request : int
      Chunks of one query waiting on the executor at once (fair sharing:
      others' chunks interleave with a large request's).
    parallel_chunks : int
      Threads of the executor: a query of a few chunks is cut into a multiple
      of this many chunks of equal size (none under ``MIN_SPLIT_ROWS`` rows),
      so that its last chunk does not run alone (10,000 rays on 2 threads in
      chunks of 8,192 and 1,808: 1.5x slower than two of 5,000).
    cover_levels : int
      Depth of the cover, root included (finest cells: the domain's longest
      side / (16 * 2^(levels - 1))); each level costs about 4x the last to build.
    value_bound : bool
      Prove balls free with the value bound of d on the ball as well as with
      the slopes of its gradient (clearance, collision, sweeps, the cover's
      cells); off, the slopes alone (the reference bench/value_bound.py
      measures against).
    compiled_march : bool
      Run the raycast's steps as compiled loops (:mod:`.ray_march`: the
      same arithmetic, a few calls a step) where every detail lookup is
      grid-indexed; off, as numpy calls (the reference).
    projection_steps : str
      Closest point's steps near the surface (:mod:`.projection`):
      ``"secant"`` searches the Newton step's line with values alone and
      evaluates the gradient again only where the line stops lowering
      ``|F|``; ``"newton"`` evaluates value and gradient after every Newton
      step; ``"bounded"`` bounds the gradient at every step and takes the
      longer of the certified and the Newton step (the reference).
    closest_point_search : str
      Which point of F = 0 the closest point looks for
      (:mod:`.nearest_point_search`): ``"nearest"`` (the default) projects a
      query that the zero-set cover proves farther from the zero set than
      the Newton zone from the nearest point of the cover's nearest possibly
      crossed leaf (after one Newton step from the query, kept where F is a
      distance there and it lands on F = 0), then moves every answer by
      tangent steps while they land nearer; ``"descent"`` follows F's
      gradient from the query and stops where it reaches F = 0 (the
      reference; far from the surface the network's gradient does not
      point at the nearest part of it). With the cover on, the first
      ``"nearest"`` closest point of a loaded model waits for it (1.6-5.7 s
      for the session-19 bundles of beast and suzanne), so that no answer
      depends on whether it was built.
    far_field : str
      The field the value, gradient, clearance, collision and closest-point
      queries answer with (:mod:`.far_field`): ``"cover"`` (the default,
      with the cover on) raises F to the distance from the cover's possibly
      crossed leaves where that is larger, ``sign(F) max(|F|, D)``, a lower
      bound on the distance to F's zero set that is much tighter than the
      network far from the surface, once the model's far field is built
      (started by the first such query, or :meth:`warm`; not waited for:
      F until then); ``"network"``: F itself (the reference).
    far_field_shortcut : bool
      With the far field on, store the network's values at the far field's
      grid corners away from the detail support (:mod:`.far_field_shortcut`,
      built after the far field, up to 9.8 MB a model) and answer value,
      gradient and clearance without the network at points where they prove
      that the far field's distance wins: the same answers, bit for bit.
    contact_witnesses : bool
      With the cover on, find a point of negative F for each of its leaves
      (:mod:`.contact_witnesses`, built after the cover, 12 bytes a cover
      node) and answer a collision flag without evaluating F where the sphere
      holds its leaf's witness: such a sphere is not free; the same flags and
      margins.
    """

    onnx_threads: int = 1
    chunk_points: int = 4096
    march_chunk_points: int = 8192
    sphere_chunk_points: int = 16384
    detail_index: str = "grid"
    zero_set_cover: bool = True
    cover_levels: int = COVER_LEVELS
    chunks_per_request: int = 4
    parallel_chunks: int = 1
    value_bound: bool = True
    compiled_march: bool = True
    projection_steps: str = "secant"
    closest_point_search: str = "nearest"
    far_field: str = "cover"
    far_field_shortcut: bool = True
    contact_witnesses: bool = True


def chunk_bounds(n: int, rows: int, parallel: int = 1) -> list[tuple[int, int]]:
    """(start, stop) of the chunks of ``n`` rows: at most ``rows`` each, their count a multiple of ``parallel``
    where the rows allow chunks of at least ``MIN_SPLIT_ROWS``, and of equal size (to one row)."""
    count = -(-n // rows)
    if parallel > 1 and n:
        count = min(-(-count // parallel) * parallel, max(count, n // MIN_SPLIT_ROWS))
    if count == 0:
        return []
    edges = [index * n // count for index in range(count + 1)]
    return list(zip(edges[:-1], edges[1:]))


def _taylor_radius(free: np.ndarray, excess: np.ndarray, gradient_norm: np.ndarray, hessian: np.ndarray) -> np.ndarray:
    """Largest r that the Taylor bound of ``|grad d|`` proves zero-free around x.

    Along any path from x, F = f for the first ``free`` (1-Lipschitz); beyond
    it ``|grad F| <= 1 + |grad d(x)| + H s`` at a distance s past that point,
    since grad d vanishes where the supports begin (every kernel is C1 there)
    and ``|grad d(x)| = 0`` when ``free > 0``. So F changes by at most ``free +
    A u + H u^2 / 2`` within ``r = free + u`` (``A = 1 + |grad d(x)|``), and
    the radius is where that reaches ``|F(x)|``: u is the root of ``H u^2 / 2
    + A u - excess = 0``, excess = ``|F(x)| - free``. (Bounding the slope on
    the whole ball by its largest value, ``A + H r``, proves a radius up to
    1.41x smaller inside the support, and much smaller outside it.) Zero where
    H is infinite (no Taylor bound).
    """
    a = 1.0 + gradient_norm
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
        # 2 excess / (a + sqrt(a^2 + 2 H excess)): the root without cancellation (a >= 1)
        r = free + 2.0 * excess / (a + np.sqrt(a * a + 2.0 * hessian * excess))
    return np.where(np.isfinite(hessian) & np.isfinite(r), r, 0.0)


class SdfModel:
    """A loaded bundle: network sessions, detail field and the queries.

    Parameters
    ----------
    bundle : Bundle
      Validated bundle (``read_bundle``).
    executor : concurrent.futures.Executor
      Pool the chunks of every query run on (shared between models).
    config : EngineConfig
    """

    def __init__(self, bundle: Bundle, executor: Executor, config: EngineConfig = EngineConfig()):
        import onnxruntime as ort  # noqa: PLC0415 - keep the module importable without it

        self.manifest = bundle.manifest
        self.center = bundle.center
        self.scale = bundle.scale
        self.sigma = bundle.sigma
        self.lipschitz_bound = bundle.lipschitz_bound
        self.detail = MultilevelDetail(bundle.centers, bundle.weights, bundle.levels, index=config.detail_index)
        self._executor = executor
        self._chunk_points = max(1, int(config.chunk_points))
        self._march_chunk_points = max(1, int(config.march_chunk_points))
        self._sphere_chunk_points = max(1, int(config.sphere_chunk_points))
        options = ort.SessionOptions()
        options.intra_op_num_threads = max(1, int(config.onnx_threads))
        options.inter_op_num_threads = 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        providers = ["CPUExecutionProvider"]
        self._full_session = ort.InferenceSession(bundle.network, options, providers=providers)
        self._value_session = ort.InferenceSession(build_value_only_network(bundle.network), options,
                                                   providers=providers)
        self._domain_lo, self._domain_hi = self._domain_box(bundle)
        self._use_cover = bool(config.zero_set_cover)
        self._cover_levels = max(1, int(config.cover_levels))
        self._chunks_per_request = max(1, int(config.chunks_per_request))
        self._parallel_chunks = max(1, int(config.parallel_chunks))
        self._value_bound = bool(config.value_bound)
        if config.projection_steps not in PROJECTION_STEPS:
            raise ValueError(f"projection_steps must be one of {PROJECTION_STEPS}, got {config.projection_steps!r}")
        self._projection_steps = config.projection_steps
        self._compiled_march = bool(config.compiled_march) and self.detail.count > 0 and all(
            field.index == "grid" and field.count for field in self.detail.fields)
        self._grid_lookups = None  # GridLookup per detail lookup, for the compiled march, built on first use
        if config.closest_point_search not in CLOSEST_POINT_SEARCHES:
            raise ValueError(f"closest_point_search must be one of {CLOSEST_POINT_SEARCHES}, "
                             f"got {config.closest_point_search!r}")
        self._nearest_search = config.closest_point_search == "nearest"
        self._crossed_leaves = None  # (cover, CrossedLeafIndex) of the cover it was built from, on first use
        self._crossed_leaves_lock = threading.Lock()
        if config.far_field not in FAR_FIELDS:
            raise ValueError(f"far_field must be one of {FAR_FIELDS}, got {config.far_field!r}")
        self._tight_far_field = config.far_field == "cover" and self._use_cover
        # built off the request path, started by the first query that needs them (or a warm-up)
        self._cover = BackgroundBuild("zero_set_cover", self._build_cover, ZeroSetCover.describe)
        self._far_bound = BackgroundBuild("far_field_bound", self._build_far_field_bound, FarFieldBound.describe)
        self._far_field = BackgroundBuild("far_field", self._build_far_field, FarField.describe)
        self._use_shortcut = self._tight_far_field and bool(config.far_field_shortcut)
        self._shortcut = BackgroundBuild("far_field_shortcut", self._build_shortcut, FarFieldShortcut.describe)
        self._use_witnesses = self._use_cover and bool(config.contact_witnesses)
        self._witnesses = BackgroundBuild("contact_witnesses", self._build_witnesses, ContactWitnesses.describe)

    def _domain_box(self, bundle: Bundle) -> tuple[np.ndarray, np.ndarray]:
        bounds = self.manifest.get("bounds_world")
        try:
            lo = (np.asarray(bounds["min"], dtype=np.float64) - self.center) / self.scale
            hi = (np.asarray(bounds["max"], dtype=np.float64) - self.center) / self.scale
            if lo.shape != (3,) or hi.shape != (3,) or not np.isfinite([lo, hi]).all():
                raise ValueError
        except (TypeError, KeyError, ValueError):
            lo, hi = -np.ones(3), np.ones(3)
        if bundle.centers.shape[0]:
            lo = np.minimum(lo, bundle.centers.min(axis=0))
            hi = np.maximum(hi, bundle.centers.max(axis=0))
        pad = DOMAIN_PADDING + self.sigma
        return lo - pad, hi + pad

    # ---------------------------------------------------------------- field
    def _network(self, x: np.ndarray, gradient: bool):
        points = {ONNX_INPUT: np.ascontiguousarray(x, dtype=np.float32)}
        if gradient:
            value, grad = self._full_session.run([ONNX_VALUE, ONNX_GRADIENT], points)
            return value[:, 0].astype(np.float64), grad.astype(np.float64)
        (value,) = self._value_session.run([ONNX_VALUE], points)
        return value[:, 0].astype(np.float64)

    def field(self, x: np.ndarray, gradient: bool = False):
        """F (and grad F) at normalised points, in the calling thread.

        Parameters
        ----------
        x : (m, 3) float
          Normalised coordinates.
        gradient : bool

        Returns
        -------
        values : (m,) float64
          F, normalised units, negative inside.
        gradients : (m, 3) float64
          grad F (unit-free), only when ``gradient`` is true.
        """
        if x.shape[0] == 0:
            return (np.zeros(0), np.zeros((0, 3))) if gradient else np.zeros(0)
        if gradient:
            f, grad_f = self._network(x, True)
            d, grad_d = self.detail.evaluate(x, gradient=True)
            return f + d, grad_f + grad_d
        return self._network(x, False) + self.detail.evaluate(x)

    def _field_parts(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(F, f) at normalised points: the value and the network's part of it (the value bound needs both)."""
        network = self._network(x, False)
        return network + self.detail.evaluate(x), network

    def zero_free_radius(self, x: np.ndarray, abs_value: np.ndarray, parts=None, floor=None, ball=None) -> np.ndarray:
        """Radius of a ball around each point certified to hold no zero of F.

        With ``a = max(nearest-centre distance - sigma, 0)`` (support-free,
        1-Lipschitz) and ``Lambda`` bounding ``|grad F|`` on ``B(x, rho)``:
        ``|F(y)| >= |F(x)| - min(|y - x|, a) - Lambda (|y - x| - a)_+``, so
        ``s = min(a + (|F| - a) / Lambda, rho)`` is safe (``s = |F|`` when
        ``|F| <= a``). Outside the support this is the plain 1-Lipschitz step.
        With ``parts``, a ball of radius ``rho`` is also proven zero-free by
        the value bound: ``f(x) - rho + lower > 0`` where F(x) > 0 (``f(x) +
        rho + upper < 0`` where F(x) < 0), ``lower`` and ``upper`` bounding d
        on the ball; tried where the slopes prove less than ``floor +
        VALUE_BOUND_BELOW (|F| - floor)``, at ``floor + share (|F| - floor)``
        for the shares ``VALUE_BOUND_SHARES``.

        Parameters
        ----------
        x : (m, 3) float
          Normalised points.
        abs_value : (m,) float
          ``|F(x)|``, normalised units.
        parts : tuple of (m,) float, optional
          ``(F(x), f(x))``: the signed value and the network's part of it.
        floor : (m,) float, optional
          The radius below which a ball is of no use to the caller (a sweep's
          sphere radius), 0 by default: the value bound's balls lie above it.
        ball : (m,) float, optional
          A cap on the ball the slopes are bounded on (at most ``|F|`` and
          the support's reach anyway), for a caller that knows about how far
          the proof will reach: a smaller ball reaches fewer centres, so its
          bound is tighter (the raycast passes RAY_BALL_GROWTH x its last radius).

        Returns
        -------
        radius : (m,) float64
          Normalised units, ``<= |F(x)|``.
        """
        radius = np.array(abs_value, dtype=np.float64)
        if self.detail.count == 0 or x.shape[0] == 0:
            return radius
        # a lower bound on the support-free radius settles far points without a lookup
        free_lower = self.detail.support_distance_lower_bound(x)
        near = radius > free_lower
        if near.any():
            value = radius[near]
            rho = np.minimum(value, free_lower[near] + BOUND_REACH_SIGMAS * self.detail.finest_sigma)
            if ball is not None:
                rho = np.minimum(rho, ball[near])
            _, support_free, terms = self.detail.step_terms(x[near], rho)
            # inf: the ball B(x, rho) misses the support
            free = np.where(np.isfinite(support_free), support_free, rho)
            excess = np.maximum(value - free, 0.0)
            slope, gradient_norm, hessian = terms.T
            by_slope = np.minimum(free + excess / np.minimum(1.0 + slope, self.lipschitz_bound), rho)
            radius[near] = np.maximum(by_slope, np.minimum(_taylor_radius(free, excess, gradient_norm, hessian), rho))
            if parts is not None and self._value_bound:
                least = np.zeros(len(x)) if floor is None else np.asarray(floor, dtype=np.float64)
                rows = np.flatnonzero(near & (abs_value > least))
                rows = rows[radius[rows] < least[rows] + VALUE_BOUND_BELOW * (abs_value[rows] - least[rows])]
                radius[rows] = self._value_bound_radius(x[rows], abs_value[rows], parts[0][rows], parts[1][rows],
                                                        radius[rows], least[rows])
        return radius

    def _value_bound_radius(self, x: np.ndarray, abs_value: np.ndarray, value: np.ndarray, network: np.ndarray,
                            radius: np.ndarray, floor: np.ndarray) -> np.ndarray:
        """``radius`` raised to the largest ``floor + share (abs_value - floor)`` whose ball the value bound proves
        zero-free."""
        radius = radius.copy()
        rows = np.arange(len(x))
        for share in VALUE_BOUND_SHARES:
            rows = rows[floor[rows] + share * (abs_value[rows] - floor[rows]) > radius[rows]]
            if rows.size == 0:
                break
            rho = floor[rows] + share * (abs_value[rows] - floor[rows])
            lower, upper = self.detail.ball_range(x[rows], rho)
            # what the caller held back from |F| (the cover's float32 margin) is held back from f too
            held_back = np.abs(value[rows]) - abs_value[rows]
            proven = np.where(value[rows] > 0.0, network[rows] - held_back - rho + lower > 0.0,
                              network[rows] + held_back + rho + upper < 0.0)
            radius[rows[proven]] = rho[proven]
            rows = rows[~proven]
        return radius

    # -------------------------------------------------------------- helpers
    def check_reach(self, points: np.ndarray, name: str) -> np.ndarray:
        """``points`` (world), refused with a clear limit when one lies beyond MAX_REACH_NORMALISED of the model."""
        if not len(points):
            return points
        # the extremes column by column first (10x cheaper than testing every row), with room to spare for
        # rounding; the rows are tested only near or beyond the limit
        half_reach = 0.5 * MAX_REACH_NORMALISED * self.scale
        lowest = np.array([points[:, axis].min() for axis in range(3)])
        highest = np.array([points[:, axis].max() for axis in range(3)])
        if np.all(self.center - lowest <= half_reach) and np.all(highest - self.center <= half_reach):
            return points
        with np.errstate(over="ignore"):
            offset = np.abs(self._to_normalised(points))
        beyond = np.flatnonzero((offset > MAX_REACH_NORMALISED).any(axis=1))
        if beyond.size:
            limit = MAX_REACH_NORMALISED * self.scale
            raise InvalidInput(f"{name}[{beyond[0]}] lies more than {limit:.6g} world units (10^6 model sizes) from "
                               f"the model's centre on some axis; queries take points within that reach")
        return points

    def _to_normalised(self, points: np.ndarray) -> np.ndarray:
        return (points - self.center) / self.scale

    def _to_world(self, x: np.ndarray) -> np.ndarray:
        return self.center + self.scale * x

    def _map_chunks(self, function, *arrays, rows: int | None = None, locality: np.ndarray | None = None):
        """Run ``function`` on row chunks of ``arrays`` on the executor; concatenate results.

        ``function`` returns a tuple of arrays whose first axis matches the
        chunk's. At most ``chunks_per_request`` chunks of one call wait on the
        executor at a time, the next submitted as the oldest finishes, so a
        small request's chunks queue behind a few of a large one's, not behind
        all of them; the calling context's deadline (:mod:`.load_limits`) is
        checked before each submission.

        With ``locality`` ((n, 3) positions of the rows), rows run in Morton
        order of those positions and come back in the caller's order: rows
        near each other in space then read the same detail centres from cache
        (near the surface of spot: value 1.37x, gradient 1.57x, closest point
        1.38x; bench/results/query.md, session 7). Every row's answer is computed on its own,
        so the order changes no result.
        """
        order = morton_order(locality) if locality is not None and len(locality) >= MIN_ORDERED_ROWS else None
        if order is not None:
            # np.take rather than fancy indexing: the same rows, 8x faster on (n, 4) arrays
            arrays = tuple(np.take(array, order, axis=0) for array in arrays)
            parts = self._map_chunks(function, *arrays, rows=rows)
            inverse = np.empty_like(order)
            inverse[order] = np.arange(len(order))
            return tuple(np.take(part, inverse, axis=0) for part in parts)
        n = arrays[0].shape[0]
        bounds = chunk_bounds(n, rows or self._chunk_points, self._parallel_chunks)
        if not bounds:
            return function(*(array[:0] for array in arrays))
        check_deadline()

        def submit(index):
            start, stop = bounds[index]
            return self._executor.submit(function, *(array[start:stop] for array in arrays))

        waiting = {index: submit(index) for index in range(min(self._chunks_per_request, len(bounds)))}
        following = len(waiting)
        parts = []
        try:
            for index in range(len(bounds)):
                parts.append(waiting.pop(index).result())
                if following < len(bounds):
                    check_deadline()
                    waiting[following] = submit(following)
                    following += 1
        finally:
            for future in waiting.values():
                future.cancel()
        return tuple(np.concatenate([part[i] for part in parts]) for i in range(len(parts[0])))

    # -------------------------------------------------------------- queries
    def value(self, points) -> np.ndarray:
        """Signed distance estimate F.

        Parameters
        ----------
        points : (n, 3) float
          World coordinates.

        Returns
        -------
        distance : (n,) float64
          ``scale * F``, world units, negative inside.
        """
        points = self.check_reach(check_array(points, 3, "points"), "points")
        far_field = self._far_field_for_queries()

        def run(chunk):
            return (self._far_field_answer(self._to_normalised(chunk), far_field) * self.scale,)

        return self._map_chunks(run, points, locality=points)[0]

    def gradient(self, points):
        """F and its gradient.

        Parameters
        ----------
        points : (n, 3) float
          World coordinates.

        Returns
        -------
        distance : (n,) float64
          World units, negative inside.
        gradient : (n, 3) float64
          ``grad F`` (unit-free: the same in world and normalised units).
        """
        points = self.check_reach(check_array(points, 3, "points"), "points")
        far_field = self._far_field_for_queries()

        def run(chunk):
            value, grad = self._far_field_answer(self._to_normalised(chunk), far_field, gradient=True)
            return value * self.scale, grad

        return self._map_chunks(run, points, locality=points)

    def closest_point(self, points, max_iterations: int | None = None, tolerance: float | None = None):
        """Project points onto the zero set of F.

        Safe steps ``x <- x - s sign(F) grad F / |grad F|`` with ``s`` from
        :meth:`zero_free_radius` cannot jump over the surface; within
        ``NEWTON_ZONE_SIGMAS`` sigmas of it a Newton step (length
        ``|F| / |grad F|``, capped at ``NEWTON_MAX_STEP_FACTOR |F|``) is
        tried first, without the gradient bound a safe step needs, and
        continued along its line by secant steps checked with F's value
        alone (``EngineConfig.projection_steps``, :mod:`.projection`); a
        Newton step that does not reduce ``|F|`` is undone and the next
        step from that point is a safe one; a point whose ``|F|`` no longer
        halves in 16 evaluations (a quarter of ``max_iterations`` where
        that is more) stops, unconverged.

        Parameters
        ----------
        points : (n, 3) float
          World coordinates.
        max_iterations : int, optional
          Evaluations of F per point after the first, at most (default 64).
        tolerance : float, optional
          World units; a point has converged when ``|F| <= tolerance``
          (default ``1e-5 * scale``).

        Returns
        -------
        closest : (n, 3) float64
          World coordinates of the last iterate.
        distance : (n,) float64
          F at the query point, world units.
        converged : (n,) bool
          ``|F(closest)| <= tolerance``.
        """
        points = self.check_reach(check_array(points, 3, "points"), "points")
        iterations = _iterations_option(max_iterations)
        tolerance = _positive_option(tolerance, "tolerance")
        tol = DEFAULT_TOLERANCE_NORMALISED if tolerance is None else tolerance / self.scale

        cover = self._cover_for_the_search() if self._use_cover and self._nearest_search else None
        far_field = self._far_field_for_queries()

        def run(chunk):
            x0 = self._to_normalised(chunk)
            if self._nearest_search:
                far, starts = self._cover_starts(cover, x0)

                def project(at, cap=None, newton_anywhere=False):
                    return self._closest_normalised(at, iterations if cap is None else min(cap, iterations), tol,
                                                    newton_anywhere)

                x, value, converged = project_from_cover(project, self.field, tol, x0, far, starts)
            else:
                x, value, converged, _ = self._closest_normalised(x0, iterations, tol)
            if far_field is not None:
                value = far_field.tighten(x0, value)
            return self._to_world(x), value * self.scale, converged

        return self._map_chunks(run, points, rows=self._march_chunk_points, locality=points)

    def _cover_for_the_search(self) -> ZeroSetCover | None:
        """The cover, waited for up to the request's deadline; None where its build failed.

        Waited for, unlike the raycast's and clearance's (which answer the
        same with or without it): the start decides which point of F = 0 a
        far query reaches, so every answer is the one after the build. Past
        the deadline the request is answered 503 (``DeadlineExceeded``) like
        any other; a build that failed (logged, not retried) leaves every
        query starting where it is, as ``"descent"`` does.
        """
        try:
            cover = self._cover.get(wait=True, timeout=time_left())
        except Exception:  # noqa: BLE001 - logged by the build, reported by describe(); the reference path answers
            return None
        if cover is None:
            raise DeadlineExceeded("the model's zero-set cover, which the closest point's nearest-point search "
                                   "starts from, was still being built at the server's deadline "
                                   "(LIPSDF_REQUEST_DEADLINE_S); retry later, or warm the model first")
        return cover

    def _cover_starts(self, cover: ZeroSetCover | None, x0: np.ndarray):
        """(far, starts): which queries start from the cover, and every projection's start (normalised)."""
        far = np.zeros(len(x0), dtype=bool)
        if cover is None or len(x0) == 0:
            return far, x0
        leaves = cover.locate(x0)
        far = leaves.free & (leaves.bound > NEWTON_ZONE_SIGMAS * self.detail.finest_sigma)
        if not far.any():
            return far, x0
        with self._crossed_leaves_lock:  # the first request's chunks arrive together: build the index once
            built = self._crossed_leaves
            if built is None or built[0] is not cover:
                built = self._crossed_leaves = (cover, CrossedLeafIndex(cover))
        starts = x0.copy()
        starts[far] = built[1].nearest_points(x0[far])
        return far, starts

    def _closest_normalised(self, x0: np.ndarray, iterations: int, tol: float, newton_anywhere: bool = False):
        zone = np.inf if newton_anywhere else NEWTON_ZONE_SIGMAS * self.detail.finest_sigma
        return project_to_zero_set(self.field, self.zero_free_radius, zone, x0, iterations, tol,
                                   steps=self._projection_steps)

    def raycast(self, origins, directions, max_distance: float | None = None, tolerance: float | None = None):
        """First crossing of F's zero set along each ray.

        Sphere tracing with steps from :meth:`zero_free_radius`, so a step
        never passes a zero: a reported ``t`` is never beyond the first
        crossing. A hit is reported where ``|F| <= tolerance``; a sign change
        (float rounding) is bracketed and bisected, keeping the near end. The
        search stops at ``max_distance`` and where the ray leaves the model's
        domain box (the mesh bounds padded by 0.1 normalised units plus
        sigma).

        Parameters
        ----------
        origins : (n, 3) float
          World coordinates.
        directions : (n, 3) float
          Any non-zero length; normalised here.
        max_distance : float, optional
          World units along the normalised direction (default: unbounded).
        tolerance : float, optional
          World units on ``|F|`` at the hit (default ``1e-5 * scale``).

        Returns
        -------
        hit : (n,) bool
        t : (n,) float64
          World distance from the origin to the hit; NaN for misses.
        points : (n, 3) float64
          Hit points, world; NaN rows for misses.
        normals : (n, 3) float64
          Unit ``grad F`` at the hit; NaN rows for misses.
        """
        origins = self.check_reach(check_array(origins, 3, "origins"), "origins")
        units = unit_directions(directions, origins.shape)
        max_distance = _positive_option(max_distance, "max_distance")
        tolerance = _positive_option(tolerance, "tolerance")
        t_max = math.inf if max_distance is None else max_distance / self.scale
        tol = DEFAULT_TOLERANCE_NORMALISED if tolerance is None else tolerance / self.scale
        cover = self.zero_set_cover(wait=False) if self._use_cover else None

        def run(o, u):
            hit, t, x = self._raycast_normalised(self._to_normalised(o), u, t_max, tol, cover)
            normals = np.full((len(o), 3), np.nan)
            points = np.full((len(o), 3), np.nan)
            if hit.any():
                _, grad = self.field(x[hit], gradient=True)
                norm = np.linalg.norm(grad, axis=1, keepdims=True)
                normals[hit] = grad / np.where(norm > 0.0, norm, 1.0)
                points[hit] = self._to_world(x[hit])
            return hit, np.where(hit, t * self.scale, np.nan), points, normals

        return self._map_chunks(run, origins, units, rows=self._march_chunk_points)

    def _ray_domain(self, o: np.ndarray, u: np.ndarray, t_max: float):
        """Per ray, the parameter interval [t_enter, t_exit] inside the domain box (t_enter > t_exit: none)."""
        # a subnormal direction component overflows to inf like a zero one divides to it: both mean "never crosses"
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            inverse = 1.0 / u
            t_lo = (self._domain_lo - o) * inverse
            t_hi = (self._domain_hi - o) * inverse
        near = np.where(np.isnan(t_lo), -np.inf, np.minimum(t_lo, t_hi))
        far = np.where(np.isnan(t_hi), np.inf, np.maximum(t_lo, t_hi))
        # Axis-parallel rays outside a slab produce +-inf of the same sign: never inside.
        t_enter = np.maximum(near.max(axis=1), 0.0)
        t_exit = np.minimum(far.min(axis=1), t_max)
        return t_enter, t_exit

    def zero_set_cover(self, wait: bool = True) -> ZeroSetCover | None:
        """The model's :class:`ZeroSetCover`, built once per loaded model (on the executor, from its own thread).

        With ``wait=False`` (what the queries pass) the call starts the build
        if need be and returns None until it is ready: queries run without
        the cover meanwhile (the same answers, the reference path) instead of
        queueing behind a build that under load can take minutes.
        """
        return self._cover.get(wait=wait)

    def _field_values(self, x: np.ndarray) -> np.ndarray:
        """F at normalised points (m, 3), on the executor: what the cover and the contact witnesses evaluate."""
        return self._map_chunks(lambda chunk: (self.field(chunk),), x, rows=BUILD_CHUNK_POINTS)[0]

    def _build_cover(self) -> ZeroSetCover:
        def chunk_radius(chunk, abs_value, value):
            # F is the cover's own value at the cell centres; only the network's part is evaluated again
            return (self.zero_free_radius(chunk, abs_value, (value, self._network(chunk, False))),)

        def radius(x, abs_value, value):
            return self._map_chunks(chunk_radius, x, abs_value, value, rows=BUILD_CHUNK_POINTS)[0]

        with no_deadline():  # shared by every later query: not cut short by one query's deadline
            return build_cover(self._domain_lo, self._domain_hi, self._field_values, radius, levels=self._cover_levels)

    def warm(self, timeout: float | None = 0.0) -> dict:
        """Start building the cover (if the engine uses it) and the far-field bound; wait up to ``timeout`` s.

        Returns
        -------
        states : dict
          ``{"zero_set_cover": {...}, "far_field_bound": {...}, "far_field": {...}}`` as :meth:`certificates`.
        """
        builds = ([self._cover] if self._use_cover else []) + [self._far_bound]
        builds += [self._far_field] if self._tight_far_field else []
        builds += [self._shortcut] if self._use_shortcut else []
        builds += [self._witnesses] if self._use_witnesses else []
        for build in builds:
            build.start()
        deadline = None if timeout is None else time.monotonic() + max(0.0, timeout)
        for build in builds:
            build.wait(None if deadline is None else max(0.0, deadline - time.monotonic()))
        return self.certificates()

    def certificates(self) -> dict:
        """State of the per-model certificates: ``{name: {"state": "not started" | "building" | "ready" | "failed", ...}}``.

        A ready one also says its build time in seconds and its size; the cover is
        ``"disabled"`` when the engine is configured without it.
        """
        cover = self._cover.describe() if self._use_cover else {"state": "disabled"}
        far_field = self._far_field.describe() if self._tight_far_field else {"state": "disabled"}
        shortcut = self._shortcut.describe() if self._use_shortcut else {"state": "disabled"}
        witnesses = self._witnesses.describe() if self._use_witnesses else {"state": "disabled"}
        return {"zero_set_cover": cover, "far_field_bound": self._far_bound.describe(), "far_field": far_field,
                "far_field_shortcut": shortcut, "contact_witnesses": witnesses}

    @property
    def domain_box(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi), (3,) float64 each, normalised: the box outside which F is the network alone and no hit lies."""
        return self._domain_lo.copy(), self._domain_hi.copy()

    def far_field_bound(self, wait: bool = True) -> FarFieldBound | None:
        """The model's :class:`FarFieldBound`, built once per loaded model; ``wait`` as in :meth:`zero_set_cover`."""
        return self._far_bound.get(wait=wait)

    def _network_values(self, x: np.ndarray) -> np.ndarray:
        """The network f alone at normalised points (m, 3), on the executor: what the far-field builds evaluate."""
        return self._map_chunks(lambda chunk: (self._network(chunk, False),), x, rows=BUILD_CHUNK_POINTS)[0]

    def _build_far_field(self) -> FarField:
        with no_deadline():
            return FarField(self._cover.get(wait=True), self._far_bound.get(wait=True), self._network_values)

    def _far_field_for_queries(self) -> FarField | None:
        """The tightened far field once built (its build started here if need be); None until then, or when off.

        Not waited for: under load a model's certificates take seconds to
        build, and a model replaced while clients query it would hold every
        value query that long. Until it is ready the queries answer F, which
        is as safe (a lower bound on the distance wherever G is) and looser
        far from the surface; ``warm`` makes the answers final.
        """
        if not self._tight_far_field:
            return None
        return self._far_field.get(wait=False)

    def _build_shortcut(self) -> FarFieldShortcut:
        with no_deadline():
            return FarFieldShortcut(self._far_field.get(wait=True), self.detail.support_distance_lower_bound,
                                    self._network_values)

    def contact_witnesses(self, wait: bool = True) -> ContactWitnesses | None:
        """The model's :class:`ContactWitnesses` (built once, after the cover); None when the engine runs without them."""
        if not self._use_witnesses:
            return None
        return self._witnesses.get(wait=wait)

    def _build_witnesses(self) -> ContactWitnesses:
        with no_deadline():
            return ContactWitnesses(self._cover.get(wait=True), self._field_values)

    def _witnesses_for_queries(self, cover: ZeroSetCover | None) -> ContactWitnesses | None:
        """The contact witnesses once built, for queries that have the cover; None until then (not waited for)."""
        if cover is None or not self._use_witnesses:
            return None
        return self._witnesses.get(wait=False)

    def _shortcut_for_queries(self, far_field: FarField | None) -> FarFieldShortcut | None:
        """The far-field shortcut once built, for queries that have the far field; None until then (not waited for)."""
        if far_field is None or not self._use_shortcut:
            return None
        return self._shortcut.get(wait=False)

    def _far_field_answer(self, x: np.ndarray, far_field: FarField | None, gradient: bool = False):
        """G (and grad G) at normalised points: F raised by the far field, without the network where the shortcut settles.

        Parameters
        ----------
        x : (m, 3) float
        far_field : FarField or None
          None: F itself.
        gradient : bool

        Returns
        -------
        value : (m,) float64
          Normalised units, negative inside.
        gradient : (m, 3) float64
          Only with ``gradient``.
        """
        if far_field is None:
            return self.field(x, gradient=gradient)
        distance, slope = far_field.distance(x, gradient)
        shortcut = self._shortcut_for_queries(far_field)
        sign = shortcut.settle(x, distance) if shortcut is not None else np.zeros(len(x), dtype=np.int8)
        rest = np.flatnonzero(sign == 0)
        value = sign * distance
        found = (distance[rest], None if slope is None else slope[rest])
        if not gradient:
            value[rest] = far_field.tighten(x[rest], self.field(x[rest]), found=found)
            return value
        grad = sign[:, None] * slope
        rest_value, rest_gradient = self.field(x[rest], gradient=True)
        value[rest], grad[rest] = far_field.tighten(x[rest], rest_value, rest_gradient, found=found)
        return value, grad

    def _build_far_field_bound(self) -> FarFieldBound:
        with no_deadline():
            return build_far_field_bound(self._domain_lo, self._domain_hi, self._network_values, MAX_REACH_NORMALISED)

    def _raycast_normalised(self, o: np.ndarray, u: np.ndarray, t_max: float, tol: float,
                            cover: ZeroSetCover | None = None):
        """March each ray from its domain entry; (hit, t, point), normalised.

        Invariant: the segment from the entry to ``t`` holds no zero of F.
        A candidate ``t + omega * radius`` is accepted when the zero-free balls
        around ``t`` and around the candidate overlap (so they cover the
        segment) and F keeps its sign; a plain step (``omega = 1``) lies in the
        first ball and is always safe. With a ``cover``, rays cross its
        certified-free leaves from the domain entry without evaluating F
        (:func:`.zero_set_cover.skip_free_leaves`); only there: skipping again
        after every step cost more leaf lookups than it saved evaluations (on
        spot's default bundle, same process: 4.1-4.8k rays/s at entry only,
        3.4-3.9k after every step, 3.8-4.1k without the cover; session 7).
        """
        n = len(o)
        t, t_exit = self._ray_domain(o, u, t_max)
        if cover is not None:
            skip_free_leaves(cover, o, u, t, t_exit, np.arange(n))
        hit = np.zeros(n, dtype=bool)
        active = t <= t_exit
        value = np.full(n, np.nan)
        radius = np.zeros(n)
        relax = np.full(n, RAY_OVERRELAXATION)
        start_sign = np.zeros(n)
        idx = np.flatnonzero(active)
        if idx.size:
            x = o[idx] + t[idx, None] * u[idx]
            value[idx] = self.field(x)
            radius[idx] = self.zero_free_radius(x, np.abs(value[idx]))
            start_sign[idx] = np.sign(value[idx])
            close = np.abs(value[idx]) <= tol
            hit[idx[close]] = True
            active[idx[close]] = False
        if self._compiled_march:
            state = dict(value=value, radius=radius, relax=relax, start_sign=start_sign, hit=hit, active=active)
            march(np.ascontiguousarray(o, dtype=np.float64), np.ascontiguousarray(u, dtype=np.float64), t, t_exit,
                  state, network=lambda x: self._network(x, False), lookups=self._lookups(),
                  lipschitz_bound=self.lipschitz_bound, reach=BOUND_REACH_SIGMAS * self.detail.finest_sigma,
                  tol=tol, max_steps=MAX_RAY_STEPS, relax_max=RAY_OVERRELAXATION, relax_margin=RAY_RELAX_MARGIN,
                  ball_growth=RAY_BALL_GROWTH,
                  ordered_rows=MIN_ORDERED_ROWS, bisect=self._bisect_crossing)
            with np.errstate(invalid="ignore"):
                return hit, t, o + t[:, None] * u
        for _ in range(MAX_RAY_STEPS):
            idx = np.flatnonzero(active)
            if idx.size == 0:
                break
            room = t_exit[idx] - t[idx]
            leaves = radius[idx] > room  # the certified ball reaches past the exit: nothing before it
            active[idx[leaves]] = False
            idx, room = idx[~leaves], room[~leaves]
            if idx.size == 0:
                break
            length = np.minimum(relax[idx] * radius[idx], room)
            candidate = t[idx] + length
            x = o[idx] + candidate[:, None] * u[idx]
            if len(idx) >= MIN_ORDERED_ROWS:
                # rays drift apart as they march: taken in Morton order of where they are now, their lookups
                # share centres in cache (bench/results/query.md, session 13)
                order = morton_order(x)
                idx, length, candidate, x = idx[order], length[order], candidate[order], x[order]
            new_value = self.field(x)
            ball = RAY_BALL_GROWTH * radius[idx]
            new_radius = self.zero_free_radius(x, np.abs(new_value), ball=ball)
            # where the small ball capped the proof, the ball of |F| may prove more
            capped = (new_radius >= ball) & (ball < np.abs(new_value))
            if capped.any():
                new_radius[capped] = np.maximum(new_radius[capped],
                                                self.zero_free_radius(x[capped], np.abs(new_value[capped])))
            same = np.sign(new_value) == start_sign[idx]
            certified = (length <= radius[idx]) | (radius[idx] + new_radius >= length)
            accept = certified & same
            crossed = (length <= radius[idx]) & ~same  # a certified step that rounding carried across
            # the next factor from the observed rate at which |F| falls along the ray:
            # with radii r and r' at both ends, a step omega r stays covered while
            # omega <= 2 / (1 + rate r / |F|) (Keinert et al.), kept with a margin
            with np.errstate(divide="ignore", invalid="ignore"):
                rate = (np.abs(value[idx]) - np.abs(new_value)) / length
                fitted = RAY_RELAX_MARGIN * 2.0 / (1.0 + np.maximum(rate, 0.0) * new_radius / np.abs(new_value))
            fitted = np.clip(np.where(np.isfinite(fitted), fitted, 1.0), 1.0, RAY_OVERRELAXATION)
            relax[idx] = np.where(accept | crossed, fitted, 1.0)
            if crossed.any():
                rays = idx[crossed]
                t[rays] = self._bisect_crossing(o[rays], u[rays], t[rays], candidate[crossed], start_sign[rays])
                hit[rays] = True
                active[rays] = False
            rays = idx[accept]
            t[rays] = candidate[accept]
            value[rays] = new_value[accept]
            radius[rays] = new_radius[accept]
            landed = np.abs(new_value[accept]) <= tol
            hit[rays[landed]] = True
            active[rays[landed]] = False
        with np.errstate(invalid="ignore"):  # a miss may end at t = inf: its point (inf * 0 = NaN) is not used
            return hit, t, o + t[:, None] * u

    def _lookups(self) -> list[GridLookup]:
        if self._grid_lookups is None:  # a race builds two equal lists; either is kept
            self._grid_lookups = [GridLookup(field) for field in self.detail.fields]
        return self._grid_lookups

    def _bisect_crossing(self, o, u, t_near, t_far, start_sign):
        """Shrink brackets [t_near, t_far] around a sign change; return the near end (never beyond it)."""
        for _ in range(BISECTION_STEPS):
            middle = 0.5 * (t_near + t_far)
            same = np.sign(self.field(o + middle[:, None] * u)) == start_sign
            t_near = np.where(same, middle, t_near)
            t_far = np.where(same, t_far, middle)
        return t_near

    def clearance(self, spheres):
        """Signed clearance of spheres and a certificate that they are free.

        Parameters
        ----------
        spheres : (n, 4) float
          Centre (world) and radius (world units, >= 0).

        Returns
        -------
        clearance : (n,) float64
          ``scale * F(centre) - radius``, world units (negative: the sphere
          reaches into the model, by this estimate).
        certified_free : (n,) bool
          True only if F > 0 on the whole closed sphere, proven by the
          zero-set cover (the centre lies in a certified-free leaf of positive
          sign whose distance bound exceeds the radius) or with
          ``F(c) > min(r, a) + Lambda (r - a)_+`` (``a``: support-free radius,
          ``Lambda``: bound on ``|grad F|`` on the ball). The cover can prove
          a sphere free where ``F(c) <= r``: F underestimates the distance.
        """
        spheres = self._check_spheres(spheres)
        far_field = self._far_field_for_queries()
        cover = self.zero_set_cover(wait=False) if self._use_cover else None

        def run(chunk):
            c = self._to_normalised(chunk[:, :3])
            radius = chunk[:, 3] / self.scale
            if far_field is None:
                value, network = self._field_parts(c)
                return value * self.scale - chunk[:, 3], self._certify_free(c, radius, value, network, cover)
            distance, _ = far_field.distance(c, gradient=False)
            shortcut = self._shortcut_for_queries(far_field)
            sign = shortcut.settle(c, distance) if shortcut is not None else np.zeros(len(c), dtype=np.int8)
            value = sign * distance
            free = np.zeros(len(c), dtype=bool)
            settled = np.flatnonzero(sign != 0)
            if settled.size:
                # |F| < D there, and F's own proofs prove balls within |F|: the far field's proof and the
                # cover's are the ones that can succeed
                free[settled] = (sign[settled] > 0) & (distance[settled] > radius[settled])
                unproven = settled[~free[settled]]
                free[unproven] = self._certify_by_cover(c[unproven], radius[unproven], cover)[0]
            rest = np.flatnonzero(sign == 0)
            if rest.size:
                rest_value, network = self._field_parts(c[rest])
                free[rest] = self._certify_free(c[rest], radius[rest], rest_value, network, cover)
                # the closed ball misses every box that may hold a zero: F keeps the sign of its centre there
                free[rest] |= (rest_value > 0.0) & (distance[rest] > radius[rest])
                value[rest] = far_field.tighten(c[rest], rest_value, found=(distance[rest], None))
            return value * self.scale - chunk[:, 3], free

        return self._map_chunks(run, spheres, rows=self._sphere_chunk_points, locality=spheres[:, :3])

    def collision(self, spheres):
        """Certified collision flags of spheres, without the exact clearance (for planners).

        A sphere whose centre lies in a certified-free leaf of positive sign of
        the zero-set cover, farther from the zero set than its radius, is
        settled from the cover alone, without evaluating F, and so is one that
        holds its leaf's contact witness (a point of negative F: not free,
        :mod:`.contact_witnesses`); the others are certified as in
        :meth:`clearance`, so the flags are :meth:`clearance`'s.

        Parameters
        ----------
        spheres : (n, 4) float
          Centre (world) and radius (world units, >= 0).

        Returns
        -------
        certified_free : (n,) bool
          True only if F > 0 on the whole closed sphere.
        margin : (n,) float64
          World units, >= 0: a certified lower bound on the distance from the
          sphere to the zero set of F where ``certified_free`` (it may be 0
          there, when the proof leaves no room to spare), 0 elsewhere.
        """
        spheres = self._check_spheres(spheres)
        far_field = self._far_field_for_queries()
        cover = self.zero_set_cover(wait=False) if self._use_cover else None
        witnesses = self._witnesses_for_queries(cover)

        def run(chunk):
            c = self._to_normalised(chunk[:, :3])
            radius = chunk[:, 3] / self.scale
            free = np.zeros(len(c), dtype=bool)
            margin = np.zeros(len(c))
            undecided = np.ones(len(c), dtype=bool)
            distance = None
            if cover is not None:
                leaves = cover.locate(c)
                settled = leaves.free & (leaves.sign > 0.0) & (leaves.bound > radius)
                free[settled] = True
                margin[settled] = leaves.bound[settled] - radius[settled]
                # a centre in a free leaf of negative sign is inside the model: no sphere there is free
                undecided = ~settled & ~(leaves.free & (leaves.sign < 0.0))
                if witnesses is not None:
                    # nor is a sphere that holds a point of negative F
                    undecided &= ~witnesses.hold(c, radius, leaves.node)
                if far_field is not None:
                    # clearance's other proof: the ball misses every box that may hold a zero
                    distance = np.zeros(len(c))
                    distance[undecided] = far_field.distance(c[undecided], gradient=False)[0]
                    by_distance = undecided & leaves.free & (distance > radius)
                    free[by_distance] = True
                    margin[by_distance] = distance[by_distance] - radius[by_distance]
                    undecided &= ~by_distance
            rest = np.flatnonzero(undecided)
            if rest.size:
                value, network = self._field_parts(c[rest])
                free[rest], margin[rest] = self._certify_free(c[rest], radius[rest], value, network, None,
                                                              with_margin=True)
                if far_field is not None:
                    rest_distance = far_field.distance(c[rest], gradient=False)[0] if distance is None else distance[rest]
                    by_distance = (value > 0.0) & (rest_distance > radius[rest])
                    margin[rest[by_distance]] = np.maximum(margin[rest[by_distance]],
                                                           rest_distance[by_distance] - radius[rest[by_distance]])
                    free[rest[by_distance]] = True
            return free, margin * self.scale

        return self._map_chunks(run, spheres, rows=self._sphere_chunk_points, locality=spheres[:, :3])

    def sweep(self, segments):
        """Spheres moving along straight segments: certified free over the whole motion, or where they may touch.

        Parameters
        ----------
        segments : (n, 7) float
          Start (world), end (world) and radius (world units, >= 0) per row.

        Returns
        -------
        certified_free : (n,) bool
          True only if no sphere centred anywhere on the closed segment
          touches the zero set of F or lies inside (see :mod:`.sweeps`).
        t_contact : (n,) float64
          For the others, the first parameter in [0, 1] (0 at the start) from
          which the sphere may touch; NaN where free.
        clearance : (n,) float64
          Where free, a certified lower bound on the smallest distance from the
          moving sphere to the surface (world units, >= 0); NaN elsewhere.
        """
        segments = self._check_spheres(segments, 7, "segments")
        cover = self.zero_set_cover(wait=False) if self._use_cover else None

        def run(chunk):
            free, contact, clearance = sweep_segments(
                self._to_normalised(chunk[:, :3]), self._to_normalised(chunk[:, 3:6]), chunk[:, 6] / self.scale,
                lambda p, r: self._positive_free_radius(p, r, cover))
            return free, contact, clearance * self.scale

        return self._map_chunks(run, segments, rows=self._march_chunk_points, locality=segments[:, :3])

    def _positive_free_radius(self, x: np.ndarray, sphere: np.ndarray, cover: ZeroSetCover | None) -> np.ndarray:
        """Radius of a ball around each point on which F > 0 is proven; 0 where F(x) <= 0 (normalised).

        A point in a positive free leaf of the cover whose bound leaves the
        sphere there a gap of at least its own radius takes the bound without
        evaluating F; a leaf of negative sign proves the point inside (0).
        """
        radius = np.zeros(len(x))
        undecided = np.ones(len(x), dtype=bool)
        if cover is not None and len(x):
            leaves = cover.locate(x)
            roomy = leaves.free & (leaves.sign > 0.0) & (leaves.bound >= 2.0 * sphere)
            radius[roomy] = leaves.bound[roomy]
            undecided = ~roomy & ~(leaves.free & (leaves.sign < 0.0))
        rows = np.flatnonzero(undecided)
        if rows.size:
            value, network = self._field_parts(x[rows])
            outside = value > 0.0
            radius[rows[outside]] = self.zero_free_radius(x[rows[outside]], value[outside],
                                                          (value[outside], network[outside]), sphere[rows[outside]])
        return radius

    def _check_spheres(self, rows, columns: int = 4, name: str = "spheres") -> np.ndarray:
        """(n, columns) rows of centres (3 columns each, world) then a radius: checked shape, reach and radii."""
        rows = check_array(rows, columns, name)
        for start in range(0, columns - 1, 3):
            self.check_reach(rows[:, start:start + 3], name)
        if (rows[:, -1] < 0.0).any():
            raise InvalidInput("sphere radii must be non-negative")
        return rows

    def _certify_free(self, c: np.ndarray, radius: np.ndarray, value: np.ndarray, network: np.ndarray,
                      cover: ZeroSetCover | None, with_margin: bool = False):
        """Which spheres ``B(c, radius)`` (normalised) are proven to hold only F > 0.

        ``value = F(c)`` and ``network = f(c)``. Proven by ``F(c) > min(r, a) +
        Lambda (r - a)_+``; for the spheres that fails on, by the value bound
        ``m = f(c) - r + lower > 0`` (f is 1-Lipschitz, ``lower`` bounds d on
        the ball: :meth:`MultilevelDetail.ball_range`), which sees through
        oscillating weights where the slopes do not; then by the cover (the
        centre in a positive free leaf whose bound exceeds the radius).
        With ``with_margin``, also return a certified lower bound on the gap
        between each free sphere and the zero set from the same proof (0 where
        not free): ``bound - r`` from the cover; ``min(F(c), a) - r`` where the
        sphere stays out of the support (``B(c, min(F(c), a))`` holds no zero);
        ``m / K`` from the value bound (F >= m on the ball, ``|grad F| <= K``);
        0 where the proof used the support's bound for this radius only.
        """
        free = np.zeros(len(c), dtype=bool)
        margin = np.zeros(len(c))
        idx = np.flatnonzero(value > radius)
        if idx.size:
            free[idx] = True
            # the support's distance matters up to the radius (the proof) and a little beyond (the margin):
            # a lookup within that reach, not a nearest-neighbour search from afar; per sphere, so that an
            # answer does not depend on the spheres it was sent with
            reach = radius[idx] + BOUND_REACH_SIGMAS * self.detail.finest_sigma
            support_free = (self.detail.support_distance(c[idx], reach) if self.detail.count
                            else np.full(idx.size, np.inf))
            margin[idx] = np.maximum(np.minimum(value[idx], support_free) - radius[idx], 0.0)
            reaches_support = radius[idx] > support_free
            if reaches_support.any():
                near = idx[reaches_support]
                a = support_free[reaches_support]
                bound = np.minimum(1.0 + self.detail.gradient_bound(c[near], radius[near]), self.lipschitz_bound)
                free[near] = value[near] > a + bound * (radius[near] - a)
                margin[near] = 0.0
                left = near[~free[near]]
                if self._value_bound and left.size:
                    lower, _ = self.detail.ball_range(c[left], radius[left])
                    least = network[left] - radius[left] + lower
                    proven = least > 0.0
                    free[left[proven]] = True
                    margin[left[proven]] = least[proven] / self.lipschitz_bound
        # the cover last, for the spheres F's own proof left (where F underestimates the distance): looking
        # every sphere up first cost more than the proofs it spared (bench/results/query.md, session 13)
        rest = np.flatnonzero(~free)
        free[rest], margin[rest] = self._certify_by_cover(c[rest], radius[rest], cover)
        return (free, margin) if with_margin else free

    @staticmethod
    def _certify_by_cover(c: np.ndarray, radius: np.ndarray, cover: ZeroSetCover | None):
        """(free, margin) of spheres from the cover alone: the centre in a positive free leaf whose bound exceeds the radius."""
        free = np.zeros(len(c), dtype=bool)
        margin = np.zeros(len(c))
        if cover is not None and len(c):
            leaves = cover.locate(c)
            free = leaves.free & (leaves.sign > 0.0) & (leaves.bound > radius)
            margin[free] = leaves.bound[free] - radius[free]
        return free, margin
