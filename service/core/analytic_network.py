"""Analytic ONNX networks: exact signed distance fields built with onnx.helper, with a fitted network's interface.

A graph here takes ``points`` (n, 3) float32 (normalised) and returns ``value`` (n, 1) and ``gradient``
(n, 3), as a fitted bundle's ``network.onnx`` does, so the engine runs it unchanged. Used where the service
needs a model without a fit (compiling its kernels at startup: :mod:`.kernel_warmup`) and by the tests as an
exact oracle.
"""

from __future__ import annotations

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper


def sdf_network(nodes, constants, name: str) -> bytes:
    """Wrap analytic nodes (input ``points`` -> outputs ``value``, ``gradient``) into a checked ONNX model."""
    graph = helper.make_graph(
        nodes,
        name,
        [helper.make_tensor_value_info("points", TensorProto.FLOAT, ["n", 3])],
        [
            helper.make_tensor_value_info("value", TensorProto.FLOAT, ["n", 1]),
            helper.make_tensor_value_info("gradient", TensorProto.FLOAT, ["n", 3]),
        ],
        constants,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model.SerializeToString()


def sphere_network(radius: float, slope: float = 1.0) -> bytes:
    """ONNX graph: points (n, 3) -> value (n, 1) = slope (|x| - radius), gradient (n, 3) = slope x / |x|.

    A slope below 1 is a 1-Lipschitz field with the sphere's zero set that underestimates the distance, as a
    fitted network does far from the surface.
    """
    constants = [
        numpy_helper.from_array(np.array([1], dtype=np.int64), "axis"),
        numpy_helper.from_array(np.array(radius, dtype=np.float32), "radius"),
        numpy_helper.from_array(np.array(1e-30, dtype=np.float32), "tiny"),
        numpy_helper.from_array(np.array(slope, dtype=np.float32), "slope"),
    ]
    nodes = [
        helper.make_node("Mul", ["points", "points"], ["squares"]),
        helper.make_node("ReduceSum", ["squares", "axis"], ["squared_norm"], keepdims=1),
        helper.make_node("Sqrt", ["squared_norm"], ["norm"]),
        helper.make_node("Sub", ["norm", "radius"], ["distance"]),
        helper.make_node("Mul", ["distance", "slope"], ["value"]),
        helper.make_node("Max", ["norm", "tiny"], ["safe_norm"]),
        helper.make_node("Div", ["points", "safe_norm"], ["direction"]),
        helper.make_node("Mul", ["direction", "slope"], ["gradient"]),
    ]
    return sdf_network(nodes, constants, "sphere_sdf")
