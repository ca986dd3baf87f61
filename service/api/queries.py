"""The seven query endpoints as data: inputs, options, engine call, outputs.

``QUERIES`` are the model queries (``/v1/models/{id}/<path>``); ``SCENE_QUERIES``
the same on scenes (``/v1/scenes/{id}/<path>``), with one more output, ``object``.

Each query takes its arrays from a JSON object (one key per array) or, in
the binary transport, from one .npy array whose columns are the JSON arrays
side by side (raycast: origin and direction, 6 columns). Options come from
the JSON body, or from query parameters in the binary transport.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, create_model

from lipsdf.service.core.engine import SdfModel
from lipsdf.service.core.errors import InvalidInput

Vector3 = list[float]


@dataclass(frozen=True)
class QuerySpec:
    """One ``POST /v1/models/{id}/<path>`` query.

    Attributes
    ----------
    path : str
    summary : str
    inputs : dict
      JSON key -> number of columns, in the order the .npy columns hold them.
    options : dict
      Option name -> type (int or float) for parsing query parameters.
    call : callable
      ``call(target, arrays, options)``: the engine's answer (an array or a
      tuple of arrays, in the order of ``outputs``); the target is an
      ``SdfModel`` or a ``SceneField``.
    outputs : tuple of str
      Output names, in the order ``call`` returns them.
    request_model, response_model : pydantic models (for the OpenAPI docs).
    present : str, optional
      The flag output whose false rows are null in JSON (raycast's misses).
    """

    path: str
    summary: str
    inputs: dict[str, int]
    options: dict[str, type]
    call: Callable[[SdfModel, dict, dict], np.ndarray | tuple[np.ndarray, ...]]
    outputs: tuple[str, ...]
    request_model: type[BaseModel]
    response_model: type[BaseModel]
    present: str | None = None

    def run(self, target, arrays: dict, options: dict) -> tuple[dict[str, np.ndarray], np.ndarray | None]:
        """(outputs by name, the rows present or None) of the query on ``target``."""
        answer = self.call(target, arrays, options)
        answer = answer if isinstance(answer, tuple) else (answer,)
        outputs = dict(zip(self.outputs, answer, strict=True))
        return outputs, (outputs[self.present] if self.present else None)

    @property
    def columns(self) -> int:
        return sum(self.inputs.values())

    def split_binary(self, array: np.ndarray) -> dict[str, np.ndarray]:
        """The named input arrays from the .npy array's column blocks."""
        arrays, start = {}, 0
        for name, width in self.inputs.items():
            arrays[name] = array[:, start:start + width]
            start += width
        return arrays

    def parse_query_options(self, params) -> dict:
        """Options from query-string values (binary transport)."""
        options = {}
        for name, raw in params.items():
            kind = self.options.get(name)
            if kind is None:
                raise InvalidInput(f"unknown option {name!r} for {self.path} (options: {sorted(self.options) or 'none'})")
            try:
                options[name] = kind(raw)
            except ValueError:
                raise InvalidInput(f"option {name} must be {'an integer' if kind is int else 'a number'}, "
                                   f"got {raw!r}") from None
        return options

    def split_json(self, payload: dict) -> tuple[dict, dict]:
        """(input arrays as parsed JSON, options) from a JSON body; unknown keys are refused."""
        missing = [name for name in self.inputs if name not in payload]
        if missing:
            raise InvalidInput(f"missing {', '.join(repr(m) for m in missing)} in the JSON body")
        unknown = sorted(set(payload) - set(self.inputs) - set(self.options))
        if unknown:
            raise InvalidInput(f"unknown option(s) {unknown} for {self.path} (options: {sorted(self.options) or 'none'})")
        arrays = {name: payload[name] for name in self.inputs}
        options = {name: payload[name] for name in self.options if name in payload}
        return arrays, options


class PointsRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    points: list[Vector3] = Field(description="Query points, world coordinates.")


class ClosestPointRequest(PointsRequest):
    max_iterations: int | None = Field(None, description="Steps per point (default 64).")
    tolerance: float | None = Field(None, description="World units on |F| for convergence (default 1e-5 * scale).")


class RaycastRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    origins: list[Vector3] = Field(description="Ray origins, world coordinates.")
    directions: list[Vector3] = Field(description="Ray directions (any non-zero length).")
    max_distance: float | None = Field(None, description="World units along the normalised direction.")
    tolerance: float | None = Field(None, description="World units on |F| at a hit (default 1e-5 * scale).")


class ClearanceRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    spheres: list[list[float]] = Field(description="[x, y, z, radius] per sphere, world units, radius >= 0.")


class SweepRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    segments: list[list[float]] = Field(description="[x0, y0, z0, x1, y1, z1, radius] per moving sphere, world units.")


class ValueResponse(BaseModel):
    distance: list[float] = Field(description="F, world units, negative inside.")


class GradientResponse(ValueResponse):
    gradient: list[Vector3] = Field(description="grad F (unit-free).")


class ClosestPointResponse(BaseModel):
    points: list[Vector3] = Field(description="Closest points on F = 0, world coordinates.")
    distance: list[float] = Field(description="F at the query points, world units.")
    converged: list[bool] = Field(description="|F(point)| <= tolerance.")


class RaycastResponse(BaseModel):
    hit: list[bool]
    t: list[float | None] = Field(description="World distance along the normalised direction; null for misses.")
    points: list[Vector3 | None] = Field(description="Hit points, world; null for misses.")
    normals: list[Vector3 | None] = Field(description="Unit normals (grad F direction); null for misses.")


class ClearanceResponse(BaseModel):
    clearance: list[float] = Field(description="F(centre) - radius, world units.")
    certified_free: list[bool] = Field(description="True only if the closed sphere provably misses the model.")


class CollisionResponse(BaseModel):
    certified_free: list[bool] = Field(description="True only if the closed sphere provably misses the model.")
    margin: list[float] = Field(description="World units, >= 0: a certified lower bound on the gap between the "
                                            "sphere and the surface where certified_free, 0 elsewhere.")


class SweepResponse(BaseModel):
    certified_free: list[bool] = Field(description="True only if no sphere along the whole segment touches the "
                                                   "model or lies inside it.")
    t_contact: list[float | None] = Field(description="Where not free: the first parameter in [0, 1] from which "
                                                      "the sphere may touch; null where free.")
    clearance: list[float | None] = Field(description="Where free: a certified lower bound on the smallest gap "
                                                      "between the moving sphere and the surface, world units; "
                                                      "null elsewhere.")


def _value(target, arrays, options):
    return target.value(arrays["points"])


def _gradient(target, arrays, options):
    return target.gradient(arrays["points"])


def _closest_point(target, arrays, options):
    return target.closest_point(arrays["points"], **options)


def _raycast(target, arrays, options):
    return target.raycast(arrays["origins"], arrays["directions"], **options)


def _clearance(target, arrays, options):
    return target.clearance(arrays["spheres"])


def _sweep(target, arrays, options):
    return target.sweep(arrays["segments"])


def _collision(target, arrays, options):
    return target.collision(arrays["spheres"])


QUERIES = (
    QuerySpec("value", "Signed distance F", {"points": 3}, {}, _value, ("distance",), PointsRequest, ValueResponse),
    QuerySpec("gradient", "F and its gradient", {"points": 3}, {}, _gradient, ("distance", "gradient"),
              PointsRequest, GradientResponse),
    QuerySpec("closest-point", "Closest points on the surface", {"points": 3},
              {"max_iterations": int, "tolerance": float}, _closest_point, ("points", "distance", "converged"),
              ClosestPointRequest, ClosestPointResponse),
    QuerySpec("raycast", "First ray hits", {"origins": 3, "directions": 3},
              {"max_distance": float, "tolerance": float}, _raycast, ("hit", "t", "points", "normals"),
              RaycastRequest, RaycastResponse, present="hit"),
    QuerySpec("clearance", "Sphere clearance and collision certificate", {"spheres": 4}, {},
              _clearance, ("clearance", "certified_free"), ClearanceRequest, ClearanceResponse),
    QuerySpec("collision", "Certified collision flags and margins, without the exact clearance", {"spheres": 4},
              {}, _collision, ("certified_free", "margin"), ClearanceRequest, CollisionResponse),
    QuerySpec("sweep", "Swept spheres: certified free along a straight motion, or where they may touch",
              {"segments": 7}, {}, _sweep, ("certified_free", "t_contact", "clearance"), SweepRequest,
              SweepResponse),
)

OBJECT_DESCRIPTION = ("Index of the scene's object that gives the answer (the least value, the first hit or "
                      "contact, the first object not proven free); -1 where none does (a miss, a free sphere "
                      "or motion in collision and sweep).")


def _scene_response(response_model: type[BaseModel]) -> type[BaseModel]:
    return create_model(f"Scene{response_model.__name__}", __base__=response_model,
                        object=(list[int], Field(description=OBJECT_DESCRIPTION)))


SCENE_QUERIES = tuple(replace(spec, outputs=spec.outputs + ("object",),
                              response_model=_scene_response(spec.response_model)) for spec in QUERIES)
