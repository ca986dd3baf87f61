"""The model store: a directory of bundle directories.

Each model is a bundle directory directly under the store root and its id is
the directory's name, so ``lipsdf fit mesh.obj --out STORE/bunny`` makes
model ``bunny``; new directories are picked up on the next request, no
restart needed. Names starting with '.' are staging or retired directories
of atomic installs and are ignored.

Loaded models (onnxruntime sessions and the detail index) are kept in a
small LRU; a model whose directory was replaced (new inode or manifest) is
reloaded on its next use. Every write goes through the bundle module's
atomic install, so a bad upload never leaves a partial model behind.
"""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
import threading
import uuid
from collections import OrderedDict
from concurrent.futures import Executor
from pathlib import Path

from .bundle import (DEFAULT_MAX_BUNDLE_BYTES, DETAIL_FILE, MANIFEST_FILE, NETWORK_FILE, BundleError, bundle_from_zip,
                     bundle_to_zip, read_bundle, recover_installs, write_bundle_files)
from .engine import EngineConfig, SdfModel

logger = logging.getLogger("lipsdf.service")
from .errors import InvalidBundle, InvalidModelId, ModelNotFound, ModelUnavailable

MODEL_ID_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")


def check_model_id(model_id: str) -> str:
    """Return ``model_id`` if it is a URL-safe directory name, else raise InvalidModelId."""
    if not isinstance(model_id, str) or not MODEL_ID_PATTERN.match(model_id):
        raise InvalidModelId(
            f"model id {model_id!r} is not URL-safe: use 1-128 letters, digits, '.', '_' or '-', "
            "starting with a letter or digit")
    return model_id


def _stamp(directory: Path) -> tuple | None:
    """Identity of a bundle directory's current version.

    It changes when the directory is replaced, and when any of its files is
    rewritten in place (a bundle corrupted on disk after it was loaded), so
    that the next load and ``/readyz`` validate it again.
    """
    try:
        files = tuple((stat.st_ino, stat.st_size, stat.st_mtime_ns)
                      for stat in ((directory / name).stat() for name in (MANIFEST_FILE, NETWORK_FILE, DETAIL_FILE)))
        return (directory.stat().st_ino,) + files
    except OSError:
        return None


def model_summary(model_id: str, manifest: dict) -> dict:
    """The listing entry of a model: identity, world bounds, sigma, K, sizes, quality.

    Lengths name their unit; ``bounds_world`` is null when the manifest has none.
    """
    detail = manifest.get("detail", {})
    network = manifest.get("network", {})
    scale = manifest.get("normalisation", {}).get("scale")
    sigma = detail.get("sigma_normalised")
    sigma_world = detail.get("sigma_world")
    if sigma_world is None and isinstance(sigma, (int, float)) and isinstance(scale, (int, float)):
        sigma_world = sigma * scale
    return {
        "id": model_id,
        "name": manifest.get("name"),
        "created": manifest.get("created"),
        "source": manifest.get("source"),
        "bounds_world": manifest.get("bounds_world"),
        "normalisation": manifest.get("normalisation"),
        "kernel": detail.get("kernel"),
        "detail_count": detail.get("count"),
        "sigma_normalised": sigma,
        "sigma_world": sigma_world,
        # coarse first; a format-1 bundle is the one level above
        "detail_levels": [{key: level.get(key) for key in ("sigma_normalised", "kernel", "count")}
                          for level in detail.get("levels", [])]
                         or [{"sigma_normalised": sigma, "kernel": detail.get("kernel"), "count": detail.get("count")}],
        "lipschitz_bound": manifest.get("lipschitz_bound"),
        "sizes": {"network_bytes": network.get("bytes"), "detail_bytes": detail.get("bytes")},
        "quality": manifest.get("quality"),
        # the stored preview.png when the bundle has one, else rendered on request
        "preview_url": f"/v1/models/{model_id}/preview.png",
    }


class ModelStore:
    """Bundles under ``root``, loaded on demand.

    Parameters
    ----------
    root : path
      Store directory (created if missing).
    executor : Executor
      Thread pool the loaded models run their chunks on.
    engine_config : EngineConfig
    max_loaded : int
      Models kept loaded (least recently used are dropped).
    max_bundle_bytes : int
      Largest uncompressed bundle accepted from an upload.
    """

    def __init__(self, root, executor: Executor, engine_config: EngineConfig = EngineConfig(),
                 max_loaded: int = 4, max_bundle_bytes: int = DEFAULT_MAX_BUNDLE_BYTES):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self._executor = executor
        self._engine_config = engine_config
        self._max_loaded = max(1, int(max_loaded))
        self._max_bundle_bytes = int(max_bundle_bytes)
        self._loaded: OrderedDict[str, tuple[tuple, SdfModel]] = OrderedDict()
        self._manifests: dict[str, tuple[tuple, dict]] = {}
        self._validated: dict[str, tuple[tuple, str | None]] = {}
        self._lock = threading.Lock()
        self._load_locks: dict[str, threading.Lock] = {}
        self._write_lock = threading.Lock()
        self.recovered = self.recover()

    def recover(self) -> dict[str, list[str]]:
        """Finish or undo the writes a killed process left in the store (see ``bundle.recover_installs``).

        Also removes deletions that were committed (renamed aside) but not yet
        removed. Run when the store is opened; returns what it did.
        """
        actions = recover_installs(self.root)
        for entry in sorted(self.root.glob(".*.deleted-*")):
            if entry.is_dir():
                shutil.rmtree(entry, ignore_errors=True)
                actions["removed"].append(entry.name)
        if actions["restored"] or actions["removed"]:
            logger.warning("store %s: restored %s, removed %s after an interrupted write",
                           self.root, actions["restored"], actions["removed"])
        return actions

    # ------------------------------------------------------------ reading
    def _directory(self, model_id: str) -> Path:
        check_model_id(model_id)
        directory = self.root / model_id
        if not directory.is_dir():
            raise ModelNotFound(f"no model {model_id!r}")
        return directory

    def model_ids(self) -> list[str]:
        """Ids of the bundle directories in the store, sorted."""
        try:
            entries = list(os.scandir(self.root))
        except OSError:
            return []
        return sorted(e.name for e in entries
                      if not e.name.startswith(".") and MODEL_ID_PATTERN.match(e.name) and e.is_dir())

    def manifest(self, model_id: str) -> dict:
        """Parsed manifest of a model (cached until the directory changes).

        Raises
        ------
        ModelNotFound, ModelUnavailable
        """
        directory = self._directory(model_id)
        stamp = _stamp(directory)
        cached = self._manifests.get(model_id)
        if cached is not None and cached[0] == stamp:
            return cached[1]
        try:
            manifest = json.loads((directory / MANIFEST_FILE).read_text(encoding="utf-8"))
            if not isinstance(manifest, dict):
                raise ValueError("not an object")
        except (OSError, ValueError) as exc:
            raise ModelUnavailable(f"model {model_id!r} has an unreadable manifest ({exc.__class__.__name__})") from None
        self._manifests[model_id] = (stamp, manifest)
        return manifest

    def list_models(self) -> list[dict]:
        """Summaries of every model whose manifest can be read (see :func:`model_summary`).

        Each says whether its bundle validates (``available``; ``problem`` names
        the reason when not), checked once per version of its files.
        """
        summaries = []
        for model_id in self.model_ids():
            try:
                summary = model_summary(model_id, self.manifest(model_id))
            except (ModelNotFound, ModelUnavailable):
                continue  # deleted meanwhile, or a broken manifest: /readyz reports the latter
            problem = self._problem(model_id)
            summary["available"] = problem is None
            if problem is not None:
                summary["problem"] = problem
            summaries.append(summary)
        return summaries

    def get_model(self, model_id: str) -> SdfModel:
        """The loaded model, loading (and validating) its bundle if needed.

        Raises
        ------
        ModelNotFound
          No such directory.
        ModelUnavailable
          The bundle on disk does not validate.
        """
        directory = self._directory(model_id)
        stamp = _stamp(directory)
        with self._lock:
            cached = self._loaded.get(model_id)
            if cached is not None and cached[0] == stamp:
                self._loaded.move_to_end(model_id)
                return cached[1]
            load_lock = self._load_locks.setdefault(model_id, threading.Lock())
        with load_lock:
            with self._lock:
                cached = self._loaded.get(model_id)
                if cached is not None and cached[0] == stamp:
                    return cached[1]
            try:
                bundle = read_bundle(directory)
            except BundleError as exc:
                if not directory.is_dir():
                    raise ModelNotFound(f"no model {model_id!r}") from None
                raise ModelUnavailable(f"model {model_id!r} cannot be loaded: {exc}") from None
            model = SdfModel(bundle, self._executor, self._engine_config)
            with self._lock:
                self._loaded[model_id] = (stamp, model)
                self._loaded.move_to_end(model_id)
                while len(self._loaded) > self._max_loaded:
                    self._loaded.popitem(last=False)
            return model

    def loaded_model(self, model_id: str) -> SdfModel | None:
        """The model if this process holds its current version loaded, else None; loads nothing.

        Raises
        ------
        ModelNotFound
          No such model.
        """
        directory = self._directory(model_id)
        if not directory.is_dir():
            raise ModelNotFound(f"no model {model_id!r}")
        stamp = _stamp(directory)
        with self._lock:
            cached = self._loaded.get(model_id)
        return cached[1] if cached is not None and cached[0] == stamp else None

    def loaded_ids(self) -> list[str]:
        """Ids currently held in the LRU, least recently used first."""
        with self._lock:
            return list(self._loaded)

    def bundle_zip(self, model_id: str) -> bytes:
        """The model's bundle packed as zip bytes."""
        return bundle_to_zip(self._directory(model_id))

    def check_ready(self) -> tuple[bool, dict[str, str]]:
        """Validate every bundle (cached per directory version).

        Returns
        -------
        ready : bool
          The store is readable and every model validates.
        problems : dict
          Model id -> reason, for the models that do not validate.
        """
        if not os.access(self.root, os.R_OK | os.X_OK):
            return False, {"": f"store {self.root} is not readable"}
        problems = {}
        for model_id in self.model_ids():
            problem = self._problem(model_id)
            if problem is not None:
                problems[model_id] = problem
        return not problems, problems

    def _problem(self, model_id: str) -> str | None:
        """Why the model's bundle does not validate, or None; validated once per version of its files."""
        directory = self.root / model_id
        stamp = _stamp(directory)
        cached = self._validated.get(model_id)
        if cached is None or cached[0] != stamp:
            try:
                read_bundle(directory)
                cached = (stamp, None)
            except BundleError as exc:
                cached = (stamp, str(exc))
            self._validated[model_id] = cached
        return cached[1]

    # ------------------------------------------------------------ writing
    def install_zip(self, data: bytes, model_id: str | None = None) -> tuple[dict, bool]:
        """Validate a zipped bundle and install it atomically.

        An existing model of the same id is replaced as a whole (readers see
        the old bundle or the new one, never a mix), so repeating an upload
        is harmless. Nothing is written unless the bundle validates.

        Parameters
        ----------
        data : bytes
          The zip archive.
        model_id : str, optional
          Id to install under (default: the bundle's manifest name).

        Returns
        -------
        summary : dict
          The new model's listing entry.
        created : bool
          False when an existing model was replaced.

        Raises
        ------
        InvalidBundle, InvalidModelId
        """
        try:
            files = bundle_from_zip(data, max_bytes=self._max_bundle_bytes)
            manifest = json.loads(files[MANIFEST_FILE].decode("utf-8"))
        except BundleError as exc:
            raise InvalidBundle(str(exc)) from None
        model_id = check_model_id(manifest["name"] if model_id is None else model_id)
        destination = self.root / model_id
        with self._write_lock:
            created = not destination.exists()
            try:
                bundle = write_bundle_files(destination, files)
            except BundleError as exc:
                raise InvalidBundle(str(exc)) from None
        return model_summary(model_id, bundle.manifest), created

    def delete(self, model_id: str) -> None:
        """Remove a model: renamed aside atomically, then deleted."""
        directory = self._directory(model_id)
        retired = self.root / f".{model_id}.deleted-{uuid.uuid4().hex[:8]}"
        with self._write_lock:
            try:
                os.rename(directory, retired)
            except FileNotFoundError:
                raise ModelNotFound(f"no model {model_id!r}") from None
        with self._lock:
            self._loaded.pop(model_id, None)
        self._manifests.pop(model_id, None)
        shutil.rmtree(retired, ignore_errors=True)
