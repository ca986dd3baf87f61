"""GET /metrics (Prometheus) and the request ids and JSON log lines of every request."""

from __future__ import annotations

import io
import json
import logging
import time

import pytest
from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families

from lipsdf.service.api import create_app
from lipsdf.service.api.observability import JSONFormatter, RequestIdFilter, logging_config
from lipsdf.service.config import Settings
from tests.jobs_fixtures import spec
from tests.service_fixtures import make_sphere_bundle

VALUE_ROUTE = "/v1/models/{model_id}/value"


@pytest.fixture()
def client(tmp_path):
    make_sphere_bundle(tmp_path / "sphere")
    make_sphere_bundle(tmp_path / "other", name="other")
    with TestClient(create_app(Settings(store=tmp_path, workers=0, query_threads=1))) as client:
        yield client


def scrape(client) -> dict[tuple[str, tuple], float]:
    """Every sample of /metrics as {(name, sorted labels): value}."""
    response = client.get("/metrics")
    assert response.status_code == 200
    assert response.headers["content-type"].startswith("text/plain")
    return {(sample.name, tuple(sorted(sample.labels.items()))): sample.value
            for family in text_string_to_metric_families(response.text) for sample in family.samples}


def sample(samples, name, **labels) -> float:
    return samples.get((name, tuple(sorted(labels.items()))), 0.0)


def test_requests_by_route_and_status_with_latency(client):
    before = scrape(client)
    for _ in range(3):
        assert client.post("/v1/models/sphere/value", json={"points": [[0, 0, 0]]}).status_code == 200
    assert client.post("/v1/models/sphere/value", json={"points": [[0, 0]]}).status_code == 422
    assert client.post("/v1/models/nothing/value", json={"points": [[0, 0, 0]]}).status_code == 404
    assert client.get("/no/such/page").status_code == 404
    after = scrape(client)

    def delta(name, **labels):
        return sample(after, name, **labels) - sample(before, name, **labels)

    # Labelled by the route template, not the path, so model ids do not make new series.
    assert delta("lipsdf_http_requests_total", route=VALUE_ROUTE, method="POST", status="200") == 3
    assert delta("lipsdf_http_requests_total", route=VALUE_ROUTE, method="POST", status="422") == 1
    assert delta("lipsdf_http_requests_total", route=VALUE_ROUTE, method="POST", status="404") == 1
    assert delta("lipsdf_http_requests_total", route="unmatched", method="GET", status="404") == 1
    assert delta("lipsdf_http_request_duration_seconds_count", route=VALUE_ROUTE, method="POST") == 5
    assert delta("lipsdf_http_request_duration_seconds_bucket", route=VALUE_ROUTE, method="POST", le="+Inf") == 5
    assert delta("lipsdf_http_request_duration_seconds_sum", route=VALUE_ROUTE, method="POST") > 0


def test_points_per_query_type(client):
    before = scrape(client)
    client.post("/v1/models/sphere/value", json={"points": [[0, 0, 0]] * 7})
    client.post("/v1/models/sphere/gradient", json={"points": [[1, 0, 0]] * 2})
    client.post("/v1/models/sphere/raycast", json={"origins": [[-2, 0, 0]] * 3, "directions": [[1, 0, 0]] * 3})
    client.post("/v1/models/sphere/clearance", json={"spheres": [[2, 0, 0, 0.1]]})
    client.post("/v1/models/sphere/value", json={"points": [[0, 0]]})  # refused: not counted
    after = scrape(client)
    for query, count in {"value": 7, "gradient": 2, "raycast": 3, "clearance": 1}.items():
        assert sample(after, "lipsdf_query_points_total", query=query) - \
            sample(before, "lipsdf_query_points_total", query=query) == count


def test_models_loaded_and_stored(client):
    samples = scrape(client)
    assert sample(samples, "lipsdf_models_stored") == 2
    assert sample(samples, "lipsdf_models_loaded") == 0
    client.post("/v1/models/other/value", json={"points": [[0, 0, 0]]})
    assert sample(scrape(client), "lipsdf_models_loaded") == 1


def test_points_in_flight_and_large_requests_waiting(client):
    samples = scrape(client)
    assert sample(samples, "lipsdf_query_points_in_flight") == 0
    assert sample(samples, "lipsdf_large_requests_waiting") == 0
    with client.app.state.admission.admit(1234):  # another request's work in flight
        assert sample(scrape(client), "lipsdf_query_points_in_flight") == 1234


def test_job_counts_and_fit_durations(client):
    queue = client.app.state.jobs.queue
    for index in range(3):
        queue.submit(spec(model_id=f"m{index}", fingerprint=f"f{index}"))
    job, lease = queue.claim("test-worker", lease_s=60)
    time.sleep(0.05)
    assert queue.complete(lease)
    samples = scrape(client)
    assert sample(samples, "lipsdf_jobs", state="queued") == 2
    assert sample(samples, "lipsdf_jobs", state="succeeded") == 1
    assert sample(samples, "lipsdf_jobs", state="running") == 0
    assert sample(samples, "lipsdf_fit_duration_seconds_count", outcome="succeeded") == 1
    assert sample(samples, "lipsdf_fit_duration_seconds_sum", outcome="succeeded") >= 0.05
    # Each finished fit is counted once, however often it is scraped.
    assert sample(scrape(client), "lipsdf_fit_duration_seconds_count", outcome="succeeded") == 1


def test_request_id_is_echoed_or_generated(client):
    assert client.get("/healthz", headers={"X-Request-ID": "trace-42.a:b_c"}).headers["x-request-id"] == \
        "trace-42.a:b_c"
    generated = {client.get("/healthz").headers["x-request-id"] for _ in range(2)}
    assert len(generated) == 2 and all(len(value) == 32 for value in generated)
    # An id that could forge log lines or headers is replaced, not echoed.
    replaced = client.get("/healthz", headers={"X-Request-ID": "bad id\twith spaces"}).headers["x-request-id"]
    assert replaced != "bad id\twith spaces" and len(replaced) == 32
    assert "x-request-id" in client.post("/v1/models/nothing/value", json={"points": []}).headers


def test_access_log_is_one_json_line_with_the_request_id(client):
    stream = io.StringIO()
    handler = logging.StreamHandler(stream)
    handler.setFormatter(JSONFormatter())
    handler.addFilter(RequestIdFilter())
    logger = logging.getLogger("lipsdf.access")
    logger.addHandler(handler)
    old_level = logger.level
    logger.setLevel(logging.INFO)
    try:
        client.post("/v1/models/sphere/value", json={"points": [[0, 0, 0]]}, headers={"X-Request-ID": "req-7"})
    finally:
        logger.removeHandler(handler)
        logger.setLevel(old_level)
    lines = [json.loads(line) for line in stream.getvalue().splitlines()]
    assert len(lines) == 1
    entry = lines[0]
    assert entry["request_id"] == "req-7"
    assert entry["level"] == "info" and entry["logger"] == "lipsdf.access"
    assert entry["method"] == "POST" and entry["path"] == "/v1/models/sphere/value"
    assert entry["route"] == VALUE_ROUTE and entry["status"] == 200 and entry["duration_ms"] > 0


def test_logging_config_formats():
    for log_format, formatter in (("json", {"()": JSONFormatter}), ("text", None)):
        config = logging_config(log_format, "warning")
        assert config["handlers"]["default"]["filters"] == ["request_id"]
        assert config["loggers"]["lipsdf"]["level"] == "WARNING"
        if formatter:
            assert config["formatters"]["default"] == formatter
        else:
            assert "%(request_id)s" in config["formatters"]["default"]["format"]
