"""Time and peak memory of narrow-band mesh extraction against the dense grid.

    python bench/mesh.py BUNDLE [BUNDLE ...]                    # 64, 128, 256, 400; dense up to 128
    python bench/mesh.py bench/out/bunny-default --resolutions 128 256 400 --dense-max 256
    python bench/mesh.py --sphere                               # the analytic bumpy-sphere bundle
    python bench/mesh.py --proxy 20x128                         # the same field at a fitted network's cost

Every measurement runs in a fresh subprocess (one model load, a small warm-up
extraction so numba and onnxruntime are initialised, then the timed one), so
its peak resident memory (``ru_maxrss``) belongs to that extraction alone;
the table shows the peak and its increase over the loaded-model baseline.
Dense grids above ``--dense-max`` are not run: their time is extrapolated
from the largest dense run (time per node x nodes) and their memory from the
volume size, and marked as such. Results go to bench/results/mesh.md
(appended per bundle, with the machine's load at the time).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

RESULTS = ROOT / "bench" / "results" / "mesh.md"


def child(bundle: str, resolution: int, dense: bool, threads: int) -> None:
    """Measure one extraction; print one JSON line."""
    from concurrent.futures import ThreadPoolExecutor

    from lipsdf.service.core.bundle import read_bundle
    from lipsdf.service.core.engine import SdfModel
    from lipsdf.service.core.extract import extract_mesh

    with ThreadPoolExecutor(threads) as executor:
        model = SdfModel(read_bundle(bundle), executor)
        extract_mesh(model, 8, dense=dense)
        before = resource.getrusage(resource.RUSAGE_SELF)
        started = time.perf_counter()
        mesh = extract_mesh(model, resolution, dense=dense)
        seconds = time.perf_counter() - started
        after = resource.getrusage(resource.RUSAGE_SELF)
    baseline, peak = before.ru_maxrss, after.ru_maxrss
    cpu = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
    print(json.dumps({"seconds": seconds, "cpu_seconds": cpu, "baseline_kib": baseline, "peak_kib": peak,
                      "faces": len(mesh.faces),
                      "vertices": len(mesh.vertices), "stage_seconds": mesh.stats["seconds"],
                      **{k: mesh.stats[k] for k in ("evaluated_nodes", "grid_nodes", "grid_cells", "method")}}))


def measure(bundle: str, resolution: int, dense: bool, threads: int) -> dict:
    command = [sys.executable, __file__, "--child", bundle, str(resolution), str(int(dense)), str(threads)]
    output = subprocess.run(command, check=True, capture_output=True, text=True, cwd=ROOT).stdout
    return json.loads(output.strip().splitlines()[-1])


def sphere_bundle(directory: Path) -> str:
    from tests.service_fixtures import bumpy_detail, make_sphere_bundle

    centers, weights, sigma = bumpy_detail(count=2000, sigma=0.08, amplitude=0.01)
    make_sphere_bundle(directory / "bumpy-sphere", name="bumpy-sphere", centers=centers, weights=weights, sigma=sigma)
    return str(directory / "bumpy-sphere")


def proxy_network(layers: int, width: int) -> bytes:
    """The exact sphere SDF of the test fixtures plus 0 x an MLP of ``layers`` x ``width``.

    It costs about what a fitted network of that size costs per point (the
    MLP is evaluated, then multiplied by zero), while its zero set and its
    |F| are those of an exact SDF: a stand-in for a well-trained network.
    """
    import numpy as np
    import onnx
    from onnx import helper, numpy_helper

    from tests.service_fixtures import sphere_network

    sphere = onnx.load_model_from_string(sphere_network())
    graph = sphere.graph
    rng = np.random.default_rng(0)
    previous, size = "points", 3
    for layer in range(layers):
        weight = (rng.normal(size=(size, width)) / np.sqrt(size)).astype(np.float32)
        graph.initializer.append(numpy_helper.from_array(weight, f"w{layer}"))
        graph.node.append(helper.make_node("MatMul", [previous, f"w{layer}"], [f"h{layer}"]))
        graph.node.append(helper.make_node("Relu", [f"h{layer}"], [f"a{layer}"]))
        previous, size = f"a{layer}", width
    graph.initializer.append(numpy_helper.from_array(np.zeros((size, 1), np.float32), "w_out"))
    graph.node.append(helper.make_node("MatMul", [previous, "w_out"], ["mlp_zero"]))
    for node in graph.node:
        if node.op_type == "Sub" and list(node.output) == ["value"]:
            node.output[0] = "sphere_value"
    graph.node.append(helper.make_node("Add", ["sphere_value", "mlp_zero"], ["value"]))
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model.SerializeToString()


def proxy_bundle(directory: Path, layers: int, width: int) -> str:
    """The bumpy sphere (2000 centres) with the costly proxy network."""
    import json as _json

    from lipsdf.service.core.bundle import read_bundle, write_bundle

    cheap = read_bundle(sphere_bundle(directory))
    manifest = _json.loads(_json.dumps(cheap.manifest))
    manifest["name"] = "proxy-sphere"
    manifest["network"] = {"input": "points", "outputs": ["value", "gradient"],
                           "architecture": "exact sphere + 0 x MLP", "layers": layers, "width": width}
    write_bundle(directory / "proxy-sphere", manifest, proxy_network(layers, width), cheap.centers, cheap.weights)
    return str(directory / "proxy-sphere")


def _mib(kib: float) -> str:
    return f"{kib / 1024:.0f}"


def bench_bundle(bundle: str, resolutions: list[int], dense_max: int, threads: int) -> list[str]:
    manifest = json.loads((Path(bundle) / "manifest.json").read_text())
    network = manifest["network"]
    grad = manifest.get("fit", {}).get("training", {}).get("surface_grad_norm", {}).get("mean")
    lines = [f"#### {Path(bundle).name}", "",
             (f"network {network['layers']} x {network['width']} ({network.get('architecture')}), "
              if "layers" in network else "analytic sphere network, ")
             + f"{manifest['detail'].get('count')} RBF centres, "
             f"sigma {manifest['detail']['sigma_normalised']:.3g} normalised, K {manifest['lipschitz_bound']:.3g}"
             + (f", mean |grad f| on the surface {grad:.3g}" if grad is not None else ""), "",
             "| resolution | grid nodes | method | evaluations | share | wall (s) | CPU (s) | of which MC (s) "
             "| peak RSS (MiB) | over baseline (MiB) | faces |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    dense_rate = dense_cpu_rate = None
    for resolution in resolutions:
        first_line = len(lines)
        rows = [("narrow-band", measure(bundle, resolution, False, threads))]
        if resolution <= dense_max:
            rows.append(("dense", measure(bundle, resolution, True, threads)))
        for method, result in rows:
            if method == "dense":
                dense_rate = result["seconds"] / result["grid_nodes"]
                dense_cpu_rate = result["cpu_seconds"] / result["grid_nodes"]
            lines.append(
                f"| {resolution} | {result['grid_nodes']:,} | {method} | {result['evaluated_nodes']:,} | "
                f"{100 * result['evaluated_nodes'] / result['grid_nodes']:.1f}% | {result['seconds']:.2f} | "
                f"{result['cpu_seconds']:.1f} | {result['stage_seconds']['marching_cubes']:.2f} | "
                f"{_mib(result['peak_kib'])} | "
                f"{_mib(result['peak_kib'] - result['baseline_kib'])} | {result['faces']:,} |")
        if resolution > dense_max and dense_rate is not None:
            nodes = rows[0][1]["grid_nodes"]
            volume_mib = nodes * 4 / 2**20
            lines.append(f"| {resolution} | {nodes:,} | dense (extrapolated) | {nodes:,} | 100% | "
                         f"~{dense_rate * nodes:.0f} | ~{dense_cpu_rate * nodes:.0f} | - | - | "
                         f"~{volume_mib:.0f} (volume) | - |")
        print("\n".join(lines[first_line:]), flush=True)
    return lines


def main() -> int:
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        bundle, resolution, dense, threads = sys.argv[2:6]
        child(bundle, int(resolution), bool(int(dense)), int(threads))
        return 0
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("bundles", nargs="*", help="bundle directories")
    parser.add_argument("--sphere", action="store_true", help="also the analytic bumpy-sphere bundle")
    parser.add_argument("--proxy", metavar="LAYERSxWIDTH",
                        help="also the bumpy sphere with an MLP of that size evaluated (and multiplied by 0), "
                             "e.g. 20x128: the cost of a fitted network with the field of an exact SDF")
    parser.add_argument("--resolutions", type=int, nargs="+", default=[64, 128, 256, 400])
    parser.add_argument("--dense-max", type=int, default=128, help="largest resolution run densely")
    parser.add_argument("--threads", type=int, default=len(os.sched_getaffinity(0)))
    parser.add_argument("--no-write", action="store_true", help="print only, do not append to bench/results/mesh.md")
    args = parser.parse_args()
    bundles = list(args.bundles)
    with tempfile.TemporaryDirectory() as scratch:
        if args.sphere:
            bundles.append(sphere_bundle(Path(scratch)))
        if args.proxy:
            layers, width = (int(part) for part in args.proxy.lower().split("x"))
            bundles.append(proxy_bundle(Path(scratch), layers, width))
        if not bundles:
            parser.error("give at least one bundle, or --sphere")
        load = os.getloadavg()
        header = [f"### {time.strftime('%Y-%m-%d %H:%M')} on {platform.node()}: {os.cpu_count()} CPUs, "
                  f"{args.threads} threads, load average {load[0]:.1f} at start", ""]
        sections = []
        for bundle in bundles:
            sections += bench_bundle(bundle, args.resolutions, args.dense_max, args.threads) + [""]
    if not args.no_write:
        RESULTS.parent.mkdir(parents=True, exist_ok=True)
        with open(RESULTS, "a", encoding="utf-8") as handle:
            handle.write("\n".join(header + sections) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
