"""The exported network graph against the previous export, on the same weights, in one process.

    python bench/network_graph.py BUNDLE [BUNDLE ...] [--points 100000] [--rows 1024]

For each bundle, the weights are read back from its ONNX graph (the previous export: a full product for the
padded input, one for the last layer, a Sub after every product) and written again with today's
``lipsdf.worker.export.build_onnx`` (first layer on 3 input columns, last layer folded into the head, each
``z - h B`` one accumulating Gemm, 3 gradient columns). Both run on one onnxruntime thread in chunks of
``--rows`` points uniform in [-1, 1]^3 (normalised), the value-only graph (as the service derives it) and value +
gradient; the largest differences between the two graphs' answers are reported.
A markdown table goes to stdout.

With ``--float16-storage`` the two graphs are instead today's export of the bundle's weights rounded to float16,
stored in float32 ("previous") and in float16 behind a Cast ("now"): the same function, so the answers must agree
exactly, and the rates show whether the Cast costs anything once onnxruntime has folded it.
"""

from __future__ import annotations

import argparse
import re
import sys
import time
from pathlib import Path

import numpy as np
import onnx
from onnx import numpy_helper

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lipsdf.service.core.bundle import ONNX_GRADIENT, ONNX_INPUT, ONNX_VALUE, read_bundle  # noqa: E402
from lipsdf.service.core.engine import build_value_only_network  # noqa: E402
from lipsdf.worker.export import build_onnx, onnx_session  # noqa: E402


def arrays_from_graph(network: bytes) -> dict:
    """The export arrays (weights, biases, normalisers, head) of a lipsdf graph, from its initializers."""
    graph = onnx.load_model_from_string(network).graph
    found: dict[str, dict[int, np.ndarray]] = {"W": {}, "t": {}, "a": {}}
    head = head_bias = None
    groupsort = any(node.op_type == "LessOrEqual" for node in graph.node)
    for tensor in graph.initializer:
        array = numpy_helper.to_array(tensor).astype(np.float32)  # W may be stored in float16
        match = re.fullmatch(r"([Wta])(\d+)(?:_float16)?_\d+", tensor.name)
        if match:
            found[match.group(1)][int(match.group(2))] = array
        elif re.fullmatch(r"head_\d+", tensor.name):
            head = array[:, 0]
        elif re.fullmatch(r"head_bias_\d+", tensor.name):
            head_bias = float(array[0])
    layers = sorted(found["W"])
    normalisers = [found["t"][i][:, 0] for i in layers]
    return {
        "weights": [found["W"][i] for i in layers],
        "biases": [found["a"][i] / t for i, t in zip(layers, normalisers)],
        "normalisers": normalisers,
        "head": head,
        "head_bias": head_bias,
        "groupsort": groupsort,
        "width": int(found["W"][layers[0]].shape[0]),
    }


def throughput(session, outputs, points: np.ndarray, rows: int, repeat: int = 3) -> float:
    """Million points a second, best of ``repeat``, one thread, chunks of ``rows``."""
    def run():
        for start in range(0, len(points), rows):
            session.run(outputs, {ONNX_INPUT: points[start:start + rows]})

    run()
    best = np.inf
    for _ in range(repeat):
        began = time.perf_counter()
        run()
        best = min(best, time.perf_counter() - began)
    return len(points) / best / 1e6


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("bundles", nargs="+", type=Path)
    parser.add_argument("--points", type=int, default=100_000)
    parser.add_argument("--rows", type=int, default=1024, help="points per session call (the service's chunk)")
    parser.add_argument("--float16-storage", action="store_true",
                        help="compare float32 and float16 storage of the same float16-rounded weights")
    args = parser.parse_args(argv)
    points = np.random.default_rng(0).uniform(-1.0, 1.0, size=(args.points, 3)).astype(np.float32)
    print("| bundle | network | value: previous / now (M/s) | ratio | value + gradient: previous / now | ratio "
          "| max diff value / gradient | file KB: previous / now |")
    print("|---|---|---|---|---|---|---|---|")
    for path in args.bundles:
        previous = read_bundle(path).network
        arrays = arrays_from_graph(previous)
        if args.float16_storage:
            arrays["weights"] = [weight.astype(np.float16).astype(np.float32) for weight in arrays["weights"]]
            previous, rebuilt = build_onnx(arrays), build_onnx(arrays, weights="float16")
        else:
            rebuilt = build_onnx(arrays)
        sessions = {name: (onnx_session(graph), onnx_session(build_value_only_network(graph)))
                    for name, graph in (("previous", previous), ("now", rebuilt))}
        (value_a, gradient_a), (value_b, gradient_b) = (
            sessions[name][0].run([ONNX_VALUE, ONNX_GRADIENT], {ONNX_INPUT: points}) for name in ("previous", "now"))
        rates = {name: (throughput(value_session, [ONNX_VALUE], points, args.rows),
                        throughput(full_session, [ONNX_VALUE, ONNX_GRADIENT], points, args.rows))
                 for name, (full_session, value_session) in sessions.items()}
        size = f"{len(arrays['weights'])} x {arrays['width']}"
        (value_old, full_old), (value_new, full_new) = rates["previous"], rates["now"]
        print(f"| {path.name} | {size} | {value_old:.3f} / {value_new:.3f} | {value_new / value_old:.2f}x "
              f"| {full_old:.3f} / {full_new:.3f} | {full_new / full_old:.2f}x "
              f"| {np.abs(value_a - value_b).max():.1e} / {np.abs(gradient_a - gradient_b).max():.1e} "
              f"| {len(previous) / 1024:.0f} / {len(rebuilt) / 1024:.0f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
