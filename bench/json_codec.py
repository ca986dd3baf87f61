"""What a JSON query costs the server to parse and to answer: the standard library against orjson.

    python bench/json_codec.py

For bodies of 1, 100 and 1000 points: parsing (``json.loads`` then ``np.asarray``, session 11's path, against
``orjson.loads``, today's) and answering a value and a gradient query (lists through starlette's
``JSONResponse``, session 11's, against the array written by orjson, today's ``render_response``), in one process,
best of five, microseconds per request. Both answers are checked to decode to the same numbers.
"""

from __future__ import annotations

import json
import time

import numpy as np
import orjson
from fastapi.responses import JSONResponse

from lipsdf.service.api import transport

REPEATS = 5


def _best_us(function, calls: int) -> float:
    best = np.inf
    for _ in range(REPEATS):
        started = time.perf_counter()
        for _ in range(calls):
            function()
        best = min(best, (time.perf_counter() - started) / calls)
    return best * 1e6


def _session11_render(outputs: dict[str, np.ndarray]) -> bytes:
    return JSONResponse({name: array.tolist() for name, array in outputs.items()}).body


def main() -> int:
    rng = np.random.default_rng(0)
    print("| points | parse: json + np.asarray us | parse: orjson us | value answer: JSONResponse us | "
          "value answer: orjson us | gradient answer: JSONResponse us | gradient answer: orjson us |")
    print("|---|---|---|---|---|---|---|")
    for count in (1, 100, 1000):
        body = json.dumps({"points": rng.uniform(-1, 1, size=(count, 3)).tolist()}).encode()
        value = {"distance": rng.normal(size=count)}
        gradient = {"distance": rng.normal(size=count), "gradient": rng.normal(size=(count, 3))}
        for outputs in (value, gradient):
            assert json.loads(transport.render_response(outputs, False, None).body) == json.loads(_session11_render(outputs))
        calls = max(20, 20_000 // count)
        row = [
            _best_us(lambda: np.asarray(json.loads(body)["points"], dtype=np.float64), calls),
            _best_us(lambda: np.asarray(orjson.loads(body)["points"], dtype=np.float64), calls),
            _best_us(lambda: _session11_render(value), calls),
            _best_us(lambda: transport.render_response(value, False, None).body, calls),
            _best_us(lambda: _session11_render(gradient), calls),
            _best_us(lambda: transport.render_response(gradient, False, None).body, calls),
        ]
        print(f"| {count} | " + " | ".join(f"{us:.0f}" for us in row) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
