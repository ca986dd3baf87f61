"""The model store: discovery, LRU, reload after replacement, atomic install and delete."""

from __future__ import annotations

import gc
import shutil
import weakref
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from lipsdf.service.core.bundle import bundle_to_zip
from lipsdf.service.core.errors import InvalidBundle, InvalidModelId, ModelNotFound, ModelUnavailable
from lipsdf.service.core.store import ModelStore, check_model_id
from tests.service_fixtures import make_sphere_bundle


@pytest.fixture()
def store(tmp_path):
    with ThreadPoolExecutor(1) as pool:
        make_sphere_bundle(tmp_path / "a", name="a")
        make_sphere_bundle(tmp_path / "b", name="b", scale=2.0)
        yield ModelStore(tmp_path, pool, max_loaded=1)


def test_model_ids_and_listing(store, tmp_path):
    (tmp_path / ".a.tmp-1234").mkdir()
    (tmp_path / "not a model id").mkdir()
    (tmp_path / "file.txt").write_text("x")
    assert store.model_ids() == ["a", "b"]
    listing = store.list_models()
    assert [m["id"] for m in listing] == ["a", "b"] and listing[1]["sigma_world"] == pytest.approx(0.2)
    make_sphere_bundle(tmp_path / "c", name="c")
    assert store.model_ids() == ["a", "b", "c"]


@pytest.mark.parametrize("bad", ["", ".", "..", ".hidden", "a/b", "a b", "x" * 200, "é"])
def test_model_ids_must_be_url_safe(bad):
    with pytest.raises(InvalidModelId):
        check_model_id(bad)


def test_lru_and_reload_after_replacement(store, tmp_path):
    a = store.get_model("a")
    assert store.get_model("a") is a
    store.get_model("b")
    assert store.loaded_ids() == ["b"]
    assert store.get_model("a") is not a  # evicted, loaded again
    # Replacing the directory (as `lipsdf fit --out` or an upload does) is noticed.
    before = store.get_model("b").value([[0.0, 0.0, 0.0]])
    make_sphere_bundle(tmp_path / "b", name="b", scale=4.0)
    np.testing.assert_allclose(before, [-1.0], atol=1e-6)
    np.testing.assert_allclose(store.get_model("b").value([[0.0, 0.0, 0.0]]), [-2.0], atol=1e-6)


def test_an_evicted_model_is_freed_at_once_without_the_garbage_collector(store):
    """No reference cycle keeps a model (and its arrays, sessions and certificates) alive after the store drops it."""
    model = store.get_model("a")
    model.warm(timeout=None)  # its cover and far-field bound built, as a queried model's are
    model.clearance([[0.0, 0.0, 2.0, 0.1]])
    freed = weakref.ref(model)
    del model
    gc.disable()
    try:
        store.get_model("b")  # evicts a (max_loaded=1)
        assert freed() is None
    finally:
        gc.enable()


def test_missing_and_corrupted_models(store, tmp_path):
    with pytest.raises(ModelNotFound):
        store.get_model("zzz")
    (tmp_path / "a" / "network.onnx").write_bytes(b"broken")
    with pytest.raises(ModelUnavailable):
        store.get_model("a")
    ready, problems = store.check_ready()
    assert not ready and set(problems) == {"a"}


def test_install_replace_and_delete(store, tmp_path):
    data = bundle_to_zip(tmp_path / "b")
    summary, created = store.install_zip(data, "copy")
    assert created and summary["id"] == "copy"
    _, created = store.install_zip(data, "copy")
    assert not created
    with pytest.raises(InvalidBundle):
        store.install_zip(data[:-10], "copy")
    with pytest.raises(InvalidModelId):
        store.install_zip(data, "../x")
    store.delete("copy")
    assert store.model_ids() == ["a", "b"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "b"]
    with pytest.raises(ModelNotFound):
        store.delete("copy")


def test_deleted_model_is_dropped_from_the_cache(store, tmp_path):
    store.get_model("a")
    store.delete("a")
    with pytest.raises(ModelNotFound):
        store.get_model("a")
    shutil.rmtree(tmp_path / "b")
    assert store.list_models() == []


def test_a_bundle_corrupted_in_place_after_loading_is_caught(store, tmp_path):
    """Bytes of detail.npz changed on disk (same size, manifest untouched) once the model is loaded and validated."""
    assert store.check_ready() == (True, {})
    store.get_model("a").value([[0.0, 0.0, 0.0]])
    detail = tmp_path / "a" / "detail.npz"
    data = bytearray(detail.read_bytes())
    data[len(data) // 2] ^= 0xFF
    detail.write_bytes(bytes(data))
    with pytest.raises(ModelUnavailable, match="a"):
        store.get_model("a")
    ready, problems = store.check_ready()
    assert not ready and set(problems) == {"a"}
    listing = {entry["id"]: entry for entry in store.list_models()}
    assert listing["a"]["available"] is False and listing["a"]["problem"]
    assert listing["b"]["available"] is True and "problem" not in listing["b"]
    # the other model keeps answering
    np.testing.assert_allclose(store.get_model("b").value([[0.0, 0.0, 0.0]]), [-1.0], atol=1e-6)


def test_opening_the_store_repairs_what_a_killed_write_left(tmp_path):
    """A process killed between the two renames of an install, or before its clean-up, leaves no hole."""
    import os
    import time

    root = tmp_path / "store"
    make_sphere_bundle(root / ".a.old-0123abcd", name="a")  # killed after moving the old 'a' aside
    make_sphere_bundle(root / "b", name="b")
    make_sphere_bundle(root / ".b.old-89abcdef", name="b")  # killed after installing the new 'b'
    make_sphere_bundle(root / ".c.tmp-00000000", name="c")  # an old, interrupted write
    make_sphere_bundle(root / ".d.tmp-11111111", name="d")  # a write in progress elsewhere (young)
    make_sphere_bundle(root / ".e.deleted-22222222", name="e")  # a committed deletion
    old = time.time() - 2 * 3600
    os.utime(root / ".c.tmp-00000000", (old, old))
    with ThreadPoolExecutor(1) as pool:
        store = ModelStore(root, pool)
        assert store.model_ids() == ["a", "b"]
        assert store.recovered["restored"] == ["a"]
        assert sorted(store.recovered["removed"]) == [".b.old-89abcdef", ".c.tmp-00000000", ".e.deleted-22222222"]
        assert sorted(p.name for p in root.iterdir()) == [".d.tmp-11111111", "a", "b"]
        assert store.check_ready() == (True, {})
        np.testing.assert_allclose(store.get_model("a").value([[0.0, 0.0, 0.0]]), [-0.5], atol=1e-6)


def _filesystem_swaps(directory):
    """Whether ``directory``'s filesystem can exchange two directories (checked on two scratch ones, then removed)."""
    from lipsdf.service.core.atomic_swap import exchange

    first, second = directory / ".swap-x", directory / ".swap-y"
    first.mkdir(), second.mkdir()
    (first / "name").write_text("x")
    try:
        swapped = exchange(first, second)
        assert not swapped or (second / "name").read_text() == "x"
        with pytest.raises(OSError):
            exchange(first, directory / "missing")
        return swapped
    finally:
        shutil.rmtree(first), shutil.rmtree(second)


def test_a_replaced_model_is_never_missing(store, tmp_path, monkeypatch):
    """Every rename of a replacing install leaves the model's directory in place (the two directories are swapped)."""
    from lipsdf.service.core import bundle as bundle_module

    if not _filesystem_swaps(tmp_path):
        pytest.skip("this filesystem cannot exchange directories: installs use two renames (tested below)")

    destination = tmp_path / "b"
    real_rename = bundle_module.os.rename
    seen = []

    def watched_rename(source, target):
        seen.append(destination.is_dir())
        real_rename(source, target)
        seen.append(destination.is_dir())

    monkeypatch.setattr(bundle_module.os, "rename", watched_rename)
    data = bundle_to_zip(tmp_path / "a")
    _, created = store.install_zip(data, "b")
    assert not created and seen and all(seen)
    assert store.get_model("b").value([[0.0, 0.0, 0.0]])[0] == pytest.approx(-0.5, abs=1e-5)  # a's scale now
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "b"]  # the old bundle removed


def test_a_replacing_install_falls_back_to_two_renames_where_it_cannot_swap(store, tmp_path, monkeypatch):
    from lipsdf.service.core import bundle as bundle_module

    monkeypatch.setattr(bundle_module, "exchange", lambda *paths: False)
    _, created = store.install_zip(bundle_to_zip(tmp_path / "a"), "b")
    assert not created and store.get_model("b").value([[0.0, 0.0, 0.0]])[0] == pytest.approx(-0.5, abs=1e-5)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "b"]
