"""Helpers for the extraction and picture tests: an analytic torus bundle.

The torus lies in the normalised xy plane: ``value = sqrt((rho - R)^2 + z^2) - r``
with ``rho = sqrt(x^2 + y^2)``, an exact SDF, and ``gradient`` its analytic
gradient, both built with onnx.helper like the sphere of service_fixtures.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from onnx import helper, numpy_helper

from lipsdf.service.core.bundle import write_bundle
from tests.service_fixtures import sdf_network

TORUS_MAJOR = 0.6  # normalised units
TORUS_MINOR = 0.25


def torus_network(major: float = TORUS_MAJOR, minor: float = TORUS_MINOR) -> bytes:
    """ONNX graph: points (n, 3) -> value (n, 1) torus SDF, gradient (n, 3)."""
    constants = [
        numpy_helper.from_array(np.array([1], dtype=np.int64), "axis"),
        numpy_helper.from_array(np.array([1.0, 1.0, 0.0], dtype=np.float32), "plane"),
        numpy_helper.from_array(np.array([0.0, 0.0, 1.0], dtype=np.float32), "up"),
        numpy_helper.from_array(np.array(major, dtype=np.float32), "major"),
        numpy_helper.from_array(np.array(minor, dtype=np.float32), "minor"),
        numpy_helper.from_array(np.array(1e-30, dtype=np.float32), "tiny"),
    ]
    nodes = [
        helper.make_node("Mul", ["points", "plane"], ["in_plane"]),
        helper.make_node("Mul", ["in_plane", "in_plane"], ["in_plane_squares"]),
        helper.make_node("ReduceSum", ["in_plane_squares", "axis"], ["rho_squared"], keepdims=1),
        helper.make_node("Sqrt", ["rho_squared"], ["rho"]),
        helper.make_node("Sub", ["rho", "major"], ["ring"]),
        helper.make_node("Mul", ["points", "up"], ["height_vector"]),
        helper.make_node("ReduceSum", ["height_vector", "axis"], ["height"], keepdims=1),
        helper.make_node("Mul", ["ring", "ring"], ["ring_squared"]),
        helper.make_node("Mul", ["height", "height"], ["height_squared"]),
        helper.make_node("Add", ["ring_squared", "height_squared"], ["tube_squared"]),
        helper.make_node("Sqrt", ["tube_squared"], ["tube"]),
        helper.make_node("Sub", ["tube", "minor"], ["value"]),
        helper.make_node("Max", ["tube", "tiny"], ["safe_tube"]),
        helper.make_node("Max", ["rho", "tiny"], ["safe_rho"]),
        helper.make_node("Mul", ["safe_rho", "safe_tube"], ["rho_tube"]),
        helper.make_node("Div", ["ring", "rho_tube"], ["radial_factor"]),
        helper.make_node("Mul", ["in_plane", "radial_factor"], ["radial"]),
        helper.make_node("Div", ["height", "safe_tube"], ["height_factor"]),
        helper.make_node("Mul", ["up", "height_factor"], ["vertical"]),
        helper.make_node("Add", ["radial", "vertical"], ["gradient"]),
    ]
    return sdf_network(nodes, constants, "torus_sdf")


def torus_sdf(x) -> np.ndarray:
    """Exact torus SDF at normalised points: (n, 3) -> (n,) float64."""
    x = np.asarray(x, dtype=np.float64)
    ring = np.hypot(x[:, 0], x[:, 1]) - TORUS_MAJOR
    return np.hypot(ring, x[:, 2]) - TORUS_MINOR


def make_torus_bundle(destination: Path, *, name: str = "torus", center=(0.0, 0.0, 0.0), scale: float = 1.0):
    """Write a torus bundle without detail (world = center + scale * x) and return it as read back."""
    center = [float(c) for c in center]
    reach = TORUS_MAJOR + TORUS_MINOR
    extent = np.array([reach, reach, TORUS_MINOR]) * scale
    manifest = {
        "name": name,
        "created": "2024-01-01T00:00:00Z",
        "source": {"file_name": "torus.obj"},
        "normalisation": {"center": center, "scale": float(scale)},
        "network": {"input": "points", "outputs": ["value", "gradient"]},
        "detail": {"kernel": "quadratic", "sigma_normalised": 0.1, "sigma_world": 0.1 * scale},
        "lipschitz_bound": 1.0,
        "bounds_world": {"min": (np.array(center) - extent).tolist(), "max": (np.array(center) + extent).tolist()},
        "quality": {"note": "analytic test bundle"},
    }
    return write_bundle(destination, manifest, torus_network(), np.zeros((0, 3), np.float32),
                        np.zeros(0, np.float32))
