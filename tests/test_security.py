"""Optional API keys (LIPSDF_API_KEYS): who gets in, what a refusal says, and that keys stay secret."""

from __future__ import annotations

import logging

import pytest
from fastapi.testclient import TestClient

from lipsdf.service.api import create_app
from lipsdf.service.api.security import key_matches, parse_api_keys
from lipsdf.service.config import Settings
from tests.service_fixtures import make_sphere_bundle

KEYS = ("first-key-0123456789", "second-key-abcdef")
POINTS = {"points": [[0.0, 0.0, 0.0], [2.0, 0.0, 0.0]]}


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    root = tmp_path_factory.mktemp("store")
    make_sphere_bundle(root / "sphere")
    return root


def client_for(store, **settings) -> TestClient:
    return TestClient(create_app(Settings(store=store, workers=0, query_threads=1, **settings)))


@pytest.fixture(scope="module")
def guarded(store):
    with client_for(store, api_keys=" , ".join(KEYS)) as client:
        yield client


def bearer(key: str) -> dict:
    return {"Authorization": f"Bearer {key}"}


def test_without_keys_everything_is_open(store):
    with client_for(store) as client:
        assert client.get("/v1/models").status_code == 200
        assert client.get("/metrics").status_code == 200


def test_healthz_needs_no_key(guarded):
    assert guarded.get("/healthz").status_code == 200


@pytest.mark.parametrize("path", ["/v1/models", "/v1/models/sphere", "/readyz", "/metrics", "/v1/jobs",
                                  "/openapi.json", "/docs", "/no/such/path"])
def test_every_other_endpoint_needs_a_key(guarded, path):
    response = guarded.get(path)
    assert response.status_code == 401
    assert response.headers["www-authenticate"] == "Bearer"


@pytest.mark.parametrize("key", KEYS)
def test_each_configured_key_works(guarded, key):
    assert guarded.get("/v1/models", headers=bearer(key)).status_code == 200
    response = guarded.post("/v1/models/sphere/value", json=POINTS, headers=bearer(key))
    assert response.status_code == 200
    assert response.json()["distance"] == pytest.approx([-0.5, 1.5])


@pytest.mark.parametrize("headers", [
    {},
    bearer("wrong"),
    bearer(KEYS[0][:-1]),                      # a prefix of a key
    bearer(KEYS[0] + "x"),                     # a key plus more
    {"Authorization": f"Basic {KEYS[0]}"},      # right key, wrong scheme
    {"Authorization": KEYS[0]},                # no scheme
    {"Authorization": "Bearer "},
    {"X-API-Key": KEYS[0]},
])
def test_every_failure_is_the_same_generic_401(guarded, headers):
    response = guarded.post("/v1/models/sphere/value", json=POINTS, headers=headers)
    assert response.status_code == 401
    assert response.json() == {"error": {"code": "unauthorized",
                                         "message": "a valid API key is required (Authorization: Bearer <key>)"}}


def test_bearer_scheme_is_case_insensitive(guarded):
    assert guarded.get("/v1/models", headers={"Authorization": f"bearer {KEYS[1]}"}).status_code == 200


def test_metrics_can_be_made_public(store):
    with client_for(store, api_keys=KEYS[0], metrics_public=True) as client:
        assert client.get("/metrics").status_code == 200
        assert client.get("/v1/models").status_code == 401


def test_keys_come_from_the_environment(store, monkeypatch):
    monkeypatch.setenv("LIPSDF_API_KEYS", KEYS[1])
    with TestClient(create_app(Settings(store=store, workers=0, query_threads=1))) as client:
        assert client.get("/v1/models").status_code == 401
        assert client.get("/v1/models", headers=bearer(KEYS[1])).status_code == 200


def test_keys_never_appear_in_settings_reprs_or_logs(store, caplog):
    settings = Settings(store=store, workers=0, query_threads=1, api_keys=",".join(KEYS))
    assert not any(key in repr(settings) or key in str(settings.model_dump()) for key in KEYS)
    with caplog.at_level(logging.DEBUG), TestClient(create_app(settings)) as client:
        client.get("/v1/models", headers=bearer(KEYS[0]))
        client.get("/v1/models", headers=bearer(KEYS[1] + "-wrong"))
    logged = caplog.text + " ".join(str(vars(record)) for record in caplog.records)
    assert "/v1/models" in logged  # the access log ran
    assert not any(key in logged for key in KEYS)


def test_parse_and_compare():
    assert parse_api_keys(" a, ,b ,") == (b"a", b"b")
    assert parse_api_keys("") == ()
    assert key_matches(b"b", (b"a", b"b"))
    assert not key_matches(b"", (b"a",))
    assert not key_matches(b"a", ())
