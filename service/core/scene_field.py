"""The field of a scene: the union of posed models, ``F_scene(x) = min_k F_k(T_k^-1 x)``, and its queries.

Every query answers in world units as the model queries do, plus ``object``:
the index of the object that gives the answer (-1 where none does: a missed
ray, a certified-free sphere or sweep in the flag-only queries). A rigid pose
keeps distances, gradients' lengths and every bound, so each object's
certificates hold in the world; the union's flags combine them (free of the
scene = free of every object).

Objects a query point is far from are skipped without evaluating their
network, with each model's :class:`.far_field_bound.FarFieldBound`:

- value, gradient, clearance, closest point: object k is skipped at x when its
  lower bound at ``T_k^-1 x`` exceeds the smallest F found there (it cannot be
  the minimum), so the answer is exactly the minimum over the objects' own
  answers;
- the certified flags (clearance, collision, sweep): object k is settled as
  free when the ball of its far-field radius around the sphere's centre (or
  around the nearer end of a segment, enlarged by half the segment) holds the
  sphere; otherwise it is asked.

Objects are tried nearest first (the least lower bound), so a point near one
object of a scene usually costs one model's evaluation.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .engine import SdfModel, check_array, unit_directions
from .errors import InvalidInput


class SceneField:
    """Posed models answering as one field.

    Parameters
    ----------
    models : sequence of SdfModel
      The loaded model of each object (a model may appear several times).
    poses : (k, 4, 4) float
      Model-to-world rigid transforms, ``x_world = R x_model + t``.
    far_field : bool
      Skip objects with their far-field bounds (off: every object answers
      every row, the reference behaviour; the answers are the same).
    """

    def __init__(self, models: Sequence[SdfModel], poses, far_field: bool = True):
        poses = np.asarray(poses, dtype=np.float64)
        if poses.shape != (len(models), 4, 4) or not models:
            raise InvalidInput(f"need one (4, 4) pose per model, got {poses.shape} for {len(models)} models")
        self.models = list(models)
        self.rotations = poses[:, :3, :3].copy()
        self.translations = poses[:, :3, 3].copy()
        # an object whose bound another query is building meanwhile is simply never skipped
        self._bounds = [model.far_field_bound(wait=False) for model in self.models] if far_field else None

    @property
    def count(self) -> int:
        return len(self.models)

    # ------------------------------------------------------------ frames
    def to_model(self, k: int, points: np.ndarray) -> np.ndarray:
        """World points (n, 3) in object k's model frame: ``R^T (x - t)``."""
        with np.errstate(over="ignore", invalid="ignore"):  # beyond the reach: refused by check_reach
            return (points - self.translations[k]) @ self.rotations[k]

    def check_reach(self, points: np.ndarray, name: str) -> np.ndarray:
        """``points`` (world), refused (InvalidInput) where one lies beyond the query reach of some object."""
        for k, model in enumerate(self.models):
            model.check_reach(self.to_model(k, points), name)
        return points

    def vectors_to_model(self, k: int, vectors: np.ndarray) -> np.ndarray:
        return vectors @ self.rotations[k]

    def to_world(self, k: int, points: np.ndarray) -> np.ndarray:
        return points @ self.rotations[k].T + self.translations[k]

    def vectors_to_world(self, k: int, vectors: np.ndarray) -> np.ndarray:
        return vectors @ self.rotations[k].T

    def _normalised(self, k: int, world: np.ndarray) -> np.ndarray:
        model = self.models[k]
        return (self.to_model(k, world) - model.center) / model.scale

    def _far_field(self, world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n, k) lower bounds on each object's F at world points (-inf where none) and (n, k) radii of balls
        around them on which its F > 0 is proven (0 where none), world units, from one lookup per object."""
        lower = np.full((len(world), self.count), -np.inf)
        radii = np.zeros((len(world), self.count))
        for k, (model, bound) in enumerate(zip(self.models, self._bounds or ())):
            if bound is not None:
                low, radius = bound.bounds(self._normalised(k, world))
                lower[:, k] = low * model.scale
                radii[:, k] = radius * model.scale
        return lower, radii

    def _lower_bounds(self, world: np.ndarray) -> np.ndarray:
        """(n, k) lower bounds on each object's F (world units) at world points; -inf where none."""
        return self._far_field(world)[0]

    def _free_radii(self, world: np.ndarray) -> np.ndarray:
        """(n, k) radii (world units) of balls around world points on which each object's F > 0 is proven."""
        return self._far_field(world)[1]

    # ------------------------------------------------------------ the union's minimum
    def _minimum(self, world: np.ndarray, evaluate, offset=0.0, lower=None) -> tuple[np.ndarray, np.ndarray,
                                                                                     np.ndarray]:
        """The least of ``F_k - offset`` over the objects at world points, skipping objects whose bound exceeds it.

        ``evaluate(k, rows, local)`` returns ``F_k - offset[rows]`` of object k
        (world units) at ``local`` (its model frame, the world points
        ``rows``) and may keep other outputs of its own. ``lower``: the (n, k)
        far-field lower bounds of F_k when the caller has them. Returns (the
        least, its object, an (n, k) mask of the rows each object evaluated).
        Ties go to the lowest index.
        """
        n = len(world)
        lower = self._lower_bounds(world) if lower is None else lower
        # a bound on F is one on the far field sign(F) max(|F|, D) only where it proves F > 0 (below, G <= F)
        lower = np.where(lower > 0.0, lower, -np.inf) - np.reshape(offset, (-1, 1))
        best = np.full(n, np.inf)
        winner = np.full(n, -1, dtype=np.int64)
        evaluated = np.zeros((n, self.count), dtype=bool)
        first = np.argmin(lower, axis=1) if n else np.zeros(0, dtype=np.int64)
        # pass 1: each point's nearest object by bound; pass 2: every object that bound cannot rule out
        for stage in (0, 1):
            for k in range(self.count):
                if stage == 0:
                    rows = np.flatnonzero(first == k)
                else:
                    rows = np.flatnonzero((first != k) & ~(lower[:, k] > best))
                if rows.size == 0:
                    continue
                value = evaluate(k, rows, self.to_model(k, world[rows]))
                better = (value < best[rows]) | ((value == best[rows]) & (k < winner[rows]))
                best[rows[better]] = value[better]
                winner[rows[better]] = k
                evaluated[rows, k] = True
        return best, winner, evaluated

    # ------------------------------------------------------------ queries
    def value(self, points):
        """F_scene and the object giving it.

        Parameters
        ----------
        points : (n, 3) float
          World coordinates.

        Returns
        -------
        distance : (n,) float64
          ``min_k F_k(T_k^-1 x)``, world units, negative inside.
        object : (n,) int64
          The minimising object (the lowest index on ties).
        """
        points = self.check_reach(check_array(points, 3, "points"), "points")
        best, winner, _ = self._minimum(points, lambda k, rows, local: self.models[k].value(local))
        return best, winner

    def gradient(self, points):
        """F_scene, its gradient (the minimising object's, in world axes) and the object.

        Returns
        -------
        distance : (n,) float64
        gradient : (n, 3) float64
        object : (n,) int64
        """
        points = self.check_reach(check_array(points, 3, "points"), "points")
        gradients: dict[int, list] = {}

        def evaluate(k, rows, local):
            value, grad = self.models[k].gradient(local)
            gradients.setdefault(k, []).append((rows, grad))
            return value

        distance, winner, _ = self._minimum(points, evaluate)
        gradient = np.zeros((len(points), 3))
        for k, parts in gradients.items():
            for rows, grad in parts:
                chosen = winner[rows] == k
                gradient[rows[chosen]] = self.vectors_to_world(k, grad[chosen])
        return distance, gradient, winner

    def closest_point(self, points, max_iterations: int | None = None, tolerance: float | None = None):
        """Project points onto the surface of the object that gives F_scene there.

        That is the union's closest point wherever the objects do not overlap;
        where they do, the point may lie inside another object.

        Returns
        -------
        closest : (n, 3) float64
        distance : (n,) float64
          F_scene at the query point.
        converged : (n,) bool
        object : (n,) int64
        """
        distance, winner = self.value(points)
        points = np.asarray(points, dtype=np.float64)
        closest = np.full((len(points), 3), np.nan)
        converged = np.zeros(len(points), dtype=bool)
        for k in range(self.count):
            rows = np.flatnonzero(winner == k)
            if rows.size:
                local, _, done = self.models[k].closest_point(self.to_model(k, points[rows]),
                                                              max_iterations=max_iterations, tolerance=tolerance)
                closest[rows] = self.to_world(k, local)
                converged[rows] = done
        return closest, distance, converged, winner

    def raycast(self, origins, directions, max_distance: float | None = None, tolerance: float | None = None):
        """First hit of each ray with any object (the objects' own certified marches; the nearest hit wins).

        Only rays that enter an object's domain box are marched against it.

        Returns
        -------
        hit : (n,) bool
        t : (n,) float64
        points, normals : (n, 3) float64
        object : (n,) int64
          -1 for a miss.
        """
        origins = self.check_reach(check_array(origins, 3, "origins"), "origins")
        units = unit_directions(directions, origins.shape)
        n = len(origins)
        t = np.full(n, np.inf)
        points = np.full((n, 3), np.nan)
        normals = np.full((n, 3), np.nan)
        winner = np.full(n, -1, dtype=np.int64)
        for k, model in enumerate(self.models):
            local_o, local_u = self.to_model(k, origins), self.vectors_to_model(k, units)
            rows = np.flatnonzero(_enters_box(model, local_o, local_u, max_distance))
            if rows.size == 0:
                continue
            hit, hit_t, hit_points, hit_normals = model.raycast(local_o[rows], local_u[rows],
                                                                max_distance=max_distance, tolerance=tolerance)
            nearer = hit & (hit_t < t[rows])
            chosen = rows[nearer]
            t[chosen] = hit_t[nearer]
            points[chosen] = self.to_world(k, hit_points[nearer])
            normals[chosen] = self.vectors_to_world(k, hit_normals[nearer])
            winner[chosen] = k
        hit = winner >= 0
        return hit, np.where(hit, t, np.nan), points, normals, winner

    def clearance(self, spheres):
        """Clearance of spheres from the scene, the certificate that they miss every object, and the nearest object.

        Returns
        -------
        clearance : (n,) float64
          ``F_scene(centre) - radius``: the minimum over the objects' own clearances.
        certified_free : (n,) bool
          Free of every object (each object's certificate, or its far-field ball).
        object : (n,) int64
          The object of least clearance.
        """
        spheres = check_array(spheres, 4, "spheres")
        centers, radius = self.check_reach(spheres[:, :3], "spheres"), spheres[:, 3]
        if (radius < 0.0).any():
            raise InvalidInput("sphere radii must be non-negative")
        n = len(spheres)
        free = np.ones(n, dtype=bool)

        def evaluate(k, rows, local):
            clearance, certified = self.models[k].clearance(np.column_stack([local, radius[rows]]))
            free[rows] &= certified
            return clearance

        lower, radii = self._far_field(centers)
        clearance, winner, evaluated = self._minimum(centers, evaluate, offset=radius, lower=lower)
        # objects skipped for the value must still be proven free where the sphere may be free
        for k in range(self.count):
            rows = np.flatnonzero(free & ~(radii[:, k] > radius) & ~evaluated[:, k])
            if rows.size:
                local = np.column_stack([self.to_model(k, centers[rows]), radius[rows]])
                free[rows] &= self.models[k].collision(local)[0]
        return clearance, free, winner

    def collision(self, spheres):
        """Certified collision flags against every object and a certified margin, without exact clearances.

        Returns
        -------
        certified_free : (n,) bool
        margin : (n,) float64
          World units: the least of the objects' margins where free, 0 elsewhere.
        object : (n,) int64
          -1 where free, else the first object (by index) the sphere is not proven to miss.
        """
        spheres = check_array(spheres, 4, "spheres")
        centers, radius = self.check_reach(spheres[:, :3], "spheres"), spheres[:, 3]
        if (radius < 0.0).any():
            raise InvalidInput("sphere radii must be non-negative")
        n = len(spheres)
        radii = self._free_radii(centers)
        free = np.ones(n, dtype=bool)
        margin = np.full(n, np.inf)
        winner = np.full(n, -1, dtype=np.int64)
        for k in range(self.count):
            settled = radii[:, k] > radius
            margin[settled] = np.minimum(margin[settled], radii[settled, k] - radius[settled])
            rows = np.flatnonzero(~settled & free)  # once an object may touch, the answer is known
            if rows.size:
                certified, gap = self.models[k].collision(
                    np.column_stack([self.to_model(k, centers[rows]), radius[rows]]))
                margin[rows] = np.minimum(margin[rows], gap)
                blocked = rows[~certified]
                free[blocked] = False
                winner[blocked] = k
        return free, np.where(free, margin, 0.0), winner

    def sweep(self, segments):
        """Spheres moving along straight segments, against every object.

        Returns
        -------
        certified_free : (n,) bool
          No sphere along the segment touches any object.
        t_contact : (n,) float64
          The least of the objects' contact parameters; NaN where free.
        clearance : (n,) float64
          Where free, the least of the objects' clearance bounds; NaN elsewhere.
        object : (n,) int64
          The object of the first contact; -1 where free.
        """
        segments = check_array(segments, 7, "segments")
        starts, ends, radius = (self.check_reach(segments[:, :3], "segments"),
                                self.check_reach(segments[:, 3:6], "segments"), segments[:, 6])
        if (radius < 0.0).any():
            raise InvalidInput("sphere radii must be non-negative")
        n = len(segments)
        half = 0.5 * np.linalg.norm(ends - starts, axis=1)
        # every sphere of the motion lies within half + radius of the nearer end
        room = np.minimum(self._free_radii(starts), self._free_radii(ends)) - (half + radius)[:, None]
        contact = np.full(n, np.inf)
        clearance = np.full(n, np.inf)
        winner = np.full(n, -1, dtype=np.int64)
        for k in range(self.count):
            settled = room[:, k] > 0.0
            clearance[settled] = np.minimum(clearance[settled], room[settled, k])
            rows = np.flatnonzero(~settled)
            if rows.size == 0:
                continue
            local = np.column_stack([self.to_model(k, starts[rows]), self.to_model(k, ends[rows]), radius[rows]])
            free_k, contact_k, clearance_k = self.models[k].sweep(local)
            clearance[rows[free_k]] = np.minimum(clearance[rows[free_k]], clearance_k[free_k])
            earlier = ~free_k & (contact_k < contact[rows])
            contact[rows[earlier]] = contact_k[earlier]
            winner[rows[earlier]] = k
        free = winner < 0
        return free, np.where(free, np.nan, contact), np.where(free, clearance, np.nan), winner


def _enters_box(model: SdfModel, origins: np.ndarray, units: np.ndarray, max_distance: float | None) -> np.ndarray:
    """Which rays (model frame, unit directions) meet the model's domain box before ``max_distance``."""
    lo, hi = model.domain_box
    lo, hi = model.center + model.scale * lo, model.center + model.scale * hi
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        inverse = 1.0 / units
        t_lo = (lo - origins) * inverse
        t_hi = (hi - origins) * inverse
    near = np.where(np.isnan(t_lo), -np.inf, np.minimum(t_lo, t_hi)).max(axis=1)
    far = np.where(np.isnan(t_hi), np.inf, np.maximum(t_lo, t_hi)).min(axis=1)
    limit = np.inf if max_distance is None else float(max_distance)
    return (far >= np.maximum(near, 0.0)) & (np.maximum(near, 0.0) <= limit)
