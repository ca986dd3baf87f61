"""The SLL network, its explicit gradient and the ONNX export."""

import tempfile
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from lipsdf.worker.export import ExportError, build_onnx, onnx_session, verify_export
from lipsdf.worker.network import LipschitzSDF


def _random_network(groupsort: bool, seed: int = 0, layers: int = 5) -> LipschitzSDF:
    torch.manual_seed(seed)
    model = LipschitzSDF(layers=layers, width=24, groupsort=groupsort)
    with torch.no_grad():  # move away from the near-identity initialisation
        for layer in model.layers:
            layer.weight.mul_(3.0)
            layer.log_q.normal_()
            layer.bias.normal_()
    return model


@pytest.mark.parametrize("groupsort", [False, True])
def test_explicit_gradient_matches_autograd(groupsort):
    model = _random_network(groupsort)
    points = torch.randn(2000, 3, requires_grad=True)
    values = model(points)
    (autograd,) = torch.autograd.grad(values.sum(), points)
    explicit_values, explicit = model.value_and_gradient(points.detach())
    assert torch.allclose(explicit_values, values.detach(), atol=1e-6)
    assert torch.allclose(explicit, autograd, atol=1e-6)


@pytest.mark.parametrize("groupsort", [False, True])
def test_network_is_one_lipschitz(groupsort):
    model = _random_network(groupsort, seed=1)
    x = torch.randn(20000, 3) * 2
    y = x + torch.randn(20000, 3) * torch.rand(20000, 1)
    with torch.no_grad():
        ratio = (model(x) - model(y)).abs() / (x - y).norm(dim=1)
        _, gradient = model.value_and_gradient(x)
    assert ratio.max() <= 1.0 + 1e-5
    assert gradient.norm(dim=1).max() <= 1.0 + 1e-5
    # and it is not trivially contractive: some pair is stretched a fair amount
    assert ratio.max() > 0.05


@pytest.mark.parametrize("layers", [1, 2, 5])
@pytest.mark.parametrize("groupsort", [False, True])
def test_onnx_matches_torch(groupsort, layers):
    """Also with one layer (first and last at once) and two (no middle one): the graph's folded ends."""
    model = _random_network(groupsort, seed=2, layers=layers)
    network = build_onnx(model.export_arrays())
    report = verify_export(model, network, np.random.default_rng(0), count=20000)
    assert report["max_value_error"] <= 1e-5
    assert report["max_gradient_error"] <= 1e-5
    assert report["points_near_kinks"] < 0.05 * 20000
    points = np.random.default_rng(1).normal(size=(500, 3)).astype(np.float32)
    value, gradient = onnx_session(network).run(["value", "gradient"], {"points": points})
    assert value.shape == (500, 1) and gradient.shape == (500, 3)
    assert value.dtype == np.float32 and gradient.dtype == np.float32


def test_verify_export_refuses_a_different_graph():
    model = _random_network(False, seed=3)
    other = build_onnx(_random_network(False, seed=4).export_arrays())
    with pytest.raises(ExportError):
        verify_export(model, other, np.random.default_rng(0), count=2000)


def test_normalisers_are_baked_into_constants():
    import onnx

    model = _random_network(False, seed=5)
    graph = onnx.load_model_from_string(build_onnx(model.export_arrays())).graph
    assert [i.name for i in graph.input] == ["points"]
    # no op computes t at run time: the only matmul-like ops are per-layer products
    assert not any(node.op_type in {"Exp", "Abs", "ReduceSum", "Reciprocal"} for node in graph.node)


@pytest.mark.skipif(not hasattr(torch.optim, "Muon"), reason="torch.optim.Muon is the reference (torch >= 2.9)")
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float32, None], ids=["bf16", "float32", "auto"])
def test_batched_muon_takes_the_same_steps_as_torch_muon(dtype):
    from lipsdf.worker.muon import BatchedMuon

    torch.manual_seed(3)
    start = [torch.randn(32, 32) for _ in range(4)]
    mine = [torch.nn.Parameter(w.clone()) for w in start]
    reference = [torch.nn.Parameter(w.clone()) for w in start]
    ours = BatchedMuon(mine, lr=0.02, dtype=dtype)
    assert ours.dtype in (torch.bfloat16, torch.float32) and (dtype is None or ours.dtype == dtype)
    theirs = torch.optim.Muon(reference, lr=0.02, weight_decay=0.0)
    for _ in range(5):
        grads = [torch.randn(32, 32) for _ in range(4)]
        for p, q, g in zip(mine, reference, grads):
            p.grad, q.grad = g.clone(), g.clone()
        ours.step()
        theirs.step()
    for p, q, w in zip(mine, reference, start):
        moved = (q - w).norm()
        assert moved > 0.05
        # torch's bf16 Newton-Schulz: batched and one-by-one kernels, or float32, round differently
        assert (p - q).norm() < 0.02 * moved
    with pytest.raises(ValueError, match="one shape"):
        BatchedMuon([torch.nn.Parameter(torch.zeros(3, 3)), torch.nn.Parameter(torch.zeros(3, 4))])


@pytest.mark.parametrize("avx512_bf16, amx, expected", [(False, False, torch.float32), (True, False, torch.float32),
                                                          (True, True, torch.bfloat16)])
def test_orthogonalisation_dtype_follows_the_hardware_not_a_timing(monkeypatch, avx512_bf16, amx, expected):
    """The same CPU gets the same dtype on every call, so the same fit (a timing race used to flip it)."""
    from lipsdf.worker import muon

    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: avx512_bf16, raising=False)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: amx, raising=False)
    assert {muon.orthogonalisation_dtype("cpu") for _ in range(20)} == {expected}
    assert muon.orthogonalisation_dtype("cuda") == torch.bfloat16


def test_onnx_stores_each_weight_matrix_once():
    """The value and gradient branches share one copy of W per layer: about 4 bytes per parameter on disk."""
    model = LipschitzSDF(layers=6, width=64)
    network = build_onnx(model.export_arrays())
    parameters = sum(p.numel() for p in model.parameters())
    assert len(network) < 4 * parameters * 1.1 + 20_000
    graph = onnx.load_model_from_string(network).graph
    square = [t for t in graph.initializer if list(t.dims) == [64, 64]]
    assert len(square) == 6
    # and the session folds A = diag(t) W and B = 2 W: the optimised graph multiplies by constants only
    import onnxruntime as ort

    options = ort.SessionOptions()
    optimised = Path(tempfile.mkdtemp()) / "optimised.onnx"
    options.optimized_model_filepath = str(optimised)
    ort.InferenceSession(network, options, providers=["CPUExecutionProvider"])
    folded = onnx.load(str(optimised)).graph
    constants = {t.name for t in folded.initializer}
    assert not any(node.input and all(i in constants for i in node.input) for node in folded.node)
    assert sum(node.op_type in ("MatMul", "Gemm", "FusedGemm", "FusedMatMul") for node in folded.node) >= 6


def _square_products(network: bytes, width: int) -> int:
    """Products of the session's optimised graph by a constant (width, width) matrix."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    optimised = Path(tempfile.mkdtemp()) / "optimised.onnx"
    options.optimized_model_filepath = str(optimised)
    ort.InferenceSession(network, options, providers=["CPUExecutionProvider"])
    graph = onnx.load(str(optimised)).graph
    square = {t.name for t in graph.initializer if list(t.dims) == [width, width]}
    return sum(node.op_type in ("MatMul", "Gemm", "FusedGemm", "FusedMatMul") and bool(square.intersection(node.input))
               for node in graph.node)


@pytest.mark.parametrize("weights", ["float32", "float16"])
def test_onnx_graph_skips_the_products_the_function_does_not_need(weights):
    """6 layers: 10 full products a value (not 12: the first layer meets 3 input columns, the last folds
    into the head) and 20 with the gradient (not 23), whatever the weights' storage."""
    from lipsdf.service.core.engine import build_value_only_network

    model = LipschitzSDF(layers=6, width=64)
    model.round_weights_to_float16()
    network = build_onnx(model.export_arrays(), weights=weights)
    assert _square_products(network, 64) == 20
    assert _square_products(build_value_only_network(network), 64) == 10


def _folded_graph(network: bytes):
    import onnxruntime as ort

    options = ort.SessionOptions()
    optimised = Path(tempfile.mkdtemp()) / "optimised.onnx"
    options.optimized_model_filepath = str(optimised)
    ort.InferenceSession(network, options, providers=["CPUExecutionProvider"])
    return onnx.load(str(optimised)).graph


@pytest.mark.parametrize("groupsort", [False, True])
def test_float16_weights_store_the_rounded_network_in_half_the_bytes(groupsort):
    model = _random_network(groupsort, seed=6, layers=6)
    x = torch.randn(20000, 3) * 2
    with torch.no_grad():
        before = model(x)
    model.round_weights_to_float16()
    for layer in model.layers:
        assert torch.equal(layer.weight, layer.weight.half().float())
    with torch.no_grad():
        after = model(x)
        y = x + torch.randn(20000, 3) * torch.rand(20000, 1)
        ratio = (model(x) - model(y)).abs() / (x - y).norm(dim=1)
    # a different function, by about float16's rounding, and still 1-Lipschitz: t follows the rounded W
    assert 0.0 < (after - before).abs().max() < 1e-2
    assert ratio.max() <= 1.0 + 1e-5
    full, half = build_onnx(model.export_arrays()), build_onnx(model.export_arrays(), weights="float16")
    square = [t for t in onnx.load_model_from_string(half).graph.initializer if list(t.dims) == [24, 24]]
    assert len(square) == 6 and all(t.data_type == onnx.TensorProto.FLOAT16 for t in square)
    assert len(half) < len(full) - 6 * 24 * 24 * 2 * 0.95
    # the graph computes exactly the rounded network: the same outputs as float32 storage of the same values
    points = np.random.default_rng(2).normal(size=(5000, 3)).astype(np.float32) * 2
    outputs_full = onnx_session(full).run(["value", "gradient"], {"points": points})
    outputs_half = onnx_session(half).run(["value", "gradient"], {"points": points})
    assert np.array_equal(outputs_full[0], outputs_half[0]) and np.array_equal(outputs_full[1], outputs_half[1])
    report = verify_export(model, half, np.random.default_rng(0), count=20000)
    assert report["max_gradient_norm"] <= 1.0 + 1e-5
    # the Casts fold into float32 constants when a session loads the graph: no conversion per query
    folded = _folded_graph(half)
    assert not any(node.op_type == "Cast" and all(i in {t.name for t in folded.initializer} for i in node.input)
                   for node in folded.node)


def test_float16_storage_refuses_weights_it_would_round():
    model = _random_network(False, seed=7)
    with pytest.raises(ValueError, match="not exactly float16"):
        build_onnx(model.export_arrays(), weights="float16")
    with pytest.raises(ValueError, match="weights must be"):
        build_onnx(model.export_arrays(), weights="int8")
    with torch.no_grad():
        model.layers[1].weight[0, 0] = 1e5
    kept = [layer.weight.clone() for layer in model.layers]
    with pytest.raises(ValueError, match="float16's range"):
        model.round_weights_to_float16()
    assert all(torch.equal(layer.weight, w) for layer, w in zip(model.layers, kept))
