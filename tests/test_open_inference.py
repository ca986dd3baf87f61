"""The Open Inference Protocol (KServe v2) through the stock tritonclient, against /v1 on the same server."""

from __future__ import annotations

import io

import httpx
import numpy as np
import pytest
import tritonclient.http as triton
from tritonclient.utils import InferenceServerException

from lipsdf.service.api import create_app
from lipsdf.service.api.open_inference import infer
from lipsdf.service.config import Settings
from tests.service_fixtures import make_sphere_bundle, running_server, two_level_detail

CENTER = np.array([0.5, -1.0, 2.0])
SCALE = 1.5
KEY = "k" * 32
MAX_POINTS = 5000


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    store = tmp_path_factory.mktemp("store")
    centers, weights, levels = two_level_detail()
    make_sphere_bundle(store / "ball", name="ball", center=CENTER, scale=SCALE, centers=centers, weights=weights,
                       levels=levels)
    settings = Settings(store=store, query_threads=2, workers=0, max_points=MAX_POINTS, api_keys=KEY)
    with running_server(create_app(settings)) as url:
        yield url


@pytest.fixture(scope="module")
def client(server):
    with triton.InferenceServerClient(server.removeprefix("http://"), verbose=False) as handle:
        yield handle


# a fresh dict per call: tritonclient adds its own headers to the one it is given
AUTH = {"Authorization": f"Bearer {KEY}"}


def _points(n: int = 700, seed: int = 0) -> np.ndarray:
    return CENTER + SCALE * np.random.default_rng(seed).uniform(-0.8, 0.8, size=(n, 3))


def _v1(server: str, query: str, points: np.ndarray) -> dict:
    buffer = io.BytesIO()
    np.save(buffer, points)
    response = httpx.post(f"{server}/v1/models/ball/{query}", content=buffer.getvalue(),
                          headers={"content-type": "application/x-npy", "accept": "application/x-npz", **AUTH})
    assert response.status_code == 200, response.text
    with np.load(io.BytesIO(response.content), allow_pickle=False) as arrays:
        return {name: arrays[name] for name in arrays.files}


def test_health_and_metadata(client):
    assert client.is_server_live(headers=dict(AUTH)) and client.is_server_ready(headers=dict(AUTH))
    assert client.is_model_ready("ball", headers=dict(AUTH))
    assert "binary_tensor_data" in client.get_server_metadata(headers=dict(AUTH))["extensions"]
    metadata = client.get_model_metadata("ball", headers=dict(AUTH))
    assert metadata["name"] == "ball"
    assert [(t["name"], t["shape"]) for t in metadata["inputs"]] == [("points", [-1, 3])]
    assert {t["name"]: t["shape"] for t in metadata["outputs"]} == {"distance": [-1], "gradient": [-1, 3]}


@pytest.mark.parametrize("datatype", ["FP32", "FP64"])
@pytest.mark.parametrize("binary", [True, False])
def test_infer_equals_value_and_gradient_bit_for_bit(client, server, datatype, binary):
    points = _points().astype(np.float32 if datatype == "FP32" else np.float64)
    tensor = triton.InferInput("points", list(points.shape), datatype)
    tensor.set_data_from_numpy(points, binary_data=binary)
    outputs = [triton.InferRequestedOutput(name, binary_data=binary) for name in ("distance", "gradient")]
    result = client.infer("ball", [tensor], outputs=outputs, headers=dict(AUTH))
    expected = _v1(server, "gradient", points.astype(np.float64))
    value_only = _v1(server, "value", points.astype(np.float64))
    np.testing.assert_array_equal(result.as_numpy("distance"), expected["distance"])
    np.testing.assert_array_equal(result.as_numpy("distance"), value_only["distance"])
    np.testing.assert_array_equal(result.as_numpy("gradient"), expected["gradient"])
    assert result.as_numpy("distance").dtype == np.float64 and result.get_response()["model_name"] == "ball"


def test_only_the_requested_outputs_are_computed(client, server):
    points = _points(50)
    tensor = triton.InferInput("points", [50, 3], "FP64")
    tensor.set_data_from_numpy(points)
    result = client.infer("ball", [tensor], outputs=[triton.InferRequestedOutput("distance")], headers=dict(AUTH))
    assert [o["name"] for o in result.get_response()["outputs"]] == ["distance"]
    assert result.as_numpy("gradient") is None

    class Recorder:
        calls: list = []

        def value(self, p):
            self.calls.append("value")
            return np.zeros(len(p))

        def gradient(self, p):
            self.calls.append("gradient")
            return np.zeros(len(p)), np.zeros((len(p), 3))

    recorder = Recorder()
    assert set(infer(recorder, points, {"distance": True})) == {"distance"} and recorder.calls == ["value"]
    assert set(infer(recorder, points, {"gradient": False})) == {"gradient"} and recorder.calls[-1] == "gradient"


def test_errors_use_the_protocols_shape(client, server):
    with pytest.raises(InferenceServerException, match="nope"):
        client.get_model_metadata("nope", headers=dict(AUTH))
    assert not client.is_model_ready("nope", headers=dict(AUTH))
    bad = [
        ({"inputs": [{"name": "points", "datatype": "FP32", "shape": [2, 2], "data": [1, 2, 3, 4]}]}, "shape"),
        ({"inputs": [{"name": "xyz", "datatype": "FP32", "shape": [1, 3], "data": [1, 2, 3]}]}, "unknown input"),
        ({"inputs": [{"name": "points", "datatype": "INT8", "shape": [1, 3], "data": [1, 2, 3]}]}, "FP32"),
        ({"inputs": [{"name": "points", "datatype": "FP64", "shape": [2, 3], "data": [1, 2, 3]}]}, "6 numbers"),
        ({"inputs": [{"name": "points", "datatype": "FP64", "shape": [1, 3], "data": [1, "nan", 3]}]}, "finite|NaN"),
        ({"inputs": [{"name": "points", "datatype": "FP64", "shape": [1, 3], "data": [1, 2, 3]}],
          "outputs": [{"name": "normal"}]}, "unknown output"),
        ({"inputs": [{"name": "points", "datatype": "FP64", "shape": [MAX_POINTS + 1, 3],
                      "data": [0.0] * (3 * MAX_POINTS + 3)}]}, "limit"),
    ]
    for body, reason in bad:
        response = httpx.post(f"{server}/v2/models/ball/infer", json=body, headers=dict(AUTH))
        assert response.status_code in (400, 413), response.text
        error = response.json()["error"]
        assert isinstance(error, str) and __import__("re").search(reason, error), (reason, error)
    truncated = httpx.post(f"{server}/v2/models/ball/infer", headers={**AUTH, "Inference-Header-Content-Length": "9"},
                           content=b'{"inputs": [')
    assert truncated.status_code == 400 and isinstance(truncated.json()["error"], str)
    short = b'{"inputs": [{"name": "points", "datatype": "FP32", "shape": [2, 3], "parameters": {"binary_data_size": 24}}]}'
    response = httpx.post(f"{server}/v2/models/ball/infer", content=short + b"\0" * 12,
                          headers={**AUTH, "Inference-Header-Content-Length": str(len(short))})
    assert response.status_code == 400 and "binary_data_size" in response.json()["error"]
    missing = httpx.post(f"{server}/v2/models/nope/infer", json={}, headers=dict(AUTH))
    assert missing.status_code == 404 and isinstance(missing.json()["error"], str)


def test_api_keys_apply_as_on_v1(server):
    response = httpx.get(f"{server}/v2/models/ball")
    assert response.status_code == 401 and isinstance(response.json()["error"], str)
    assert httpx.get(f"{server}/v1/models").status_code == 401
    with triton.InferenceServerClient(server.removeprefix("http://")) as anonymous:
        with pytest.raises(InferenceServerException):
            anonymous.get_model_metadata("ball")
