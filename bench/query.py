"""Query throughput and accuracy of a bundle against Open3D on the original mesh.

    python bench/query.py BUNDLE_DIR MESH [--points 1000000] [--output bench/results/query.md]

Measures, on the same points in the same run:

- in-process throughput of value, gradient, closest point, raycast and
  clearance (lipsdf.service.core.engine, all query threads), and of the detail field
  alone with the numba grid and the cKDTree baseline (results compared);
- the same queries over HTTP with the binary transport (.npy in, .npz out)
  against a uvicorn server started here on a free localhost port;
- Open3D RaycastingScene on the mesh: compute_signed_distance,
  compute_closest_points, cast_rays;
- accuracy: closest points' distance to the mesh, raycast hit agreement and
  overshoot against Open3D;
- FLOPs per point of the network against the measured fp32 GEMM rate.

Value and gradient (in process, Open3D and HTTP) are the best of two runs; the HTTP server is warmed
(``POST .../warm``: its certificates built) before anything is timed, so no background build shares the cores.

Point sets: (a) uniform in the mesh's bounding box padded by 10% of its
size, (b) near the surface: area-uniform surface samples plus N(0, 0.01^2)
noise in normalised units. Needs open3d (pip install open3d-cpu; on Debian
also apt-get install libusb-1.0-0).
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import math
import os
import shutil
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lipsdf.service.core.bundle import read_bundle  # noqa: E402
from lipsdf.service.core.multilevel import MultilevelDetail  # noqa: E402
from lipsdf.service.core.engine import EngineConfig, SdfModel, build_value_only_network  # noqa: E402


# Certified-free spheres checked against the model itself, and the points sampled in each (its centre first).
CERTIFICATE_CHECKS = 20_000
CERTIFICATE_SAMPLES = 32
# The closest point's three kinds of steps are timed interleaved, this many rounds, best kept.
CLOSEST_POINT_ROUNDS = 3
# Rows per chunk of value, gradient, clearance and collision before session 28: the reference engine's.
SESSION_27_CHUNK_ROWS = 1024


def timed(function, *args, repeat: int = 1, **kwargs):
    """(result, best seconds over ``repeat`` runs)."""
    best, result = np.inf, None
    for _ in range(repeat):
        start = time.perf_counter()
        result = function(*args, **kwargs)
        best = min(best, time.perf_counter() - start)
    return result, best


def load_scene(mesh_path: Path):
    """(open3d, RaycastingScene, vertices, triangles) of the mesh as trimesh reads it (the fit's reader).

    Open3D's own OBJ reader keeps only the triangles of a file that mixes them
    with quads (124 of beast's 64,618 faces, 32 of suzanne's 968): every
    exact-mesh figure would then be measured against a fragment.
    """
    import open3d as o3d
    import trimesh

    mesh = trimesh.load(str(mesh_path), force="mesh", process=False)
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise SystemExit(f"cannot read mesh {mesh_path}")
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    triangles = np.asarray(mesh.faces, dtype=np.int64)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(triangles.astype(np.uint32)))
    return o3d, scene, vertices, triangles


def surface_samples(vertices, triangles, count, rng):
    corners = vertices[triangles]
    areas = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    faces = rng.choice(len(triangles), size=count, p=areas / areas.sum())
    u, v = rng.random((2, count))
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    a, b, c = corners[faces, 0], corners[faces, 1], corners[faces, 2]
    return a + u[:, None] * (b - a) + v[:, None] * (c - a)


def network_flops(network: bytes) -> int:
    """Multiply-add FLOPs per point of the MatMul/Gemm nodes (2 K N per row)."""
    import onnx

    model = onnx.shape_inference.infer_shapes(onnx.load_model_from_string(network))
    shapes = {}
    for info in list(model.graph.value_info) + list(model.graph.input) + list(model.graph.output):
        dims = [d.dim_value if d.HasField("dim_value") else None for d in info.type.tensor_type.shape.dim]
        shapes[info.name] = dims
    for tensor in model.graph.initializer:
        shapes[tensor.name] = list(tensor.dims)
    flops = 0
    for node in model.graph.node:
        if node.op_type in ("MatMul", "Gemm"):
            weight = shapes.get(node.input[1])
            if weight and len(weight) == 2 and None not in weight:
                k, n = weight
                if node.op_type == "Gemm" and any(a.name == "transB" and a.i for a in node.attribute):
                    k, n = n, k
                flops += 2 * k * n
    return flops


def gemm_rate(width: int = 128, rows: int = 8192) -> float:
    """fp32 GFLOP/s of one onnxruntime thread on a (rows, width) x (width, width) MatMul chain."""
    import onnx
    import onnxruntime as ort
    from onnx import TensorProto, helper, numpy_helper

    weight = numpy_helper.from_array(np.random.default_rng(0).normal(size=(width, width)).astype(np.float32), "w")
    nodes = [helper.make_node("MatMul", ["x" if i == 0 else f"h{i}", "w"], [f"h{i + 1}" if i < 9 else "y"])
             for i in range(10)]
    graph = helper.make_graph(nodes, "gemm", [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["n", width])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["n", width])], [weight])
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    session = ort.InferenceSession(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
                                   .SerializeToString(), options, providers=["CPUExecutionProvider"])
    x = np.random.default_rng(1).normal(size=(rows, width)).astype(np.float32) * 0.01
    _, seconds = timed(session.run, None, {"x": x}, repeat=5)
    return 10 * 2 * rows * width * width / seconds / 1e9


class HttpBench:
    """A uvicorn server in a thread over a temporary store holding the bundle."""

    def __init__(self, bundle_dir: Path, threads: int, chunk_points: int):
        import uvicorn

        from lipsdf.service.api import create_app
        from lipsdf.service.config import Settings

        self.store = Path(tempfile.mkdtemp(prefix="lipsdf-bench-"))
        shutil.copytree(bundle_dir, self.store / "model")
        settings = Settings(store=self.store, query_threads=threads, chunk_points=chunk_points,
                            max_request_bytes=1 << 31, log_level="warning")
        import socket

        with socket.socket() as sock:
            sock.bind(("127.0.0.1", 0))
            port = sock.getsockname()[1]
        self.server = uvicorn.Server(uvicorn.Config(create_app(settings), host="127.0.0.1", port=port,
                                                    log_level="warning"))
        self.thread = threading.Thread(target=self.server.run, daemon=True)
        self.thread.start()
        while not self.server.started:
            time.sleep(0.05)
        import httpx

        self.client = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=600)

    def warm(self) -> None:
        """Load the model and wait for its certificates: a build running beside a timed request steals its cores."""
        self.client.post("/v1/models/model/warm", params={"wait_s": 600}).raise_for_status()

    def query(self, name: str, rows: np.ndarray, request_rows: int = 250_000, **params) -> dict:
        parts = []
        for start in range(0, len(rows), request_rows):
            buffer = io.BytesIO()
            np.save(buffer, rows[start:start + request_rows])
            response = self.client.post(f"/v1/models/model/{name}", content=buffer.getvalue(), params=params,
                                        headers={"content-type": "application/x-npy", "accept": "application/x-npz"})
            response.raise_for_status()
            with np.load(io.BytesIO(response.content), allow_pickle=False) as archive:
                parts.append({key: archive[key] for key in archive.files})
        return {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}

    def infer_v2(self, rows: np.ndarray, outputs: tuple[str, ...], request_rows: int = 250_000) -> dict:
        """The Open Inference Protocol's infer with binary tensors in and out (the extension), same HTTP client."""
        import json

        parts = []
        for start in range(0, len(rows), request_rows):
            data = np.ascontiguousarray(rows[start:start + request_rows], dtype="<f4")
            header = json.dumps({
                "inputs": [{"name": "points", "datatype": "FP32", "shape": list(data.shape),
                            "parameters": {"binary_data_size": data.nbytes}}],
                "outputs": [{"name": name, "parameters": {"binary_data": True}} for name in outputs]}).encode()
            response = self.client.post("/v2/models/model/infer", content=header + data.tobytes(),
                                        headers={"Inference-Header-Content-Length": str(len(header)),
                                                 "content-type": "application/octet-stream"})
            response.raise_for_status()
            size = int(response.headers["Inference-Header-Content-Length"])
            answer, offset, part = json.loads(response.content[:size]), size, {}
            for output in answer["outputs"]:
                length = output["parameters"]["binary_data_size"]
                part[output["name"]] = np.frombuffer(response.content[offset:offset + length],
                                                     dtype="<f8").reshape(output["shape"])
                offset += length
            parts.append(part)
        return {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}

    def close(self):
        self.client.close()
        self.server.should_exit = True
        self.thread.join(timeout=10)
        shutil.rmtree(self.store, ignore_errors=True)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("bundle", type=Path)
    parser.add_argument("mesh", type=Path)
    parser.add_argument("--points", type=int, default=1_000_000, help="points per set for value/gradient")
    parser.add_argument("--closest-points", type=int, default=100_000, help="near-surface points for closest point")
    parser.add_argument("--rays", type=int, default=100_000)
    parser.add_argument("--threads", type=int, default=len(os.sched_getaffinity(0)))
    parser.add_argument("--chunk-points", type=int, default=EngineConfig.chunk_points)
    parser.add_argument("--no-http", action="store_true")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", type=Path, help="write the markdown report here")
    args = parser.parse_args(argv)

    rng = np.random.default_rng(args.seed)
    bundle = read_bundle(args.bundle)
    executor = ThreadPoolExecutor(args.threads)
    engine = EngineConfig(chunk_points=args.chunk_points, parallel_chunks=args.threads)
    model = SdfModel(bundle, executor, engine)
    # the same bundle with the zero-set cover off: the reference marcher and certificates, same process
    without_cover = SdfModel(bundle, executor, dataclasses.replace(engine, zero_set_cover=False))
    # the same bundle answering every point with the network (no far-field shortcut): the same answers
    without_shortcut = SdfModel(bundle, executor, dataclasses.replace(engine, far_field_shortcut=False))
    # collision without the contact witnesses; and value, gradient, clearance and collision as before session 28
    # (no witnesses, every query in chunks of 1024 rows): the same answers
    without_witnesses = SdfModel(bundle, executor, dataclasses.replace(engine, contact_witnesses=False))
    small_sphere_chunks = SdfModel(bundle, executor, dataclasses.replace(
        engine, contact_witnesses=False, chunk_points=SESSION_27_CHUNK_ROWS, sphere_chunk_points=SESSION_27_CHUNK_ROWS))
    # the reference marcher's numpy steps (the cover on), against the compiled march steps of `model`
    numpy_steps = SdfModel(bundle, executor, dataclasses.replace(engine, compiled_march=False))
    # the closest point's other ways near the surface, against the nearest-point search with secant steps of
    # `model`: secant steps from the query alone (the descent), Newton steps that evaluate the gradient each
    # time, and the reference where every step bounds the gradient (both from the query)
    projections = {steps: SdfModel(bundle, executor, dataclasses.replace(engine, projection_steps=steps,
                                                                         closest_point_search="descent"))
                   for steps in ("secant", "newton", "bounded")}
    o3d, scene, vertices, triangles = load_scene(args.mesh)
    Tensor = o3d.core.Tensor
    o3d_threads = args.threads  # Open3D uses all cores it is given; the machine has args.threads

    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    pad = 0.1 * (hi - lo)
    uniform = rng.uniform(lo - pad, hi + pad, size=(args.points, 3))
    near = surface_samples(vertices, triangles, args.points, rng) + rng.normal(scale=0.01 * bundle.scale,
                                                                                size=(args.points, 3))
    uniform32, near32 = uniform.astype(np.float32), near.astype(np.float32)
    rows, notes = [], []

    def rate(n, seconds):
        return n / seconds / 1e6

    # warm-up (numba, onnxruntime)
    model.gradient(near[:20000])
    model.closest_point(near[:2000])
    without_cover.raycast(near[:100], np.ones((100, 3)))
    report = {}
    # the first raycast, clearance or collision of a loaded model builds its zero-set cover: timed here
    cover, t_cover = timed(model.zero_set_cover)
    report["cover"] = dict(cover.describe(), wall=t_cover)
    # every engine's certificates built before anything is timed: no background build shares the cores, and a
    # query never runs on the paths used while one is missing (same answers, not bit for bit)
    for engine in (model, without_cover, without_shortcut, without_witnesses, small_sphere_chunks, numpy_steps,
                   *projections.values()):
        engine.warm(timeout=None)
    for label, points, points32 in (("uniform", uniform, uniform32), ("near", near, near32)):
        ours, t_value = timed(model.value, points, repeat=2)
        theirs, t_o3d = timed(scene.compute_signed_distance, Tensor(points32), repeat=2)
        theirs = theirs.numpy()
        (_, _), t_grad = timed(model.gradient, points, repeat=2)
        reference, t_value_ref = timed(without_shortcut.value, points, repeat=2)
        (_, _), t_grad_ref = timed(without_shortcut.gradient, points, repeat=2)
        small_chunks, t_value_small = timed(small_sphere_chunks.value, points, repeat=2)
        (_, _), t_grad_small = timed(small_sphere_chunks.gradient, points, repeat=2)
        # once more each, alternating, so that the two chunkings see the same drift of this machine
        for _ in range(2):
            t_value = min(t_value, timed(model.value, points)[1])
            t_value_small = min(t_value_small, timed(small_sphere_chunks.value, points)[1])
            t_grad = min(t_grad, timed(model.gradient, points)[1])
            t_grad_small = min(t_grad_small, timed(small_sphere_chunks.gradient, points)[1])
        report[label] = dict(value=rate(len(points), t_value), gradient=rate(len(points), t_grad),
                             o3d_sdf=rate(len(points), t_o3d), value_ref=rate(len(points), t_value_ref),
                             gradient_ref=rate(len(points), t_grad_ref),
                             value_small_chunks=rate(len(points), t_value_small),
                             gradient_small_chunks=rate(len(points), t_grad_small),
                             same_as_ref=bool(np.array_equal(ours, reference) and np.array_equal(ours, small_chunks)))
        agree = np.mean(np.sign(ours) == np.sign(theirs))
        error = np.abs(ours - theirs) / bundle.scale
        notes.append(f"{label}: sign agreement with Open3D {agree:.4f}; |F - SDF_mesh| median "
                     f"{np.median(error):.2e}, p99 {np.percentile(error, 99):.2e} (normalised units)")

    # closest points
    queries = near[:args.closest_points]
    o3d_closest, t_o3d_cp = timed(scene.compute_closest_points, Tensor(queries.astype(np.float32)))
    # the four ways interleaved, best of CLOSEST_POINT_ROUNDS (this machine's rates drift between runs)
    steps_models = {"nearest": model, **projections}
    for each in projections.values():
        each.closest_point(near[:2000])
    answers, seconds = {}, {steps: math.inf for steps in steps_models}
    for _ in range(CLOSEST_POINT_ROUNDS):
        for steps, each in steps_models.items():
            answers[steps], elapsed = timed(each.closest_point, queries)
            seconds[steps] = min(seconds[steps], elapsed)
    gaps = {steps: np.abs(scene.compute_distance(Tensor(answer[0].astype(np.float32))).numpy()) / bundle.scale
            for steps, answer in answers.items()}
    mesh_gap, converged = gaps["nearest"], answers["nearest"][2]
    report["closest"] = dict(ours=rate(len(queries), seconds["nearest"]), o3d=rate(len(queries), t_o3d_cp),
                             within=np.mean(mesh_gap <= 1e-3), converged=np.mean(converged),
                             gap_p99=np.percentile(mesh_gap, 99),
                             steps={steps: dict(rate=rate(len(queries), seconds[steps]),
                                                within=np.mean(gaps[steps] <= 1e-3),
                                                converged=np.mean(answers[steps][2])) for steps in projections})

    # rays: from a sphere around the box towards uniform points inside it
    center, radius = (lo + hi) / 2, 0.75 * np.linalg.norm(hi - lo)
    directions = rng.normal(size=(args.rays, 3))
    origins = center + radius * directions / np.linalg.norm(directions, axis=1, keepdims=True)
    targets = rng.uniform(lo, hi, size=(args.rays, 3))
    units = (targets - origins) / np.linalg.norm(targets - origins, axis=1, keepdims=True)
    (hit, t, _, _), t_ray = timed(model.raycast, origins, units)
    (hit_ref, t_ref, _, _), t_ray_ref = timed(without_cover.raycast, origins, units)
    (hit_np, t_np, _, _), t_ray_np = timed(numpy_steps.raycast, origins, units)
    both_ref = hit & hit_ref
    answer, t_o3d_ray = timed(scene.cast_rays, Tensor(np.hstack([origins, units]).astype(np.float32)))
    t_o3d = answer["t_hit"].numpy().astype(np.float64)
    o3d_hit = np.isfinite(t_o3d)
    both = hit & o3d_hit
    tolerance = 1e-3 * bundle.scale
    overshoot = np.mean(t[both] > t_o3d[both] + tolerance) if both.any() else 0.0
    report["raycast"] = dict(ours=len(origins) / t_ray, o3d=len(origins) / t_o3d_ray,
                             numpy_steps=len(origins) / t_ray_np,
                             same_as_numpy_steps=bool(np.array_equal(t, t_np, equal_nan=True)),
                             without_cover=len(origins) / t_ray_ref, same_hits=np.mean(hit == hit_ref),
                             dt_max=np.abs(t[both_ref] - t_ref[both_ref]).max() / bundle.scale if both_ref.any() else 0,
                             agreement=np.mean(hit == o3d_hit), overshoot=overshoot,
                             t_err_median=np.median(np.abs(t[both] - t_o3d[both])) / bundle.scale if both.any() else 0)

    # clearance, the robotics mix (issue 13): half uniform in the padded box, half surface samples + N(0, 0.02^2),
    # radii uniform in [0.01, 0.05] (normalised)
    half = len(uniform) // 2
    mix = np.vstack([uniform[:half], surface_samples(vertices, triangles, len(uniform) - half, rng)
                     + rng.normal(scale=0.02 * bundle.scale, size=(len(uniform) - half, 3))])
    spheres = np.column_stack([mix, rng.uniform(0.01, 0.05, size=len(mix)) * bundle.scale])
    (_, free), t_clear = timed(model.clearance, spheres)
    (_, free_ref), t_clear_ref = timed(without_cover.clearance, spheres)
    (clear_ours, _), _ = timed(model.clearance, spheres)
    (clear_ref, free_no_shortcut), t_clear_no_shortcut = timed(without_shortcut.clearance, spheres)
    (_, _), t_clear_again = timed(model.clearance, spheres)
    t_clear = min(t_clear, t_clear_again)
    (flags, margin), t_collision = timed(model.collision, spheres)
    # the references interleaved with the model's own runs, best of two each (this machine drifts between runs)
    (flags_nw, margin_nw), t_collision_nw = timed(without_witnesses.collision, spheres)
    (flags_small, margin_small), t_collision_small = timed(small_sphere_chunks.collision, spheres)
    (clear_small, free_small), t_clear_small = timed(small_sphere_chunks.clearance, spheres)
    (_, _), t_collision_again = timed(model.collision, spheres)
    (_, _), t_collision_nw_again = timed(without_witnesses.collision, spheres)
    (_, _), t_collision_small_again = timed(small_sphere_chunks.collision, spheres)
    (_, _), t_clear_small_again = timed(small_sphere_chunks.clearance, spheres)
    t_collision, t_collision_nw = min(t_collision, t_collision_again), min(t_collision_nw, t_collision_nw_again)
    t_collision_small, t_clear_small = min(t_collision_small, t_collision_small_again), min(t_clear_small,
                                                                                           t_clear_small_again)
    witnesses = model.certificates()["contact_witnesses"]
    exact, t_o3d_sdf = timed(scene.compute_signed_distance, Tensor(mix.astype(np.float32)))
    truly_free = exact.numpy() > spheres[:, 3]
    # the certificate is about the model: no certified sphere may hold a point where F <= 0 (checked on
    # samples in each of a subset); against the mesh a certified sphere may still disagree where the fit
    # errs or where Open3D's ray-parity sign does (an open mesh's holes)
    certified_spheres = np.flatnonzero(free | flags)
    checked = rng.choice(certified_spheres, size=min(len(certified_spheres), CERTIFICATE_CHECKS), replace=False)
    offsets = rng.normal(size=(len(checked), CERTIFICATE_SAMPLES, 3))
    offsets *= (rng.uniform(size=(len(checked), CERTIFICATE_SAMPLES, 1)) ** (1 / 3)
                / np.linalg.norm(offsets, axis=2, keepdims=True))
    offsets[:, 0] = 0.0
    inside = spheres[checked, None, :3] + spheres[checked, None, 3:] * offsets
    lowest = model.value(inside.reshape(-1, 3)).reshape(len(checked), -1).min(axis=1)
    report["clearance"] = dict(ours=rate(len(spheres), t_clear), without_cover=rate(len(spheres), t_clear_ref),
                               without_shortcut=rate(len(spheres), t_clear_no_shortcut),
                               same_as_no_shortcut=bool(np.array_equal(clear_ours, clear_ref)
                                                        and np.array_equal(free, free_no_shortcut)),
                               collision=rate(len(spheres), t_collision), o3d=rate(len(spheres), t_o3d_sdf),
                               collision_without_witnesses=rate(len(spheres), t_collision_nw),
                               collision_small_chunks=rate(len(spheres), t_collision_small),
                               clearance_small_chunks=rate(len(spheres), t_clear_small),
                               same_as_before=bool(np.array_equal(flags, flags_nw) and np.array_equal(margin, margin_nw)
                                                   and np.array_equal(flags, flags_small)
                                                   and np.array_equal(margin, margin_small)
                                                   and np.array_equal(clear_small, clear_ours)
                                                   and np.array_equal(free_small, free)),
                               witnesses=witnesses,
                               model_violations=int((lowest <= 0.0).sum()), checked=len(checked),
                               mesh_disagreements=int((free & ~truly_free).sum() + (flags & ~truly_free).sum()),
                               certified=np.mean(free[truly_free]), certified_ref=np.mean(free_ref[truly_free]),
                               same_flags=bool(np.array_equal(flags, free)))

    # detail field: grid vs kd-tree baseline, single thread, on the normalised near points
    x_near = (near - bundle.center) / bundle.scale
    grid = MultilevelDetail(bundle.centers, bundle.weights, bundle.levels, index="grid")
    tree = MultilevelDetail(bundle.centers, bundle.weights, bundle.levels, index="kdtree")
    sub = x_near[: min(len(x_near), 200_000)]
    (v_grid, g_grid), t_grid = timed(grid.evaluate, sub, gradient=True, repeat=2)
    (v_tree, g_tree), t_tree = timed(tree.evaluate, sub, gradient=True)
    _, t_grid_value = timed(grid.evaluate, sub, repeat=2)
    support = grid.support_mask(sub)
    report["detail"] = dict(grid=rate(len(sub), t_grid), tree=rate(len(sub), t_tree),
                            grid_value=rate(len(sub), t_grid_value),
                            max_diff=max(np.abs(v_grid - v_tree).max(), np.abs(g_grid - g_tree).max()),
                            support=np.mean(support), neighbours=grid.neighbour_count(sub[:20_000]).mean())

    flops_value = network_flops(build_value_only_network(bundle.network))
    flops_full = network_flops(bundle.network)
    gflops = gemm_rate()

    http = {}
    if not args.no_http:
        server = HttpBench(args.bundle, args.threads, args.chunk_points)
        try:
            server.warm()
            server.query("value", near32[:20000])
            server.query("raycast", np.hstack([origins[:100], units[:100]]))
            for name, data in (("value", uniform32), ("value_near", near32), ("gradient", near32)):
                _, seconds = timed(server.query, name.replace("_near", ""), data, repeat=2)
                http[name] = rate(len(data), seconds)
            server.infer_v2(near32[:20000], ("distance",))
            v2_value, seconds = timed(server.infer_v2, near32, ("distance",))
            http["v2_value_near"] = rate(len(near32), seconds)
            v2_both, seconds = timed(server.infer_v2, near32, ("distance", "gradient"))
            http["v2_gradient"] = rate(len(near32), seconds)
            v1_both = server.query("gradient", near32)
            notes.append("Open Inference Protocol answers equal /v1's: "
                         + str(bool(np.array_equal(v2_value["distance"], v1_both["distance"])
                                    and np.array_equal(v2_both["gradient"], v1_both["gradient"]))))
            _, seconds = timed(server.query, "closest-point", queries.astype(np.float32))
            http["closest"] = rate(len(queries), seconds)
            _, seconds = timed(server.query, "raycast", np.hstack([origins, units]))
            http["raycast"] = len(origins) / seconds
        finally:
            server.close()

    lines = render(args, bundle, report, http, notes, flops_value, flops_full, gflops, o3d_threads, o3d.__version__)
    text = "\n".join(lines) + "\n"
    print(text)
    if args.output:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(text)
    executor.shutdown()
    return 0


def render(args, bundle, report, http, notes, flops_value, flops_full, gflops, threads, o3d_version):
    u, n = report["uniform"], report["near"]
    cp, ray, det = report["closest"], report["raycast"], report["detail"]
    cl, cv = report["clearance"], report["cover"]

    def ratio(a, b):
        return f"{a / b:.2f}x" if b else "-"

    def http_cell(key, base):
        return f"{http[key]:.3f} ({http[key] / base:.0%})" if key in http else "-"

    lines = [
        "# Query benchmark",
        "",
        f"Bundle `{args.bundle}` ({bundle.centers.shape[0]} centres in {len(bundle.levels)} level(s): sigma "
        f"{' / '.join(f'{level.sigma:.4g}' for level in bundle.levels)} normalised, coarse first; kernel "
        f"{bundle.kernel}; K {bundle.lipschitz_bound:.3g}); mesh `{args.mesh}`. "
        f"{args.points:,} points per set, {args.closest_points:,} closest-point queries, {args.rays:,} rays, "
        f"{threads} threads (engine query threads; Open3D {o3d_version} uses the same cores), chunks of "
        f"{args.chunk_points} ({EngineConfig.march_chunk_points} for raycast and closest point, "
        f"{EngineConfig.sphere_chunk_points} for clearance and collision). Command: `python bench/query.py {args.bundle} {args.mesh} --points {args.points}`.",
        "",
        "Throughput in M points/s (rays: k rays/s). HTTP: binary transport (.npy in, .npz out, 250k rows per "
        "request) to a uvicorn server in the same process; percentage of in-process.",
        "",
        "| query | points | lipsdf in-process | lipsdf HTTP binary | Open3D | ratio to Open3D |",
        "| --- | --- | --- | --- | --- | --- |",
        f"| value | uniform | {u['value']:.3f} | {http_cell('value', u['value'])} | {u['o3d_sdf']:.3f} "
        f"(signed distance) | {ratio(u['value'], u['o3d_sdf'])} |",
        f"| value | near surface | {n['value']:.3f} | {http_cell('value_near', n['value'])} | {n['o3d_sdf']:.3f} | "
        f"{ratio(n['value'], n['o3d_sdf'])} |",
        f"| gradient | uniform | {u['gradient']:.3f} | - | {u['o3d_sdf']:.3f} (signed distance) | "
        f"{ratio(u['gradient'], u['o3d_sdf'])} |",
        f"| value, far-field shortcut off (reference) | uniform | {u['value_ref']:.3f} | - | - | "
        f"shortcut on: {ratio(u['value'], u['value_ref'])}, "
        f"{'same answers' if u['same_as_ref'] else 'ANSWERS DIFFER'} |",
        f"| gradient, far-field shortcut off (reference) | uniform | {u['gradient_ref']:.3f} | - | - | "
        f"shortcut on: {ratio(u['gradient'], u['gradient_ref'])} |",
        *[f"| {query}, {SESSION_27_CHUNK_ROWS}-row chunks (reference, before session 28) | {label} | "
          f"{points[query + '_small_chunks']:.3f} | - | - | {args.chunk_points}-row chunks: "
          f"{ratio(points[query], points[query + '_small_chunks'])} |"
          for query in ("value", "gradient") for label, points in (("uniform", u), ("near surface", n))],
        f"| gradient | near surface | {n['gradient']:.3f} | {http_cell('gradient', n['gradient'])} | "
        f"{n['o3d_sdf']:.3f} | {ratio(n['gradient'], n['o3d_sdf'])} |",
        f"| value, Open Inference Protocol (v2 infer, binary tensors) | near surface | - | "
        f"{http_cell('v2_value_near', n['value'])}, {ratio(http.get('v2_value_near', 0), http.get('value_near', 1))} of /v1 | - | - |",
        f"| value + gradient, Open Inference Protocol | near surface | - | "
        f"{http_cell('v2_gradient', n['gradient'])}, {ratio(http.get('v2_gradient', 0), http.get('gradient', 1))} of /v1 | - | - |",
        f"| closest point | near surface | {cp['ours']:.3f} | {http_cell('closest', cp['ours'])} | {cp['o3d']:.3f} | "
        f"{ratio(cp['ours'], cp['o3d'])} |",
        f"| closest point, secant steps from the query (descent) | same points | {cp['steps']['secant']['rate']:.3f} | - | - | "
        f"nearest search: {ratio(cp['ours'], cp['steps']['secant']['rate'])}; {cp['steps']['secant']['within']:.2%} within 1e-3 |",
        f"| closest point, Newton steps with gradients | same points | {cp['steps']['newton']['rate']:.3f} | - | - | "
        f"nearest search: {ratio(cp['ours'], cp['steps']['newton']['rate'])}; {cp['steps']['newton']['within']:.2%} within 1e-3 |",
        f"| closest point, every step bounded (reference) | same points | {cp['steps']['bounded']['rate']:.3f} | - | - | "
        f"nearest search: {ratio(cp['ours'], cp['steps']['bounded']['rate'])}; {cp['steps']['bounded']['within']:.2%} within 1e-3 |",
        f"| raycast | from a sphere around the box | {ray['ours'] / 1e3:.1f} k/s | "
        + (f"{http['raycast'] / 1e3:.1f} k/s ({http['raycast'] / ray['ours']:.0%})" if "raycast" in http else "-")
        + f" | {ray['o3d'] / 1e3:.1f} k/s | {ratio(ray['ours'], ray['o3d'])} |",
        f"| raycast, zero-set cover off (reference) | same rays | {ray['without_cover'] / 1e3:.1f} k/s | - | - | "
        f"cover on: {ratio(ray['ours'], ray['without_cover'])} |",
        f"| raycast, numpy march steps (reference), cover on | same rays | {ray['numpy_steps'] / 1e3:.1f} k/s | - | - | "
        f"compiled: {ratio(ray['ours'], ray['numpy_steps'])}, "
        f"{'same answers' if ray['same_as_numpy_steps'] else 'ANSWERS DIFFER'} |",
        f"| clearance | robotics mix | {cl['ours']:.3f} | - | {cl['o3d']:.3f} (signed distance) | "
        f"{ratio(cl['ours'], cl['o3d'])} |",
        f"| clearance, cover off (reference) | robotics mix | {cl['without_cover']:.3f} | - | - | "
        f"cover on: {ratio(cl['ours'], cl['without_cover'])} |",
        f"| clearance, far-field shortcut off (reference) | robotics mix | {cl['without_shortcut']:.3f} | - | - | "
        f"shortcut on: {ratio(cl['ours'], cl['without_shortcut'])}, "
        f"{'same answers' if cl['same_as_no_shortcut'] else 'ANSWERS DIFFER'} |",
        f"| clearance, {SESSION_27_CHUNK_ROWS}-sphere chunks (reference, before session 28) | robotics mix | "
        f"{cl['clearance_small_chunks']:.3f} | - | - | {EngineConfig.sphere_chunk_points}-sphere chunks: "
        f"{ratio(cl['ours'], cl['clearance_small_chunks'])} |",
        f"| collision (flags + margin) | robotics mix | {cl['collision']:.3f} | - | {cl['o3d']:.3f} | "
        f"{ratio(cl['collision'], cl['o3d'])} |",
        f"| collision, contact witnesses off (reference) | robotics mix | {cl['collision_without_witnesses']:.3f} | - "
        f"| - | witnesses on: {ratio(cl['collision'], cl['collision_without_witnesses'])} |",
        f"| collision, witnesses off, {SESSION_27_CHUNK_ROWS}-sphere chunks (reference, before session 28) | robotics "
        f"mix | {cl['collision_small_chunks']:.3f} | - | - | now: {ratio(cl['collision'], cl['collision_small_chunks'])}, "
        f"{'same answers' if cl['same_as_before'] else 'ANSWERS DIFFER'} |",
        "",
        "## Accuracy",
        "",
        f"- Closest point: {cp['within']:.2%} of near-surface queries land within 1e-3 (normalised) of the mesh "
        f"(p99 distance {cp['gap_p99']:.2e}); {cp['converged']:.2%} converged.",
        f"- Raycast: first-hit agreement with Open3D {ray['agreement']:.2%}; overshoot (t beyond Open3D's by more "
        f"than 1e-3 normalised) {ray['overshoot']:.3%}; median |t - t_Open3D| {ray['t_err_median']:.2e} normalised.",
        f"- Clearance (robotics mix: half uniform in the padded box, half surface samples + N(0, 0.02^2), radii "
        f"uniform in [0.01, 0.05], normalised): {cl['certified']:.1%} of the truly free spheres (Open3D signed "
        f"distance > r) certified free with the cover, {cl['certified_ref']:.1%} without; certificate violations "
        f"(a certified sphere holding a point with F <= 0, {CERTIFICATE_SAMPLES} samples in each of "
        f"{cl['checked']:,} certified spheres) {cl['model_violations']}; certified spheres that Open3D's signed "
        f"distance calls not free (the fit's error, or its ray-parity sign at an open mesh's holes, counted for "
        f"clearance and the flags) {cl['mesh_disagreements']}; collision flags equal clearance's: "
        f"{cl['same_flags']}.",
        f"- Raycast with the cover: hits equal the reference marcher's on {ray['same_hits']:.2%} of rays, largest "
        f"|t - t_reference| {ray['dt_max']:.1e} normalised.",
        f"- Zero-set cover: built in {cv['wall']:.2f} s, {cv['nodes']:,} nodes, {cv['free_leaves']:,} free and "
        f"{cv['crossed_leaves']:,} possibly crossed leaves (finest cell {cv['finest_cell']:.4f} normalised), "
        f"{cv['bytes'] / 2**20:.1f} MB.",
        f"- Contact witnesses: {cl['witnesses'].get('witnesses', 0):,} of {cl['witnesses'].get('lattice_points', 0):,} "
        f"lattice points of the crossed leaves, kept by {cl['witnesses'].get('leaves_with_witness', 0):,} leaves, "
        f"built in {cl['witnesses'].get('build_seconds', 0.0):.2f} s after the cover, "
        f"{cl['witnesses'].get('bytes', 0) / 2**20:.1f} MB.",
        *[f"- {note}" for note in notes],
        "",
        "## Detail field lookup (one thread, near-surface points, value and gradient)",
        "",
        "| index | M points/s |",
        "| --- | --- |",
        f"| numba uniform grid | {det['grid']:.3f} (value only {det['grid_value']:.3f}) |",
        f"| cKDTree.query_ball_point + numpy (baseline) | {det['tree']:.3f} |",
        "",
        f"Speed-up {det['grid'] / det['tree']:.1f}x; largest difference between the two {det['max_diff']:.1e} "
        f"(summation order); {det['support']:.1%} of these points lie in the support, which holds "
        f"{det['neighbours']:.1f} centres per point on average (all levels).",
        "",
        "## Network cost",
        "",
        f"MatMul FLOPs per point: {flops_value:,} for the value-only graph, {flops_full:,} for value and "
        f"gradient. Measured fp32 GEMM rate of one onnxruntime thread (8192 x 128 x 128 MatMul chain): "
        f"{gflops:.1f} GFLOP/s, so one thread could at best do {gflops * 1e9 / max(flops_value, 1) / 1e6:.3f} M "
        f"values/s and {gflops * 1e9 / max(flops_full, 1) / 1e6:.3f} M gradients/s.",
    ]
    return lines


if __name__ == "__main__":
    sys.exit(main())
