"""Collision check of a robot arm against a fitted model, through the lipsdf client.

A three-joint arm (base yaw, shoulder and elbow pitch) is approximated by
spheres along its two links. It sweeps along a joint-space trajectory past the
model; for every time step the script reports

* the minimum clearance over the arm's spheres (F(centre) - radius, world units),
* whether every sphere is *certified* free (the server proved it touches nothing),
* for spheres that are not certified free, the push that moves each one out of
  collision: the unit gradient of F at its centre times the missing clearance
  (plus a margin), a first-order correction a planner can map to joints through
  the arm's Jacobian.

All spheres of the whole trajectory go to the server as one batch (the client
splits it into chunks and reassembles it), so this is one clearance query and
one gradient query however long the trajectory is.

Needs only the client (``pip install 'lipsdf[client]'``). Usage, after the README walkthrough has
fitted the model ``torus`` from ``examples/meshes/rippled-torus.obj``::

    lipsdf serve --store store &
    python examples/collision_check.py [--url http://127.0.0.1:8000] [--model torus] [--steps 40] [--json]

Any client error (no server, unknown model, bad key) ends the script with one line on stderr and exit code 1.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from lipsdf import Client, LipsdfError


def model_frame(info: dict) -> tuple[np.ndarray, float]:
    """(centre (3,), scale) of the model in world units, from its manifest."""
    normalisation = info["normalisation"]
    return np.asarray(normalisation["center"], dtype=np.float64), float(normalisation["scale"])


def arm_spheres(
    joints: np.ndarray, base: np.ndarray, link_lengths: tuple[float, float], spheres_per_link: int, radius: float
) -> tuple[np.ndarray, np.ndarray]:
    """Sphere centres and radii of the arm at each joint configuration.

    Parameters
    ----------
    joints : (T, 3) float
      Base yaw, shoulder pitch and elbow pitch (radians) per time step.
    base : (3,) float
      Position of the shoulder.

    Returns
    -------
    centers : (T, S, 3) float64
      S = 2 * spheres_per_link sphere centres per step.
    radii : (S,) float64
      The forearm's spheres are slightly thinner.
    """
    yaw, shoulder, elbow = joints[:, 0], joints[:, 1], joints[:, 2]
    heading = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], axis=1)
    up = np.array([0.0, 0.0, 1.0])

    def link_direction(pitch: np.ndarray) -> np.ndarray:
        return np.cos(pitch)[:, None] * heading + np.sin(pitch)[:, None] * up

    elbow_position = base + link_lengths[0] * link_direction(shoulder)
    fractions = (np.arange(spheres_per_link) + 0.5) / spheres_per_link
    upper = base + fractions[None, :, None] * (elbow_position - base)[:, None, :]
    forearm = elbow_position[:, None, :] + (
        fractions[None, :, None] * link_lengths[1] * link_direction(shoulder + elbow)[:, None, :]
    )
    radii = np.concatenate([np.full(spheres_per_link, radius), np.full(spheres_per_link, 0.8 * radius)])
    return np.concatenate([upper, forearm], axis=1), radii


def trajectory(steps: int) -> np.ndarray:
    """(steps, 3) joint angles: the arm swings its yaw across the model while reaching down."""
    phase = np.linspace(0.0, 1.0, steps)
    yaw = -0.7 + 1.4 * phase
    shoulder = 0.35 - 0.25 * np.sin(np.pi * phase)
    elbow = -0.5 * np.sin(np.pi * phase)
    return np.stack([yaw, shoulder, elbow], axis=1)


def check(model, steps: int, spheres_per_link: int, margin_fraction: float = 0.01) -> dict[str, np.ndarray]:
    """Run the collision check over the whole trajectory.

    Returns
    -------
    dict of arrays, T = steps, S = spheres per step
      ``centers`` (T, S, 3), ``radii`` (S,), ``clearance`` (T, S),
      ``certified_free`` (T, S) bool and ``pushes`` (T, S, 3): the move that
      takes each sphere that is not certified free out of collision, with a
      margin of ``margin_fraction`` of the model's scale (zero for free spheres).
    """
    center, scale = model_frame(model.info)
    base = center - np.array([1.6 * scale, 0.0, 0.0])
    link_lengths = (1.0 * scale, 1.0 * scale)
    centers, radii = arm_spheres(trajectory(steps), base, link_lengths, spheres_per_link, 0.08 * scale)
    count = centers.shape[1]

    clearance, certified_free = model.clearance(centers.reshape(-1, 3), np.tile(radii, steps))
    clearance = clearance.reshape(steps, count)
    certified_free = certified_free.reshape(steps, count)

    # Only spheres that are not proven free need a correction.
    pushes = np.zeros((steps, count, 3))
    unsafe = ~certified_free
    if unsafe.any():
        _, gradient = model.gradient(centers[unsafe])
        norm = np.linalg.norm(gradient, axis=1, keepdims=True)
        direction = gradient / np.where(norm > 0, norm, 1.0)
        missing = np.maximum(0.0, -clearance[unsafe]) + margin_fraction * scale
        pushes[unsafe] = direction * missing[:, None]
    return {
        "centers": centers,
        "radii": radii,
        "clearance": clearance,
        "certified_free": certified_free,
        "pushes": pushes,
    }


def summarize(result: dict[str, np.ndarray]) -> dict[str, list]:
    """Per time step: minimum clearance, all spheres certified free, spheres colliding, longest push."""
    return {
        "min_clearance": result["clearance"].min(axis=1).tolist(),
        "certified_free": result["certified_free"].all(axis=1).tolist(),
        "spheres_in_collision": (result["clearance"] <= 0).sum(axis=1).tolist(),
        "max_push": np.linalg.norm(result["pushes"], axis=2).max(axis=1).tolist(),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--url", default="http://127.0.0.1:8000", help="the lipsdf service (default: %(default)s)")
    parser.add_argument("--model", default="torus", help="model to check against (default: %(default)s, the "
                        "README walkthrough's)")
    parser.add_argument("--steps", type=int, default=40, help="time steps along the trajectory")
    parser.add_argument("--spheres-per-link", type=int, default=6)
    parser.add_argument("--transport", choices=["binary", "json"], default="binary")
    parser.add_argument("--json", action="store_true", help="print the results as JSON instead of a table")
    args = parser.parse_args(argv)

    try:
        with Client(args.url, transport=args.transport) as lipsdf:
            report = summarize(check(lipsdf.model(args.model), args.steps, args.spheres_per_link))
    except LipsdfError as exc:
        print(f"collision_check: error: {exc}", file=sys.stderr)
        return 1

    if args.json:
        json.dump(report, sys.stdout)
        print()
        return 0
    print(f"{'step':>4}  {'min clearance':>13}  {'certified free':>14}  {'colliding':>9}  {'max push':>9}")
    for step in range(args.steps):
        print(
            f"{step:4d}  {report['min_clearance'][step]:13.4f}  {str(report['certified_free'][step]):>14}"
            f"  {report['spheres_in_collision'][step]:9d}  {report['max_push'][step]:9.4f}"
        )
    free = sum(report["certified_free"])
    print(f"{free} of {args.steps} steps certified collision-free")
    return 0


if __name__ == "__main__":
    sys.exit(main())
