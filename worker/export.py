"""ONNX export of the network with explicit value and gradient outputs.

The graph is written op by op with ``onnx.helper`` from the trained weights,
not traced from autograd. Per SLL layer, with the normaliser t baked in
(``t > 0`` so ``relu(a) * t = relu(t * a)``)::

    A = diag(t) W,  a = t * b,  B = 2 W
    forward:   h = relu(z A^T + a);          z <- z - h B
    backward:  g <- g - ((g A^T) * [h > 0]) B

Each ``z - h B`` is one Gemm that accumulates into z. Three products shrink
without changing the function: the first layer meets only the 3 real input
columns (the padding is zero), the last layer's ``- h B`` is folded into the
linear head (``- h (B head)``, a matrix-vector product), and the backward
sweep's last step computes only the 3 gradient columns it outputs. For 6 x 64
that is 10 full products a value instead of 12 and 20 a gradient instead of
23 (bench/results/query.md, session 8).

Each W is stored once (with t); A and -B are graph nodes over initializers only,
folded into constants by onnxruntime when a session loads the graph, so the
file holds about 4 bytes per parameter and runs as fast as with A and B stored.
With ``weights="float16"`` each W is stored in float16 (2 bytes a parameter)
behind a Cast to float32, folded the same way: the graph computes in float32
with exactly the rounded weights, which the network must already hold
(:meth:`LipschitzSDF.round_weights_to_float16`).

GroupSort2 between layers sorts channel pairs forward and routes each pair's
gradient back through the same permutation. The output layer is a unit
vector, so |gradient| <= 1 everywhere.

Input ``points`` (n, 3) float32, normalised; outputs ``value`` (n, 1) and
``gradient`` (n, 3), float32.
"""

from __future__ import annotations

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from lipsdf.service.core.bundle import ONNX_GRADIENT, ONNX_INPUT, ONNX_VALUE

OPSET = 17
IR_VERSION = 8  # readable by onnxruntime >= 1.10


class ExportError(RuntimeError):
    """The exported graph disagrees with the torch model or breaks the Lipschitz bound."""


class _Graph:
    def __init__(self) -> None:
        self.nodes: list[onnx.NodeProto] = []
        self.initializers: list[onnx.TensorProto] = []
        self._count = 0

    def name(self, stem: str) -> str:
        self._count += 1
        return f"{stem}_{self._count}"

    def const(self, stem: str, array: np.ndarray) -> str:
        name = self.name(stem)
        self.initializers.append(numpy_helper.from_array(np.asarray(array), name))
        return name

    def op(self, op_type: str, inputs: list[str], stem: str | None = None, outputs: int = 1, **attrs) -> list[str]:
        names = [self.name(stem or op_type.lower()) for _ in range(outputs)]
        self.nodes.append(helper.make_node(op_type, inputs, names, **attrs))
        return names

    def op1(self, op_type: str, inputs: list[str], stem: str | None = None, **attrs) -> str:
        return self.op(op_type, inputs, stem, **attrs)[0]


def _groupsort_forward(graph: _Graph, z: str, half: int) -> tuple[str, str]:
    pairs = graph.op1("Reshape", [z, graph.const("pair_shape", np.array([-1, half, 2], dtype=np.int64))])
    first, second = graph.op("Split", [pairs, graph.const("split", np.array([1, 1], dtype=np.int64))], outputs=2, axis=2)
    in_order = graph.op1("LessOrEqual", [first, second], "in_order")
    low = graph.op1("Min", [first, second])
    high = graph.op1("Max", [first, second])
    sorted_pairs = graph.op1("Concat", [low, high], axis=2)
    flat = graph.op1("Reshape", [sorted_pairs, graph.const("flat_shape", np.array([-1, 2 * half], dtype=np.int64))])
    return flat, in_order


def _groupsort_backward(graph: _Graph, grad: str, in_order: str, half: int) -> str:
    pairs = graph.op1("Reshape", [grad, graph.const("pair_shape", np.array([-1, half, 2], dtype=np.int64))])
    low, high = graph.op("Split", [pairs, graph.const("split", np.array([1, 1], dtype=np.int64))], outputs=2, axis=2)
    first = graph.op1("Where", [in_order, low, high])
    second = graph.op1("Where", [in_order, high, low])
    joined = graph.op1("Concat", [first, second], axis=2)
    return graph.op1("Reshape", [joined, graph.const("flat_shape", np.array([-1, 2 * half], dtype=np.int64))])


def _first_columns(graph: _Graph, tensor: str, count: int) -> str:
    """``tensor[:, :count]`` (a graph node; over a constant, folded when a session loads the graph)."""
    starts = graph.const("starts", np.array([0], dtype=np.int64))
    ends = graph.const("ends", np.array([count], dtype=np.int64))
    axes = graph.const("axes", np.array([1], dtype=np.int64))
    return graph.op1("Slice", [tensor, starts, ends, axes])


WEIGHT_STORAGE = ("float32", "float16")


def build_onnx(arrays: dict, weights: str = "float32") -> bytes:
    """Serialize the network given by :meth:`LipschitzSDF.export_arrays`.

    Parameters
    ----------
    arrays : dict
      The export arrays.
    weights : str
      Storage of the layers' square matrices W: ``float32`` or ``float16``
      (then every W must be exactly a float16 value, or ValueError is raised:
      the graph must compute the network that was checked, not a rounding of it).

    Returns
    -------
    model : bytes
      An ONNX model (opset 17) with input ``points`` and outputs ``value``, ``gradient``.
    """
    if weights not in WEIGHT_STORAGE:
        raise ValueError(f"weights must be one of {', '.join(WEIGHT_STORAGE)}, got {weights!r}")
    if weights == "float16":
        for index, weight in enumerate(arrays["weights"]):
            weight = np.asarray(weight, dtype=np.float32)
            with np.errstate(over="ignore"):
                exact = np.array_equal(weight.astype(np.float16).astype(np.float32), weight)
            if not exact:
                raise ValueError(f"layer {index}'s W is not exactly float16: round the network's weights first")
    width = int(arrays["width"])
    groupsort = bool(arrays["groupsort"])
    head = arrays["head"].astype(np.float32)
    layer_count = len(arrays["weights"])
    graph = _Graph()
    z = graph.op1("Pad", [ONNX_INPUT, graph.const("pads", np.array([0, 0, 0, width - 3], dtype=np.int64))], "padded")
    value = None
    saved = []
    for index, (weight, bias, t) in enumerate(zip(arrays["weights"], arrays["biases"], arrays["normalisers"])):
        in_order = None
        if index and groupsort:
            z, in_order = _groupsort_forward(graph, z, width // 2)
        # W is stored once; A and -B are computed from it by nodes whose inputs are all initializers, which
        # onnxruntime folds into constants when it loads the graph (same float32 products as numpy's)
        if weights == "float16":
            stored = graph.op1("Cast", [graph.const(f"W{index}_float16", weight.astype(np.float16))], f"W{index}",
                               to=TensorProto.FLOAT)
        else:
            stored = graph.const(f"W{index}", weight.astype(np.float32))
        scaled = graph.op1("Mul", [graph.const(f"t{index}", t[:, None].astype(np.float32)), stored], f"A{index}")
        shift = graph.const(f"a{index}", (t * bias).astype(np.float32))
        negated = graph.op1("Mul", [stored, graph.const("minus_two", np.float32(-2.0))], f"minusB{index}")
        if index == 0:
            # the padded input is zero beyond its 3 coordinates: only A's first 3 columns meet it
            pre = graph.op1("Gemm", [ONNX_INPUT, _first_columns(graph, scaled, 3), shift], f"pre{index}", transB=1)
        else:
            pre = graph.op1("Gemm", [z, scaled, shift], f"pre{index}", transB=1)
        hidden = graph.op1("Relu", [pre], f"h{index}")
        active = graph.op1("Cast", [graph.op1("Greater", [pre, graph.const("zero", np.float32(0.0))])],
                           f"active{index}", to=TensorProto.FLOAT)
        if index == layer_count - 1:
            # the head is linear: (z - h B) . head = z . head - h (B head), a matrix-vector product
            # instead of the last layer's full one
            partial = graph.op1("Gemm", [z, graph.const("head", head[:, None]),
                                         graph.const("head_bias", np.array([arrays["head_bias"]], dtype=np.float32))])
            head_B = graph.const("minus_B_head", (-2.0 * weight.astype(np.float32) @ head)[:, None].astype(np.float32))
            value = graph.op1("Gemm", [hidden, head_B, partial], "value_sum")
        else:
            z = graph.op1("Gemm", [hidden, negated, z], f"z{index}")  # z - h B, accumulated in place
        saved.append((scaled, negated, active, in_order))
    graph.nodes.append(helper.make_node("Identity", [value], [ONNX_VALUE]))
    # The backward sweep starts from the (constant) head vector; the last layer's product g A^T is then a
    # constant too and needs no matmul. Only 3 coordinates of the first layer's result are an output.
    grad = None
    for index in reversed(range(layer_count)):
        scaled, negated, active, in_order = saved[index]
        if index == 0:
            negated = _first_columns(graph, negated, 3)
        if grad is None:
            scaled_array = (arrays["normalisers"][index][:, None].astype(np.float32)
                            * arrays["weights"][index].astype(np.float32))
            masked = graph.op1("Mul", [active, graph.const("head_A", (scaled_array @ head).astype(np.float32))])
            base = graph.const("head_row", head[None, :3] if index == 0 else head[None, :])
        else:
            masked = graph.op1("Mul", [graph.op1("Gemm", [grad, scaled], transB=1), active])
            base = _first_columns(graph, grad, 3) if index == 0 else grad
        grad = graph.op1("Gemm", [masked, negated, base], f"grad{index}")
        if in_order is not None:
            grad = _groupsort_backward(graph, grad, in_order, width // 2)
    graph.nodes.append(helper.make_node("Identity", [grad], [ONNX_GRADIENT]))
    model = helper.make_model(
        helper.make_graph(
            graph.nodes,
            "lipschitz_sdf",
            [helper.make_tensor_value_info(ONNX_INPUT, TensorProto.FLOAT, ["n", 3])],
            [
                helper.make_tensor_value_info(ONNX_VALUE, TensorProto.FLOAT, ["n", 1]),
                helper.make_tensor_value_info(ONNX_GRADIENT, TensorProto.FLOAT, ["n", 3]),
            ],
            graph.initializers,
        ),
        opset_imports=[helper.make_opsetid("", OPSET)],
        producer_name="lipsdf",
    )
    model.ir_version = IR_VERSION
    onnx.checker.check_model(model)
    return model.SerializeToString()


def onnx_session(model: bytes, threads: int = 1):
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    return ort.InferenceSession(model, options, providers=["CPUExecutionProvider"])


def verify_export(model, onnx_model: bytes, rng: np.random.Generator, *, count: int = 100_000,
                  tolerance: float = 1e-5, norm_slack: float = 1e-4, kink_margin: float = 1e-4) -> dict:
    """Compare the ONNX graph with the torch model and check |gradient| <= 1.

    Values are compared everywhere. Gradients are compared at points farther
    than ``kink_margin`` (in pre-activation) from every kink of the piecewise
    linear network: at a kink the gradient is undefined and rounding decides
    which side each implementation takes. The number of points set aside is
    reported (typically well under 1%).

    Parameters
    ----------
    model : LipschitzSDF
    onnx_model : bytes
    count : int
      Random points, uniform in [-1.5, 1.5]^3 (normalised).

    Returns
    -------
    report : dict
      ``max_value_error``, ``max_gradient_error``, ``max_gradient_norm``.

    Raises
    ------
    ExportError
      If an error exceeds ``tolerance`` or a gradient norm exceeds 1 + ``norm_slack``.
    """
    import torch

    points = rng.uniform(-1.5, 1.5, size=(count, 3)).astype(np.float32)
    session = onnx_session(onnx_model, threads=max(1, torch.get_num_threads()))
    value, gradient = session.run([ONNX_VALUE, ONNX_GRADIENT], {ONNX_INPUT: points})
    with torch.no_grad():
        reference_value, reference_gradient, margin = model.value_and_gradient(
            torch.from_numpy(points), return_kink_margin=True)
    smooth = margin.numpy() > kink_margin
    report = {
        "max_value_error": float(np.abs(value[:, 0] - reference_value.numpy()).max()),
        "max_gradient_error": float(np.abs(gradient[smooth] - reference_gradient.numpy()[smooth]).max(initial=0.0)),
        "points_near_kinks": int((~smooth).sum()),
        "max_gradient_norm": float(np.linalg.norm(gradient.astype(np.float64), axis=1).max()),
        "points": count,
    }
    if report["max_value_error"] > tolerance or report["max_gradient_error"] > tolerance:
        raise ExportError(f"ONNX disagrees with torch: {report}")
    if report["max_gradient_norm"] > 1.0 + norm_slack:
        raise ExportError(f"ONNX gradient norm exceeds 1: {report['max_gradient_norm']}")
    return report
