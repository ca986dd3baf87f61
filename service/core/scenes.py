"""Scenes: several stored models at rigid poses, kept in the store beside the models.

A scene is a list of objects, each a model id and a pose: the rigid transform
``T`` from the model's frame to the world, ``x_world = R x_model + t``. The
scene's field is the union ``F_scene(x) = min_k F_k(T_k^-1 x)`` in world units
(:mod:`.scene_field`); a rigid transform keeps distances, so every bound and
certificate of the models holds for the scene.

Poses are given either as a 4x4 row-major matrix ``[[R, t], [0, 0, 0, 1]]``
or as ``{"translation": [x, y, z], "rotation": [w, x, y, z]}`` (a unit
quaternion, scalar first). Matrices whose rotation part is orthonormal to
``ROTATION_TOLERANCE`` (float32 round trips) and quaternions of norm within
``QUATERNION_TOLERANCE`` of 1 are accepted and made exactly rigid (the
nearest rotation); scaling, shear, reflections and projective rows are
refused, since they would break the distance bounds.

Each scene is one JSON file, ``STORE/.scenes/<id>.json`` (the store's
dot-directories are never models), written atomically, so every replica
serving the store sees it and a restart keeps it. A scene refers to models by
id: deleting or replacing a model does not touch the scenes that use it; a
scene whose model is gone answers :class:`SceneConflict` (409) on its queries
until the model is back or the scene is replaced.
"""

from __future__ import annotations

import json
import os
import re
import threading
import time
import uuid
from dataclasses import dataclass, replace
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from .errors import InvalidInput, LipsdfError, ModelNotFound, SceneConflict, SceneNotFound, storage_guard
from .extract import write_atomically

SCENES_DIRECTORY = ".scenes"
SCENE_FORMAT = 1
MAX_SCENE_OBJECTS = 1024
SCENE_ID_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
# |R^T R - I| and |det R - 1| accepted in a pose matrix (a float32 round trip leaves ~1e-7)
ROTATION_TOLERANCE = 1e-5
QUATERNION_TOLERANCE = 1e-3
# temporary files of interrupted writes older than this are removed when the store opens
STALE_TEMPORARY_S = 3600.0


def check_scene_id(scene_id) -> str:
    """Return ``scene_id`` if it is URL-safe (the model id rules), else raise InvalidInput."""
    if not isinstance(scene_id, str) or not SCENE_ID_PATTERN.match(scene_id):
        raise InvalidInput(f"scene id {scene_id!r} is not URL-safe: use 1-128 letters, digits, '.', '_' or '-', "
                           "starting with a letter or digit")
    return scene_id


def _numbers(value, shape: tuple[int, ...], where: str) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InvalidInput(f"{where} must be numbers of shape {shape}") from None
    if array.shape != shape:
        raise InvalidInput(f"{where} must have shape {shape}, got {array.shape}")
    if not np.isfinite(array).all():
        raise InvalidInput(f"{where} must be finite")
    return array


def _nearest_rotation(matrix: np.ndarray) -> np.ndarray:
    """The rotation nearest to each (..., 3, 3) matrix (orthonormal polar factor)."""
    u, _, vt = np.linalg.svd(matrix)
    return u @ vt


def _uniform_poses(values: list) -> np.ndarray | None:
    """(k, 4, 4) rigid poses of a list that is all valid matrices or all valid translation-rotation pairs.

    The common case in one vectorised pass; None for anything else (mixed
    forms, a bad entry), which :func:`parse_pose` then reads one by one and
    names precisely.
    """
    try:
        if all(isinstance(v, dict) and set(v) == {"translation", "rotation"} for v in values):
            translation = np.asarray([v["translation"] for v in values], dtype=np.float64)
            quaternion = np.asarray([v["rotation"] for v in values], dtype=np.float64)
            if translation.shape != (len(values), 3) or quaternion.shape != (len(values), 4):
                return None
            norm = np.linalg.norm(quaternion, axis=1)
            if not (np.isfinite(translation).all() and np.isfinite(norm).all()
                    and (np.abs(norm - 1.0) <= QUATERNION_TOLERANCE).all()):
                return None
            rotation = quaternion_to_matrix(quaternion / norm[:, None])
        elif all(isinstance(v, list) for v in values):
            matrix = np.asarray(values, dtype=np.float64)
            if matrix.shape != (len(values), 4, 4) or not np.isfinite(matrix).all():
                return None
            rotation, translation = matrix[:, :3, :3], matrix[:, :3, 3]
            gram = np.einsum("kji,kjl->kil", rotation, rotation) - np.eye(3)
            if (np.abs(matrix[:, 3] - [0.0, 0.0, 0.0, 1.0]).max() > ROTATION_TOLERANCE
                    or np.abs(gram).max() > ROTATION_TOLERANCE or (np.linalg.det(rotation) < 0.0).any()):
                return None
            rotation = _nearest_rotation(rotation)
        else:
            return None
    except (TypeError, ValueError):
        return None
    poses = np.tile(np.eye(4), (len(values), 1, 1))
    poses[:, :3, :3] = rotation
    poses[:, :3, 3] = translation
    return poses


def quaternion_to_matrix(quaternion) -> np.ndarray:
    """(3, 3) rotation of a unit quaternion ``[w, x, y, z]`` (scalar first); (k, 3, 3) for (k, 4)."""
    w, x, y, z = np.moveaxis(np.asarray(quaternion, dtype=np.float64), -1, 0)
    rows = [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]
    return np.moveaxis(np.array(rows), (0, 1), (-2, -1))


def matrix_to_quaternion(rotation: np.ndarray) -> np.ndarray:
    """Unit quaternion ``[w, x, y, z]`` (w >= 0) of a (3, 3) rotation (Shepperd's method)."""
    r = rotation
    trace = np.trace(r)
    candidates = [trace, r[0, 0], r[1, 1], r[2, 2]]
    largest = int(np.argmax(candidates))
    if largest == 0:
        s = 2.0 * np.sqrt(1.0 + trace)
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    else:
        i = largest - 1
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + r[i, i] - r[j, j] - r[k, k])
        q = [0.0, 0.0, 0.0, 0.0]
        q[0] = (r[k, j] - r[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (r[j, i] + r[i, j]) / s
        q[1 + k] = (r[k, i] + r[i, k]) / s
    q = np.asarray(q)
    return q if q[0] >= 0.0 else -q


def parse_pose(value, where: str = "pose") -> np.ndarray:
    """A rigid transform from a 4x4 row-major matrix or ``{"translation", "rotation"}``.

    Parameters
    ----------
    value : list or dict
      ``[[r00, r01, r02, tx], ..., [0, 0, 0, 1]]``, or ``{"translation": [x, y, z],
      "rotation": [w, x, y, z]}`` (either key may be left out: no translation,
      no rotation).
    where : str
      Named in error messages (``objects[2].pose``).

    Returns
    -------
    matrix : (4, 4) float64
      Exactly rigid: the rotation part is the nearest rotation to the one given.

    Raises
    ------
    InvalidInput
      Not a matrix or a translation and quaternion; not rigid; not a unit quaternion.
    """
    if isinstance(value, dict):
        unknown = sorted(set(value) - {"translation", "rotation"})
        if unknown:
            raise InvalidInput(f"{where} has unknown key(s) {unknown}: a pose is a 4x4 matrix or "
                               '{"translation": [x, y, z], "rotation": [w, x, y, z]}')
        translation = _numbers(value.get("translation", [0.0, 0.0, 0.0]), (3,), f"{where}.translation")
        quaternion = _numbers(value.get("rotation", [1.0, 0.0, 0.0, 0.0]), (4,), f"{where}.rotation")
        norm = float(np.linalg.norm(quaternion))
        if abs(norm - 1.0) > QUATERNION_TOLERANCE:
            raise InvalidInput(f"{where}.rotation must be a unit quaternion [w, x, y, z], got norm {norm:.6g}")
        rotation = quaternion_to_matrix(quaternion / norm)
    else:
        matrix = _numbers(value, (4, 4), where)
        if not np.allclose(matrix[3], [0.0, 0.0, 0.0, 1.0], rtol=0.0, atol=ROTATION_TOLERANCE):
            raise InvalidInput(f"{where} is not rigid: its last row must be [0, 0, 0, 1], got {matrix[3].tolist()}")
        rotation = matrix[:3, :3]
        deviation = float(np.abs(rotation.T @ rotation - np.eye(3)).max())
        if deviation > ROTATION_TOLERANCE:
            raise InvalidInput(f"{where} is not rigid: its rotation part is not orthonormal (|R^T R - I| = "
                               f"{deviation:.3g}); scaling and shear are not supported")
        if np.linalg.det(rotation) < 0.0:
            raise InvalidInput(f"{where} is not rigid: it mirrors (det R = -1)")
        translation = matrix[:3, 3]
        rotation = _nearest_rotation(rotation)
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = translation
    return pose


def pose_json(pose: np.ndarray) -> dict:
    """A pose in both accepted forms: ``matrix`` (4x4 row-major), ``translation`` and ``rotation`` (w, x, y, z)."""
    return {"matrix": pose.tolist(), "translation": pose[:3, 3].tolist(),
            "rotation": matrix_to_quaternion(pose[:3, :3]).tolist()}


@dataclass(frozen=True)
class Scene:
    """A stored scene.

    Attributes
    ----------
    id : str
    models : tuple of str
      Model id of each object, in the scene's order (object k is index k).
    poses : (k, 4, 4) float64
      Model-to-world rigid transforms.
    created, updated : str
      ISO 8601 UTC times.
    version : int
      Incremented by every write (poses or objects).
    """

    id: str
    models: tuple[str, ...]
    poses: np.ndarray
    created: str
    updated: str
    version: int = 1

    def to_json(self) -> dict:
        """The stored form (poses as matrices)."""
        return {"format": SCENE_FORMAT, "id": self.id, "created": self.created, "updated": self.updated,
                "version": self.version,
                "objects": [{"model": model, "pose": pose.tolist()} for model, pose in zip(self.models, self.poses)]}


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds")


def parse_objects(objects) -> tuple[tuple[str, ...], np.ndarray]:
    """Model ids and poses of a scene's ``objects`` list (each ``{"model": id, "pose": POSE}``)."""
    if not isinstance(objects, list) or not objects:
        raise InvalidInput("objects must be a non-empty list of {\"model\": MODEL_ID, \"pose\": POSE}")
    if len(objects) > MAX_SCENE_OBJECTS:
        raise InvalidInput(f"a scene holds at most {MAX_SCENE_OBJECTS} objects, got {len(objects)}")
    models = []
    for index, entry in enumerate(objects):
        where = f"objects[{index}]"
        if not isinstance(entry, dict):
            raise InvalidInput(f"{where} must be an object {{\"model\": MODEL_ID, \"pose\": POSE}}")
        unknown = sorted(set(entry) - {"model", "pose"})
        if unknown:
            raise InvalidInput(f"{where} has unknown key(s) {unknown} (keys: model, pose)")
        model = entry.get("model")
        if not isinstance(model, str) or not model:
            raise InvalidInput(f"{where}.model must be a model id")
        models.append(model)
    given = [entry.get("pose") for entry in objects]
    poses = _uniform_poses(given) if all(pose is not None for pose in given) else None
    if poses is None:
        poses = np.stack([np.eye(4) if pose is None else parse_pose(pose, f"objects[{index}].pose")
                          for index, pose in enumerate(given)])
    return tuple(models), poses


def parse_poses(poses, count: int) -> np.ndarray:
    """``count`` poses from a list (one per object, in the scene's order)."""
    if not isinstance(poses, list):
        raise InvalidInput("poses must be a list of poses, one per object")
    if len(poses) != count:
        raise InvalidInput(f"the scene has {count} objects, got {len(poses)} poses")
    uniform = _uniform_poses(poses)
    if uniform is not None:
        return uniform
    return np.stack([parse_pose(pose, f"poses[{index}]") for index, pose in enumerate(poses)])


class SceneStore:
    """Scenes under ``root/.scenes``, one JSON file each.

    Parameters
    ----------
    root : path
      The model store's directory.
    model_manifest : callable
      ``model_id -> manifest``, raising ModelNotFound for an unknown model
      (the model store's ``manifest``): objects must name stored models.
    """

    def __init__(self, root, model_manifest):
        self.directory = Path(root) / SCENES_DIRECTORY  # made by the first write
        self._model_manifest = model_manifest
        self._cache: dict[str, tuple[tuple, Scene]] = {}
        self._lock = threading.Lock()
        self.recovered = self.recover()

    def recover(self) -> list[str]:
        """Remove temporary files that interrupted writes left (older than ``STALE_TEMPORARY_S``)."""
        removed = []
        now = time.time()
        for entry in self.directory.glob(".*.tmp"):
            try:
                if now - entry.stat().st_mtime > STALE_TEMPORARY_S:
                    entry.unlink()
                    removed.append(entry.name)
            except OSError:
                continue
        return removed

    # ------------------------------------------------------------ reading
    def _path(self, scene_id: str) -> Path:
        return self.directory / f"{check_scene_id(scene_id)}.json"

    def get(self, scene_id: str) -> Scene:
        """The stored scene (parsed once per version of its file).

        Raises
        ------
        SceneNotFound
        """
        path = self._path(scene_id)
        try:
            stat = path.stat()
        except FileNotFoundError:
            raise SceneNotFound(f"no scene {scene_id!r}") from None
        stamp = (stat.st_ino, stat.st_size, stat.st_mtime_ns)
        cached = self._cache.get(scene_id)
        if cached is not None and cached[0] == stamp:
            return cached[1]
        try:
            stored = json.loads(path.read_text(encoding="utf-8"))
            models, poses = parse_objects(stored["objects"])
            scene = Scene(stored["id"], models, poses, stored["created"], stored["updated"], int(stored["version"]))
        except FileNotFoundError:
            raise SceneNotFound(f"no scene {scene_id!r}") from None
        except (OSError, ValueError, KeyError, TypeError, InvalidInput) as exc:
            raise SceneConflict(f"scene {scene_id!r} cannot be read ({exc.__class__.__name__}); replace it with "
                                f"PUT /v1/scenes/{scene_id}") from None
        self._cache[scene_id] = (stamp, scene)
        return scene

    def scene_ids(self) -> list[str]:
        return sorted(path.stem for path in self.directory.glob("*.json") if SCENE_ID_PATTERN.match(path.stem))

    def missing_models(self, scene: Scene) -> list[str]:
        """The scene's model ids that the store does not hold (or cannot read), in order, without repeats."""
        missing = []
        for model in dict.fromkeys(scene.models):
            try:
                self._model_manifest(model)
            except LipsdfError:  # gone, unreadable, or an id no model can have
                missing.append(model)
        return missing

    def describe(self, scene: Scene) -> dict:
        """A scene's JSON: id, objects (model and pose in both forms), times, version, availability."""
        missing = self.missing_models(scene)
        return {"id": scene.id, "objects": [{"model": model, "pose": pose_json(pose)}
                                            for model, pose in zip(scene.models, scene.poses)],
                "created": scene.created, "updated": scene.updated, "version": scene.version,
                "available": not missing, "missing_models": missing}

    def list_scenes(self) -> list[dict]:
        """Every readable scene, described; sorted by id."""
        described = []
        for scene_id in self.scene_ids():
            try:
                described.append(self.describe(self.get(scene_id)))
            except (SceneNotFound, SceneConflict):
                continue  # deleted meanwhile, or unreadable: its own GET says why
        return described

    # ------------------------------------------------------------ writing
    def _write(self, scene: Scene) -> Scene:
        with storage_guard(f"the scene {scene.id!r}"):
            path = write_atomically(self._path(scene.id), json.dumps(scene.to_json()).encode("utf-8"))
        self._remember(scene, path)
        return scene

    def _remember(self, scene: Scene, path: Path) -> None:
        """Cache what was just written under its file's stamp (no re-read of our own write)."""
        try:
            stat = path.stat()
        except OSError:
            self._cache.pop(scene.id, None)
            return
        self._cache[scene.id] = ((stat.st_ino, stat.st_size, stat.st_mtime_ns), scene)

    def _parse_body(self, body) -> tuple[str | None, tuple[str, ...], np.ndarray]:
        if not isinstance(body, dict):
            raise InvalidInput('the body must be a JSON object {"id"?: str, "objects": [...]}')
        unknown = sorted(set(body) - {"id", "objects"})
        if unknown:
            raise InvalidInput(f"unknown key(s) {unknown} in the scene (keys: id, objects)")
        if "objects" not in body:
            raise InvalidInput("missing 'objects' in the scene")
        scene_id = body.get("id")
        if scene_id is not None:
            check_scene_id(scene_id)
        models, poses = parse_objects(body["objects"])
        for index, model in enumerate(models):
            try:
                self._model_manifest(model)
            except ModelNotFound:
                raise ModelNotFound(f"objects[{index}].model: no model {model!r}") from None
            except InvalidInput as exc:
                raise InvalidInput(f"objects[{index}].model: {exc.message}") from None
        return scene_id, models, poses

    def create(self, body) -> Scene:
        """A new scene from ``{"id"?: str, "objects": [...]}`` (an id is generated when none is given).

        Raises
        ------
        InvalidInput, ModelNotFound
          Bad body or pose; an object names no stored model.
        SceneConflict
          The id is taken (``PUT`` replaces a scene).
        """
        scene_id, models, poses = self._parse_body(body)
        now = _now()
        with self._lock:
            if scene_id is None:
                scene_id = f"scene-{uuid.uuid4().hex[:12]}"
            scene = Scene(scene_id, models, poses, now, now)
            path = self._path(scene_id)
            with storage_guard(f"the scene {scene_id!r}"):
                staged = write_atomically(path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp"),
                                          json.dumps(scene.to_json()).encode("utf-8"))
            # a hard link fails if the name exists: two creations of one id, on any replica, cannot both
            # succeed, and readers never see a partial file
            try:
                os.link(staged, path)
            except FileExistsError:
                raise SceneConflict(f"scene {scene_id!r} exists; PUT /v1/scenes/{scene_id} replaces it") from None
            finally:
                staged.unlink(missing_ok=True)
            self._remember(scene, path)
            return scene

    def put(self, scene_id: str, body) -> tuple[Scene, bool]:
        """Create or replace the scene ``scene_id`` from ``{"objects": [...]}``; (scene, created)."""
        check_scene_id(scene_id)
        given, models, poses = self._parse_body(body)
        if given is not None and given != scene_id:
            raise InvalidInput(f"the body's id {given!r} differs from the path's {scene_id!r}")
        with self._lock:
            try:
                old = self.get(scene_id)
            except (SceneNotFound, SceneConflict):
                old = None
            now = _now()
            if old is None:
                return self._write(Scene(scene_id, models, poses, now, now)), True
            return self._write(Scene(scene_id, models, poses, old.created, now, old.version + 1)), False

    def set_poses(self, scene_id: str, body) -> Scene:
        """Replace every object's pose from ``{"poses": [POSE, ...]}`` (one per object, in order)."""
        if not isinstance(body, dict) or set(body) != {"poses"}:
            raise InvalidInput('the body must be {"poses": [POSE, ...]}, one pose per object')
        with self._lock:
            scene = self.get(scene_id)
            poses = parse_poses(body["poses"], len(scene.models))
            return self._write(replace(scene, poses=poses, updated=_now(), version=scene.version + 1))

    def delete(self, scene_id: str) -> None:
        path = self._path(scene_id)
        with self._lock:
            try:
                path.unlink()
            except FileNotFoundError:
                raise SceneNotFound(f"no scene {scene_id!r}") from None
            self._cache.pop(scene_id, None)
