"""HTTP API through FastAPI's TestClient: every endpoint, both transports, every error status."""

from __future__ import annotations

import io
import os
import shutil
import zipfile

import numpy as np
import pytest
from fastapi.testclient import TestClient

from lipsdf.service.api import create_app
from lipsdf.service.config import Settings
from lipsdf.service.core.bundle import bundle_to_zip
from tests.service_fixtures import bumpy_detail, make_sphere_bundle, npy_bytes, read_npz

CENTER = np.array([1.0, -2.0, 0.5])
SCALE = 2.0
MAX_POINTS = 1000
NPY = {"content-type": "application/x-npy"}
NPY_NPZ = {"content-type": "application/x-npy", "accept": "application/x-npz"}


@pytest.fixture()
def store(tmp_path):
    root = tmp_path / "store"
    make_sphere_bundle(root / "sphere", center=CENTER, scale=SCALE)
    centers, weights, sigma = bumpy_detail(count=100)
    make_sphere_bundle(root / "bumpy", name="bumpy", center=CENTER, scale=SCALE, centers=centers, weights=weights,
                       sigma=sigma)
    return root


@pytest.fixture()
def api(store):
    settings = Settings(store=store, query_threads=2, max_points=MAX_POINTS, chunk_points=64,
                        max_request_bytes=200_000, max_upload_bytes=100_000)
    with TestClient(create_app(settings)) as client:
        yield client


@pytest.fixture(scope="module")
def warm_api(tmp_path_factory):
    """One server for the read-only comparisons, its certificates built once (each build takes seconds)."""
    root = tmp_path_factory.mktemp("warm") / "store"
    centers, weights, sigma = bumpy_detail(count=100)
    make_sphere_bundle(root / "bumpy", name="bumpy", center=CENTER, scale=SCALE, centers=centers, weights=weights,
                       sigma=sigma)
    settings = Settings(store=root, query_threads=2, max_points=MAX_POINTS, chunk_points=64,
                        max_request_bytes=200_000, max_upload_bytes=100_000)
    with TestClient(create_app(settings)) as client:
        yield client


def store_snapshot(root):
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def assert_error(response, status, code=None):
    assert response.status_code == status, response.text
    body = response.json()
    assert set(body) == {"error"} and set(body["error"]) == {"code", "message"}
    assert body["error"]["message"]
    if code:
        assert body["error"]["code"] == code


rng = np.random.default_rng(0)
POINTS = CENTER + rng.uniform(-1.5, 1.5, size=(40, 3))
DIRECTIONS = CENTER + rng.uniform(-0.5, 0.5, size=(40, 3)) - POINTS
DIRECTIONS[::4] = -DIRECTIONS[::4]  # some misses
SPHERES = np.column_stack([POINTS, rng.uniform(0, 0.5, size=40)])
SEGMENTS = np.column_stack([POINTS, POINTS + DIRECTIONS, rng.uniform(0, 0.3, size=40)])

QUERIES = {
    "value": ({"points": POINTS}, POINTS, {}),
    "gradient": ({"points": POINTS}, POINTS, {}),
    "closest-point": ({"points": POINTS}, POINTS, {"max_iterations": 30, "tolerance": 1e-6}),
    "raycast": ({"origins": POINTS, "directions": DIRECTIONS}, np.hstack([POINTS, DIRECTIONS]), {"max_distance": 5.0}),
    "clearance": ({"spheres": SPHERES}, SPHERES, {}),
    "collision": ({"spheres": SPHERES}, SPHERES, {}),
    "sweep": ({"segments": SEGMENTS}, SEGMENTS, {}),
}


def json_body(arrays, options):
    return {**{k: v.tolist() for k, v in arrays.items()}, **options}


def nulls_to_nan(values, like):
    """JSON values with null rows as NaN rows shaped like the binary output row."""
    return [np.full(like.shape[1:], np.nan) if v is None else v for v in values]


def test_health_and_docs(api):
    assert api.get("/healthz").json() == {"status": "ok"}
    assert api.get("/readyz").json() == {"status": "ready", "problems": {}}
    assert api.get("/docs").status_code == 200
    paths = api.get("/openapi.json").json()["paths"]
    assert "/v1/models/{model_id}/closest-point" in paths and "/v1/models" in paths


@pytest.mark.parametrize("page", ["/docs", "/redoc"])
def test_documentation_pages_work_offline(api, page):
    """Every asset of the documentation pages comes from this server: no CDN, so no blank page offline."""
    import re

    html = api.get(page).text
    referenced = re.findall(r"""(?:src|href|url)\s*[=:]\s*['"]([^'"]+)['"]""", html)
    assert any(url.endswith(".js") for url in referenced), referenced
    assert not re.search(r"https?://", html), re.findall(r"https?://[^\s'\"]+", html)
    for url in referenced:
        asset = api.get(url)
        assert asset.status_code == 200, url
        if url.endswith(".js"):
            assert len(asset.content) > 100_000, f"{url} is not the real bundle"


def test_listing_and_manifest(api, store):
    models = {m["id"]: m for m in api.get("/v1/models").json()["models"]}
    assert set(models) == {"sphere", "bumpy"}
    bumpy = models["bumpy"]
    assert bumpy["detail_count"] == 100 and bumpy["sigma_world"] == pytest.approx(bumpy["sigma_normalised"] * SCALE)
    assert bumpy["detail_levels"] == [{"sigma_normalised": bumpy["sigma_normalised"], "kernel": bumpy["kernel"],
                                       "count": 100}]
    assert bumpy["bounds_world"]["min"] == pytest.approx((CENTER - SCALE * 0.5).tolist())
    assert bumpy["lipschitz_bound"] > 1 and bumpy["sizes"]["network_bytes"] > 0
    manifest = api.get("/v1/models/bumpy").json()
    assert manifest["name"] == "bumpy" and manifest["detail"]["count"] == 100
    # New and hidden directories: picked up / ignored without a restart.
    shutil.copytree(store / "sphere", store / "copy")
    shutil.copytree(store / "sphere", store / ".staging-x")
    assert {m["id"] for m in api.get("/v1/models").json()["models"]} == {"sphere", "bumpy", "copy"}
    assert api.post("/v1/models/copy/value", json={"points": [[1.0, -2.0, 0.5]]}).json() == {"distance": [-1.0]}
    assert_error(api.get("/v1/models/.staging-x"), 422, "invalid_model_id")


@pytest.mark.parametrize("query", sorted(QUERIES))
def test_json_and_binary_agree(warm_api, query):
    api = warm_api
    arrays, rows, options = QUERIES[query]
    # certificates built first: one finishing between the requests would move a ray hit or a sweep's contact
    # within the tolerance, and the answers are compared exactly
    assert api.post("/v1/models/bumpy/warm", params={"wait_s": 60}).status_code == 200
    as_json = api.post(f"/v1/models/bumpy/{query}", json=json_body(arrays, options))
    assert as_json.status_code == 200, as_json.text
    binary = api.post(f"/v1/models/bumpy/{query}", content=npy_bytes(rows), headers=NPY_NPZ, params=options)
    assert binary.status_code == 200 and binary.headers["content-type"] == "application/x-npz"
    outputs = read_npz(binary.content)
    assert set(outputs) == set(as_json.json())
    for name, values in as_json.json().items():
        np.testing.assert_array_equal(np.asarray(nulls_to_nan(values, outputs[name]), dtype=outputs[name].dtype), outputs[name])
        assert len(outputs[name]) == len(rows)
    # float32 input and JSON output from a binary request
    single = api.post(f"/v1/models/bumpy/{query}", content=npy_bytes(rows.astype(np.float32)), headers=NPY,
                      params=options)
    assert single.status_code == 200 and single.headers["content-type"].startswith("application/json")


def test_query_values_are_right(api):
    body = api.post("/v1/models/sphere/value", json={"points": POINTS.tolist()}).json()
    np.testing.assert_allclose(body["distance"], np.linalg.norm(POINTS - CENTER, axis=1) - 1.0, atol=1e-6)
    rays = api.post("/v1/models/sphere/raycast", json={"origins": [[5.0, -2.0, 0.5], [5.0, -2.0, 0.5]],
                                                       "directions": [[-2.0, 0, 0], [2.0, 0, 0]]}).json()
    assert rays["hit"] == [True, False] and rays["t"][1] is None and rays["points"][1] is None
    assert rays["normals"][1] is None and rays["t"][0] == pytest.approx(3.0, abs=1e-5)
    assert rays["normals"][0] == pytest.approx([1.0, 0.0, 0.0], abs=1e-6)
    free = api.post("/v1/models/sphere/clearance", json={"spheres": [[4.0, -2.0, 0.5, 1.0], [4.0, -2.0, 0.5, 2.5]]})
    assert free.json()["certified_free"] == [True, False]
    assert free.json()["clearance"] == pytest.approx([1.0, -0.5], abs=1e-6)
    flags = api.post("/v1/models/sphere/collision", json={"spheres": [[4.0, -2.0, 0.5, 1.0], [4.0, -2.0, 0.5, 2.5]]})
    assert flags.json()["certified_free"] == [True, False]
    # the sphere's gap to the surface is 1.0: the certified margin is positive and never more than that
    assert 0.0 < flags.json()["margin"][0] <= 1.0 + 1e-6 and flags.json()["margin"][1] == 0.0


@pytest.mark.parametrize("query", sorted(QUERIES))
def test_empty_batches(api, query):
    arrays, rows, _ = QUERIES[query]
    body = api.post(f"/v1/models/sphere/{query}", json={k: [] for k in arrays}).json()
    assert all(v == [] for v in body.values())
    binary = api.post(f"/v1/models/sphere/{query}", content=npy_bytes(rows[:0]), headers=NPY_NPZ)
    assert all(len(v) == 0 for v in read_npz(binary.content).values())


def test_not_found(api):
    assert_error(api.post("/v1/models/nope/value", json={"points": []}), 404, "model_not_found")
    assert_error(api.get("/v1/models/nope"), 404, "model_not_found")
    assert_error(api.delete("/v1/models/nope"), 404, "model_not_found")
    assert_error(api.get("/v1/models/nope/bundle"), 404, "model_not_found")
    assert_error(api.get("/v1/nothing"), 404)


def test_too_large(api):
    many = np.zeros((MAX_POINTS + 1, 3))
    assert_error(api.post("/v1/models/sphere/value", content=npy_bytes(many), headers=NPY), 413, "payload_too_large")
    assert_error(api.post("/v1/models/sphere/value", json={"points": [[0, 0, 0]] * (MAX_POINTS + 1)}), 413)
    padded = b'{"points": [[0, 0, 0]]' + b" " * 200_000 + b"}"  # few points, body over max_request_bytes
    assert_error(api.post("/v1/models/sphere/value", content=padded, headers={"content-type": "application/json"}),
                 413)
    assert api.post("/v1/models/sphere/value", content=npy_bytes(many[:MAX_POINTS]), headers=NPY).status_code == 200


def test_unsupported_media_type(api):
    assert_error(api.post("/v1/models/sphere/value", content=b"1 2 3", headers={"content-type": "text/plain"}),
                 415, "unsupported_media_type")
    assert_error(api.post("/v1/models/sphere/value", content=b"{}"), 415)
    assert_error(api.post("/v1/models", content=b"PK", headers={"content-type": "application/zip"}), 415)


BAD_JSON = [
    ("value", b'{"points": [[0, 0]]}'),
    ("value", b'{"points": [[0, NaN, 0]]}'),
    ("value", b'{"points": [[0, Infinity, 0]]}'),
    ("value", b'{"points": [[0, 1e400, 0]]}'),
    ("value", b'{"points": [[0, "x", 0]]}'),
    ("value", b'{"points": [[0, 0, 0], [1, 1]]}'),
    ("value", b'{"points": 3}'),
    ("value", b'{"pts": [[0, 0, 0]]}'),
    ("value", b'{"points": [[0, 0, 0]], "tolerance": 1}'),
    ("value", b'[1, 2, 3]'),
    ("value", b'{"points": '),
    ("raycast", b'{"origins": [[0, 0, 0]], "directions": [[0, 0, 0]]}'),
    ("raycast", b'{"origins": [[0, 0, 0]], "directions": [[1, 0, 0], [1, 0, 0]]}'),
    ("raycast", b'{"origins": [[0, 0, 0]], "directions": [[1, 0, 0]], "max_distance": -1}'),
    ("raycast", b'{"origins": [[0, 0, 0]], "directions": [[1, 0, 0]], "max_distance": "far"}'),
    ("clearance", b'{"spheres": [[0, 0, 0, -1]]}'),
    ("clearance", b'{"spheres": [[0, 0, 0]]}'),
    ("collision", b'{"spheres": [[0, 0, 0, -1]]}'),
    ("sweep", b'{"segments": [[0, 0, 0, 1, 1, 1, -1]]}'),
    ("sweep", b'{"segments": [[0, 0, 0, 1, 1, 1]]}'),
    ("closest-point", b'{"points": [[0, 0, 0]], "max_iterations": 0}'),
    ("closest-point", b'{"points": [[0, 0, 0]], "max_iterations": 1.5}'),
    ("closest-point", b'{"points": [[0, 0, 0]], "max_iterations": true}'),
    ("closest-point", b'{"points": [[0, 0, 0]], "tolerance": -1e-3}'),
]


@pytest.mark.parametrize("query,body", BAD_JSON)
def test_invalid_json_requests(api, query, body):
    assert_error(api.post(f"/v1/models/sphere/{query}", content=body, headers={"content-type": "application/json"}),
                 422, "invalid_input")


def test_invalid_binary_requests(api):
    post = lambda body, query="value", params=None: api.post(f"/v1/models/sphere/{query}", content=body,  # noqa: E731
                                                              headers=NPY, params=params)
    assert_error(post(npy_bytes(np.zeros((2, 4)))), 422)
    assert_error(post(npy_bytes(np.zeros(3))), 422)
    assert_error(post(npy_bytes(np.zeros((2, 3), dtype=np.int64))), 422)
    assert_error(post(npy_bytes(np.array([[0.0, np.inf, 0.0]]))), 422)
    assert_error(post(npy_bytes(np.zeros((2, 3)))[:-5]), 422)
    assert_error(post(npy_bytes(np.zeros((2, 3))) + b"extra"), 422)
    assert_error(post(b"not an npy file at all"), 422)
    assert_error(post(b"\x93NUMPY"), 422)
    assert_error(post(npy_bytes(np.zeros((2, 6))), "raycast"), 422)  # zero-length directions
    assert_error(post(npy_bytes(np.array([[0, 0, 0, -1.0]])), "clearance"), 422)
    assert_error(post(npy_bytes(np.zeros((1, 3))), "closest-point", {"max_iterations": "many"}), 422)
    assert_error(post(npy_bytes(np.zeros((1, 3))), "closest-point", {"max_iterations": "0"}), 422)
    assert_error(post(npy_bytes(np.zeros((1, 3))), "value", {"tolerance": "1"}), 422)
    assert_error(post(npy_bytes(np.ones((1, 6))), "raycast", {"max_distance": "nan"}), 422)
    assert_error(api.post("/v1/models/sphere/value?tolerance=1", json={"points": []}), 422)
    # A good request afterwards is unaffected.
    np.testing.assert_allclose(post(npy_bytes(CENTER[None])).json()["distance"], [-1.0], atol=1e-6)


def test_fortran_order_and_big_endian_npy(api):
    rows = np.asfortranarray(POINTS[:5])
    expected = api.post("/v1/models/sphere/value", json={"points": POINTS[:5].tolist()}).json()
    assert api.post("/v1/models/sphere/value", content=npy_bytes(rows), headers=NPY).json() == expected
    swapped = POINTS[:5].astype(">f8")
    assert api.post("/v1/models/sphere/value", content=npy_bytes(swapped), headers=NPY).json() == expected


def upload(api, data, model_id=None):
    return api.post("/v1/models", files={"bundle": ("bundle.zip", data, "application/zip")},
                    data={"model_id": model_id} if model_id else None)


def test_download_upload_round_trip_and_replace(api, store):
    archive = api.get("/v1/models/bumpy/bundle")
    assert archive.status_code == 200 and archive.headers["content-type"] == "application/zip"
    created = upload(api, archive.content, "bumpy-copy")
    assert created.status_code == 201 and created.json()["id"] == "bumpy-copy"
    expected = api.post("/v1/models/bumpy/value", json={"points": POINTS.tolist()}).json()
    assert api.post("/v1/models/bumpy-copy/value", json={"points": POINTS.tolist()}).json() == expected
    # Replacing a model (here by the plain sphere) swaps it as a whole, and a loaded copy is reloaded.
    replaced = upload(api, api.get("/v1/models/sphere/bundle").content, "bumpy-copy")
    assert replaced.status_code == 200
    np.testing.assert_allclose(
        api.post("/v1/models/bumpy-copy/value", json={"points": POINTS.tolist()}).json()["distance"],
        np.linalg.norm(POINTS - CENTER, axis=1) - 1.0, atol=1e-6)
    # Without model_id the bundle's name is used.
    assert upload(api, archive.content).json()["id"] == "bumpy"
    assert api.delete("/v1/models/bumpy-copy").status_code == 204
    assert_error(api.post("/v1/models/bumpy-copy/value", json={"points": []}), 404)
    assert not [p for p in store.iterdir() if p.name.startswith(".")]


def rezip(files: dict[str, bytes]) -> bytes:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as archive:
        for name, data in files.items():
            archive.writestr(name, data)
    return buffer.getvalue()


def test_bad_uploads_leave_the_store_intact(api, store):
    good = bundle_to_zip(store / "bumpy")
    with zipfile.ZipFile(io.BytesIO(good)) as archive:
        files = {name: archive.read(name) for name in archive.namelist()}
    tampered = dict(files, **{"network.onnx": files["network.onnx"][:-1] + b"\x00"})
    before = store_snapshot(store)
    bad = {
        "truncated zip": (good[: len(good) // 2], "bumpy", 422),
        "tampered checksum": (rezip(tampered), "bumpy", 422),
        "traversal": (rezip({**files, "../evil.txt": b"x"}), "bumpy", 422),
        "nested traversal": (rezip({f"../{k}": v for k, v in files.items()}), "bumpy", 422),
        "missing file": (rezip({k: v for k, v in files.items() if k != "detail.npz"}), "bumpy", 422),
        "not a zip": (b"hello", "bumpy", 422),
        "bad id": (good, "../sphere", 422),
        "hidden id": (good, ".bumpy", 422),
        "too large": (good + b"\x00" * 100_000, "bumpy", 413),
    }
    for reason, (data, model_id, status) in bad.items():
        response = upload(api, data, model_id)
        assert response.status_code == status, (reason, response.text)
    assert_error(api.post("/v1/models", files={"other": ("x.zip", good)}), 422)
    assert store_snapshot(store) == before
    assert not (store.parent / "evil.txt").exists()
    assert api.get("/readyz").status_code == 200


def test_readyz_reports_a_broken_bundle(api, store):
    (store / "sphere" / "detail.npz").write_bytes(b"garbage")
    ready = api.get("/readyz")
    assert ready.status_code == 503 and "sphere" in ready.json()["problems"]
    assert_error(api.post("/v1/models/sphere/value", json={"points": [[0, 0, 0]]}), 500, "model_unavailable")
    assert api.post("/v1/models/bumpy/value", json={"points": [[0, 0, 0]]}).status_code == 200


def test_warm_at_start_loads_the_latest_models_before_the_first_request(store, caplog):
    (store / "broken").mkdir()
    (store / "broken" / "manifest.json").write_text("{not json")
    for age, model_id in enumerate(("broken", "bumpy", "sphere")):
        os.utime(store / model_id, (1.7e9 - age, 1.7e9 - age))
    settings = Settings(store=store, query_threads=2, warm_at_start=True, max_loaded_models=2)
    with caplog.at_level("WARNING", logger="lipsdf.service"), TestClient(create_app(settings)) as client:
        # max_loaded_models = 2 of the three bundles, the most recently written first: the broken one and bumpy
        for model_id, loaded in (("bumpy", True), ("sphere", False)):
            body = client.get(f"/v1/models/{model_id}/certificates").json()
            assert body["loaded"] is loaded and body["ready"] is loaded, body
        assert client.get("/readyz").status_code == 503  # the broken bundle is still reported, not hidden
    assert any("skipped broken" in record.getMessage() for record in caplog.records)
