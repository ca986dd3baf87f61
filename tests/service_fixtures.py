"""Helpers for the service tests: analytic bundles with exact oracles.

The network of these bundles is an exact sphere SDF built with onnx.helper
(``value = |x| - radius``, ``gradient = x / |x|``), so every query has a
closed-form or densely checkable answer. The detail field is optional.
"""

from __future__ import annotations

import contextlib
import io
import threading
import time
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper
from scipy.spatial.distance import cdist

from lipsdf.service.core.bundle import write_bundle
from lipsdf.service.core.kernels import MAX_ABS_DPHI, phi

SPHERE_RADIUS = 0.5  # normalised units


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


def sphere_network(radius: float = SPHERE_RADIUS) -> bytes:
    """ONNX graph: points (n, 3) -> value (n, 1) = |x| - radius, gradient (n, 3) = x / |x|."""
    constants = [
        numpy_helper.from_array(np.array([1], dtype=np.int64), "axis"),
        numpy_helper.from_array(np.array(radius, dtype=np.float32), "radius"),
        numpy_helper.from_array(np.array(1e-30, dtype=np.float32), "tiny"),
    ]
    nodes = [
        helper.make_node("Mul", ["points", "points"], ["squares"]),
        helper.make_node("ReduceSum", ["squares", "axis"], ["squared_norm"], keepdims=1),
        helper.make_node("Sqrt", ["squared_norm"], ["norm"]),
        helper.make_node("Sub", ["norm", "radius"], ["value"]),
        helper.make_node("Max", ["norm", "tiny"], ["safe_norm"]),
        helper.make_node("Div", ["points", "safe_norm"], ["gradient"]),
    ]
    return sdf_network(nodes, constants, "sphere_sdf")


def bumpy_detail(count: int = 200, sigma: float = 0.15, amplitude: float = 0.03, seed: int = 0):
    """Centres on the sphere with random signed weights: a field whose local bound matters."""
    rng = np.random.default_rng(seed)
    centers = rng.normal(size=(count, 3))
    centers *= SPHERE_RADIUS / np.linalg.norm(centers, axis=1, keepdims=True)
    weights = rng.uniform(-amplitude, amplitude, size=count)
    return centers.astype(np.float32), weights.astype(np.float32), sigma


def make_sphere_bundle(
    destination: Path,
    *,
    name: str = "sphere",
    center=(0.0, 0.0, 0.0),
    scale: float = 1.0,
    centers=None,
    weights=None,
    sigma: float = 0.1,
    kernel: str = "quadratic",
    with_bounds: bool = True,
):
    """Write a sphere bundle (world = center + scale * x) and return it as read back."""
    centers = np.zeros((0, 3), np.float32) if centers is None else np.asarray(centers, np.float32)
    weights = np.zeros(0, np.float32) if weights is None else np.asarray(weights, np.float32)
    bound = 1.0 + MAX_ABS_DPHI[kernel] / sigma * float(np.abs(weights).sum())
    center = [float(c) for c in center]
    manifest = {
        "name": name,
        "created": "2024-01-01T00:00:00Z",
        "source": {"file_name": "sphere.obj"},
        "normalisation": {"center": center, "scale": float(scale)},
        "network": {"input": "points", "outputs": ["value", "gradient"]},
        "detail": {"kernel": kernel, "sigma_normalised": float(sigma), "sigma_world": float(sigma * scale)},
        "lipschitz_bound": bound,
        "quality": {"note": "analytic test bundle"},
    }
    if with_bounds:
        extent = SPHERE_RADIUS * scale
        manifest["bounds_world"] = {"min": [c - extent for c in center], "max": [c + extent for c in center]}
    return write_bundle(destination, manifest, sphere_network(), centers, weights)


def oracle_field(x, centers=None, weights=None, sigma: float = 0.1, kernel: str = "quadratic"):
    """F at normalised points by brute force over all centres (float64)."""
    x = np.asarray(x, dtype=np.float64)
    value = np.linalg.norm(x, axis=1) - SPHERE_RADIUS
    if centers is not None and len(centers):
        r = cdist(x, np.asarray(centers, np.float64)) / sigma
        value = value + phi(r, kernel) @ np.asarray(weights, np.float64)
    return value


def free_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@contextlib.contextmanager
def running_server(app):
    """Serve ``app`` with uvicorn in a thread on a free localhost port; yield the base URL."""
    import uvicorn

    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            raise RuntimeError("uvicorn did not start")
        time.sleep(0.02)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout=10)


def npy_bytes(array) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, np.asarray(array), allow_pickle=False)
    return buffer.getvalue()


def read_npz(data: bytes) -> dict:
    with np.load(io.BytesIO(data), allow_pickle=False) as archive:
        return {name: archive[name] for name in archive.files}
