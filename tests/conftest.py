"""Session hooks: the container image builds start in the background and the docker tests run last."""

from __future__ import annotations

from tests import image_builds


def pytest_collection_modifyitems(config, items):
    # after the rest, so that the image builds have run beside it by then (sorted() is stable)
    items[:] = sorted(items, key=lambda item: item.get_closest_marker("docker") is not None)


def pytest_collection_finish(session):
    needs_images = any({"service_image", "worker_image"}.intersection(getattr(item, "fixturenames", ()))
                       for item in session.items)
    if needs_images and not session.config.option.collectonly and image_builds.podman_unavailable() is None:
        image_builds.start_builds()
