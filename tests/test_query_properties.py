"""Property-based: no query answers 5xx for any finite input, however far out; beyond the documented reach,
a 422 that names it. Runs the app in-process over a bundle with a detail field."""

from __future__ import annotations

import math

import numpy as np
import pytest
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lipsdf.service.api import create_app
from lipsdf.service.config import Settings
from lipsdf.service.core.engine import MAX_REACH_NORMALISED
from tests.service_fixtures import make_sphere_bundle, two_level_detail

CENTER = (1.0, -2.0, 0.5)
SCALE = 2.0


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    store = tmp_path_factory.mktemp("store")
    centers, weights, levels = two_level_detail()
    make_sphere_bundle(store / "m", center=CENTER, scale=SCALE, centers=centers, weights=weights, levels=levels)
    with TestClient(create_app(Settings(store=store, workers=0, query_threads=1))) as client:
        yield client


coordinate = st.one_of(st.floats(-1e308, 1e308, allow_nan=False, allow_infinity=False),
                       st.floats(-10.0, 10.0), st.sampled_from([0.0, -0.0, 1e-300, 3.4e38, -3.5e38, 1e16]))
vector = st.tuples(coordinate, coordinate, coordinate).map(list)
radius = st.one_of(st.floats(0.0, 1e308, allow_nan=False, allow_infinity=False), st.floats(0.0, 2.0))


def _bodies():
    points = st.lists(vector, min_size=1, max_size=4)
    return st.one_of(
        st.tuples(st.just("value"), points.map(lambda p: {"points": p})),
        st.tuples(st.just("gradient"), points.map(lambda p: {"points": p})),
        st.tuples(st.just("closest-point"), points.map(lambda p: {"points": p})),
        st.tuples(st.just("clearance"), st.lists(st.tuples(vector, radius).map(lambda s: s[0] + [s[1]]),
                                                   min_size=1, max_size=4).map(lambda s: {"spheres": s})),
        st.tuples(st.just("collision"), st.lists(st.tuples(vector, radius).map(lambda s: s[0] + [s[1]]),
                                                   min_size=1, max_size=4).map(lambda s: {"spheres": s})),
        st.tuples(st.just("sweep"), st.lists(st.tuples(vector, vector, radius).map(lambda s: s[0] + s[1] + [s[2]]),
                                               min_size=1, max_size=3).map(lambda s: {"segments": s})),
        st.tuples(st.just("raycast"), st.lists(st.tuples(vector, vector), min_size=1, max_size=3).map(
            lambda rays: {"origins": [o for o, _ in rays], "directions": [d for _, d in rays]})),
    )


def _within_reach(rows) -> bool:
    """Every point of every row (a segment's both ends) within the engine's reach."""
    return all(abs(value - c) / SCALE <= MAX_REACH_NORMALISED for row in rows
               for start in range(0, len(row) - 1 if len(row) in (4, 7) else 3, 3)
               for value, c in zip(row[start:start + 3], CENTER))


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(_bodies())
def test_no_query_answers_5xx(api, case):
    query, body = case
    response = api.post(f"/v1/models/m/{query}", json=body)
    assert response.status_code < 500, (query, body, response.text)
    rows = body.get("points") or body.get("spheres") or body.get("segments") or body.get("origins")
    directions_ok = "directions" not in body or all(any(v != 0.0 for v in d) for d in body["directions"])
    if response.status_code == 200:
        assert _within_reach(rows)
        values = [v for array in response.json().values() for v in np.ravel(np.array(array, dtype=object))]
        assert all(v is None or isinstance(v, bool) or math.isfinite(v) for v in values), response.text
    else:
        assert response.status_code == 422, response.text
        message = response.json()["error"]["message"]
        assert (not _within_reach(rows) and "reach" in message) or not directions_ok or "radii" in message, message


def test_the_float32_overflow_of_the_report_is_a_clear_422(api):
    """The schemathesis finding: finite in float64, not in float32."""
    body = {"points": [[137623911756654.0, 9.514294101078975e+201, -3.564787880930985e+180]]}
    for query in ("value", "gradient", "closest-point"):
        response = api.post(f"/v1/models/m/{query}", json=body)
        assert response.status_code == 422 and "world units" in response.json()["error"]["message"]
    near = {"points": [[CENTER[0] + 0.9e6 * SCALE, 0.0, 0.0]]}
    assert api.post("/v1/models/m/value", json=near).status_code == 200


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(_bodies())
def test_no_scene_query_answers_5xx(api, case):
    """The same bodies on a scene of the model twice (once turned and moved): no 5xx, finite answers, clear 422s."""
    if api.get("/v1/scenes/pair").status_code == 404:
        turned = {"translation": [0.5, 0.0, 0.0], "rotation": [math.cos(0.4), 0.0, math.sin(0.4), 0.0]}
        assert api.post("/v1/scenes", json={"id": "pair", "objects": [{"model": "m"},
                                                                      {"model": "m", "pose": turned}]}).status_code == 201
    query, body = case
    response = api.post(f"/v1/scenes/pair/{query}", json=body)
    assert response.status_code < 500, (query, body, response.text)
    if response.status_code == 200:
        values = [v for array in response.json().values() for v in np.ravel(np.array(array, dtype=object))]
        assert all(v is None or isinstance(v, (bool, int)) or math.isfinite(v) for v in values), response.text
        assert all(-1 <= k <= 1 for k in response.json()["object"])
    else:
        assert response.status_code == 422, response.text
        message = response.json()["error"]["message"]
        assert any(word in message for word in ("reach", "direction", "radii")), message
