"""Check a Franka Panda trajectory against a scene of fitted models, with sweeps, and compare with pybullet.

The Panda URDF that ships with pybullet (``pybullet_data/franka_panda``)
gives the arm; pybullet's forward kinematics gives each link's pose at every
configuration of a joint-space trajectory. Each link is approximated by
spheres fitted to its collision mesh (k-means centres of its surface and
volume samples, each radius reaching its farthest sample). The obstacles are
fitted lipsdf models placed in a scene (``POST /v1/scenes``), so one query
answers for all of them:

* every configuration: the clearance of all the arm's spheres (one batched
  ``clearance`` query for the whole trajectory) and whether each
  configuration is *certified* free;
* every motion between consecutive configurations: the spheres' straight
  moves as swept spheres (``sweep``), each radius grown by how far the link's
  real (curved) motion leaves the straight line at mid-step, so that an
  obstacle between two free configurations is caught;
* pybullet's own ``getClosestPoints`` between the arm's links (convex hulls of
  the same collision meshes) and the obstacles' original meshes (their convex
  hulls: pybullet's distances between concave triangle meshes are not
  reliable, so the comparison is exact for convex obstacles) at every
  configuration, timed against lipsdf.

It prints one row per configuration and a summary: agreement of the
collision verdicts, missed contacts (pybullet touching, lipsdf certified free:
must be 0), contacts found by sweeps between free configurations, and the
time per configuration of each.

Needs ``pip install 'lipsdf[examples]'`` (the client, pybullet and trimesh;
never a dependency of the service). Obstacles are ``MODEL=MESH@x,y,z`` (a
model on the server, the mesh it was fitted from, its translation in metres;
append ``,qw,qx,qy,qz`` for a rotation)::

    python examples/panda_planning_check.py --write-obstacles /tmp/obstacles   # three meshes at robot scale
    for name in post shelf plate; do lipsdf fit /tmp/obstacles/$name.obj --out store/$name --preset fast; done
    lipsdf serve --store store &
    python examples/panda_planning_check.py --url http://127.0.0.1:8000 \\
        --obstacle post=/tmp/obstacles/post.obj@0.45,-0.35,0.3 \\
        --obstacle shelf=/tmp/obstacles/shelf.obj@0.55,0.3,0.25 \\
        --obstacle plate=/tmp/obstacles/plate.obj@0.6,0.0,0.65

Any client error ends the script with one line on stderr and exit code 1.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lipsdf import Client, LipsdfError

ARM_JOINTS = 7
# a swing across the workspace through three waypoints (radians)
WAYPOINTS = np.array([
    [-1.2, 0.2, 0.0, -1.9, 0.0, 2.1, 0.8],
    [0.0, 0.45, 0.0, -1.4, 0.0, 1.9, 0.8],
    [1.2, 0.2, 0.0, -1.9, 0.0, 2.1, 0.8],
])


@dataclass
class LinkSpheres:
    """Spheres of one collision shape, in the frame of that shape."""

    link: int
    centers: np.ndarray  # (m, 3)
    radii: np.ndarray  # (m,)
    local_position: np.ndarray  # shape frame in the link's centre-of-mass frame (pybullet's convention)
    local_orientation: np.ndarray  # quaternion x, y, z, w


def rotation(quaternion_xyzw) -> np.ndarray:
    x, y, z, w = quaternion_xyzw
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def fit_spheres(mesh_file: str, scale, count: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(centres (count, 3), radii (count,)) covering a collision mesh's surface and convex hull samples."""
    import trimesh
    from scipy.cluster.vq import kmeans2

    mesh = trimesh.load(mesh_file, force="mesh")
    mesh.apply_scale(np.asarray(scale, dtype=np.float64))
    surface = mesh.sample(3000, seed=int(rng.integers(1 << 31)))
    hull = mesh.convex_hull
    inside = trimesh.sample.volume_mesh(hull, 3000, seed=int(rng.integers(1 << 31)))
    points = np.concatenate([surface, hull.vertices, inside])
    centers, labels = kmeans2(points, count, seed=int(rng.integers(1 << 31)), minit="++")
    radii = np.array([np.linalg.norm(points[labels == k] - centers[k], axis=1).max(initial=0.0)
                      for k in range(len(centers))])
    keep = np.bincount(labels, minlength=len(centers)) > 0
    return centers[keep], radii[keep]


class Panda:
    """The arm in a pybullet DIRECT session, with its links' spheres."""

    def __init__(self, pybullet, spheres_per_link: int, rng: np.random.Generator):
        import pybullet_data

        self.p = pybullet
        self.client = pybullet.connect(pybullet.DIRECT)
        path = os.path.join(pybullet_data.getDataPath(), "franka_panda", "panda.urdf")
        self.robot = pybullet.loadURDF(path, useFixedBase=True, physicsClientId=self.client)
        self.joints = [j for j in range(pybullet.getNumJoints(self.robot, physicsClientId=self.client))
                       if pybullet.getJointInfo(self.robot, j, physicsClientId=self.client)[2]
                       != pybullet.JOINT_FIXED][:ARM_JOINTS]
        self.links = [-1] + list(range(pybullet.getNumJoints(self.robot, physicsClientId=self.client)))
        self.shapes: list[LinkSpheres] = []
        for link in self.links:
            for shape in pybullet.getCollisionShapeData(self.robot, link, physicsClientId=self.client):
                if shape[2] != pybullet.GEOM_MESH:
                    continue
                centers, radii = fit_spheres(shape[4].decode() if isinstance(shape[4], bytes) else shape[4],
                                             shape[3], spheres_per_link, rng)
                self.shapes.append(LinkSpheres(link, centers, radii, np.asarray(shape[5]), np.asarray(shape[6])))
        self.radii = np.concatenate([s.radii for s in self.shapes])

    def set(self, q) -> None:
        for joint, angle in zip(self.joints, q):
            self.p.resetJointState(self.robot, joint, float(angle), physicsClientId=self.client)

    def sphere_centers(self, q) -> np.ndarray:
        """(S, 3) world centres of every link sphere at configuration ``q``."""
        self.set(q)
        parts = []
        for shape in self.shapes:
            if shape.link == -1:
                position, orientation = self.p.getBasePositionAndOrientation(self.robot, physicsClientId=self.client)
            else:
                state = self.p.getLinkState(self.robot, shape.link, computeForwardKinematics=True,
                                            physicsClientId=self.client)
                position, orientation = state[0], state[1]  # the link's centre-of-mass frame
            frame = rotation(orientation)
            shape_origin = np.asarray(position) + frame @ shape.local_position
            shape_frame = frame @ rotation(shape.local_orientation)
            parts.append(shape.centers @ shape_frame.T + shape_origin)
        return np.concatenate(parts)


def parse_obstacle(text: str) -> tuple[str, Path, np.ndarray, np.ndarray]:
    """``MODEL=MESH@x,y,z[,qw,qx,qy,qz]`` -> (model, mesh, translation, quaternion w, x, y, z)."""
    try:
        model, rest = text.split("=", 1)
        mesh, placement = rest.rsplit("@", 1)
        numbers = [float(v) for v in placement.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"obstacle {text!r} is not MODEL=MESH@x,y,z[,qw,qx,qy,qz]") from None
    if len(numbers) not in (3, 7):
        raise argparse.ArgumentTypeError(f"obstacle {text!r}: give x,y,z or x,y,z,qw,qx,qy,qz")
    quaternion = np.asarray(numbers[3:] or [1.0, 0.0, 0.0, 0.0])
    return model, Path(mesh), np.asarray(numbers[:3]), quaternion / np.linalg.norm(quaternion)


def trajectory(steps: int) -> np.ndarray:
    """(steps, 7) joint configurations along the waypoints, evenly spaced in joint space."""
    segments = np.linalg.norm(np.diff(WAYPOINTS, axis=0), axis=1)
    at = np.linspace(0.0, segments.sum(), steps)
    edges = np.concatenate([[0.0], np.cumsum(segments)])
    index = np.clip(np.searchsorted(edges, at, side="right") - 1, 0, len(segments) - 1)
    fraction = (at - edges[index]) / segments[index]
    return WAYPOINTS[index] + fraction[:, None] * (WAYPOINTS[index + 1] - WAYPOINTS[index])


def pybullet_distances(panda: Panda, bodies: list[int], configurations: np.ndarray, reach: float) -> np.ndarray:
    """(T,) least distance between the arm's links and the obstacles (negative: penetration; > reach: inf)."""
    p = panda.p
    least = np.full(len(configurations), np.inf)
    for row, q in enumerate(configurations):
        panda.set(q)
        p.performCollisionDetection(physicsClientId=panda.client)
        for body in bodies:
            for contact in p.getClosestPoints(panda.robot, body, reach, physicsClientId=panda.client):
                least[row] = min(least[row], contact[8])
    return least


def write_obstacles(directory: Path) -> None:
    """Three obstacle meshes at robot scale (metres): a post, a shelf board and a thin plate."""
    import trimesh

    directory.mkdir(parents=True, exist_ok=True)
    meshes = {"post": trimesh.creation.cylinder(radius=0.05, height=0.6, sections=48),
              "shelf": trimesh.creation.box(extents=[0.3, 0.25, 0.04]),
              "plate": trimesh.creation.box(extents=[0.02, 0.35, 0.35])}
    for name, mesh in meshes.items():
        mesh.export(directory / f"{name}.obj")
        print(f"{directory / name}.obj: {len(mesh.faces)} faces, extents {np.round(mesh.extents, 3).tolist()} m")


def run(args) -> int:
    import pybullet

    rng = np.random.default_rng(args.seed)
    panda = Panda(pybullet, args.spheres_per_link, rng)
    configurations = trajectory(args.steps)
    centers = np.stack([panda.sphere_centers(q) for q in configurations])  # (T, S, 3)
    middles = np.stack([panda.sphere_centers(q) for q in 0.5 * (configurations[1:] + configurations[:-1])])
    # how far each sphere's real motion leaves the straight line at mid-step
    bulge = np.linalg.norm(middles - 0.5 * (centers[1:] + centers[:-1]), axis=2)

    bodies = []
    for _, mesh, translation, quaternion in args.obstacle:
        # pybullet's distances are reliable between convex shapes: a mesh becomes its convex hull (exact for
        # convex obstacles; split a concave one with pybullet.vhacd first)
        shape = pybullet.createCollisionShape(pybullet.GEOM_MESH, fileName=str(mesh), physicsClientId=panda.client)
        w, x, y, z = quaternion
        bodies.append(pybullet.createMultiBody(0, shape, basePosition=translation.tolist(),
                                               baseOrientation=[x, y, z, w], physicsClientId=panda.client))

    steps, spheres = centers.shape[:2]
    with Client(args.url, api_key=args.api_key) as client:
        scene = client.create_scene([(model, (translation, quaternion))
                                     for model, _, translation, quaternion in args.obstacle],
                                    scene_id=args.scene, replace=True)
        scene.clearance(centers[:1].reshape(-1, 3), panda.radii)  # the models load before timing
        started = time.perf_counter()
        clearance, free, nearest = scene.clearance(centers.reshape(-1, 3), np.tile(panda.radii, steps))
        lipsdf_seconds = time.perf_counter() - started
        starts, ends = centers[:-1].reshape(-1, 3), centers[1:].reshape(-1, 3)
        started = time.perf_counter()
        sweep = scene.sweep(starts, ends, np.tile(panda.radii, steps - 1) + bulge.reshape(-1))
        sweep_seconds = time.perf_counter() - started
    per_sphere = clearance.reshape(steps, spheres)
    worst = per_sphere.argmin(axis=1)
    clearance = per_sphere[np.arange(steps), worst]
    nearest = nearest.reshape(steps, spheres)[np.arange(steps), worst]  # the obstacle nearest the arm
    free = free.reshape(steps, spheres).all(axis=1)
    motion_free = sweep.certified_free.reshape(steps - 1, spheres).all(axis=1)

    started = time.perf_counter()
    reference = pybullet_distances(panda, bodies, configurations, args.reach)
    pybullet_seconds = time.perf_counter() - started
    pybullet.disconnect(panda.client)

    touching = reference < 0.0
    names = [model for model, _, _, _ in args.obstacle]
    print(f"{'step':>4} {'pybullet dist (m)':>18} {'lipsdf clearance (m)':>21} {'nearest':>10} {'certified free':>15} "
          f"{'motion to next':>15}")
    for row in range(steps):
        motion = "" if row == steps - 1 else ("free" if motion_free[row] else "may touch")
        distance = f"{reference[row]:.4f}" if np.isfinite(reference[row]) else f"> {args.reach:g}"
        print(f"{row:>4} {distance:>18} {clearance[row]:>21.4f} {names[nearest[row]]:>10} "
              f"{'yes' if free[row] else 'no':>15} {motion:>15}")
    missed = int((touching & free).sum())
    agree = float(np.mean(touching == ~free))
    caught = int(((free[:-1] & free[1:]) & ~motion_free).sum())
    print()
    print(f"spheres: {spheres} over {len(panda.shapes)} links; configurations: {steps}; obstacles: {len(bodies)}")
    print(f"pybullet contacts: {int(touching.sum())}; lipsdf not certified free: {int((~free).sum())}; "
          f"verdicts agree on {agree:.0%}; missed contacts (pybullet touching, lipsdf free): {missed}")
    finite = np.isfinite(reference)
    if finite.any():
        gap = clearance[finite] - reference[finite]
        print(f"lipsdf clearance - pybullet distance: median {np.median(gap):+.4f} m, range [{gap.min():+.4f}, "
              f"{gap.max():+.4f}] m (the spheres enclose the links, so lipsdf's is the more cautious)")
    print(f"motions not proven free between two certified-free configurations: {caught}")
    print(f"time per configuration: lipsdf clearance {1e3 * lipsdf_seconds / steps:.2f} ms (one batched query), "
          f"lipsdf sweep {1e3 * sweep_seconds / max(steps - 1, 1):.2f} ms, pybullet getClosestPoints "
          f"{1e3 * pybullet_seconds / steps:.2f} ms")
    return 0 if missed == 0 else 2


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--url", default="http://127.0.0.1:8000")
    parser.add_argument("--api-key")
    parser.add_argument("--obstacle", type=parse_obstacle, action="append", default=[],
                        help="MODEL=MESH@x,y,z[,qw,qx,qy,qz] (1 to 3 of them)")
    parser.add_argument("--scene", default="panda-cell", help="id of the scene to create or replace")
    parser.add_argument("--steps", type=int, default=40, help="configurations along the trajectory")
    parser.add_argument("--spheres-per-link", type=int, default=6)
    parser.add_argument("--reach", type=float, default=1.0, help="pybullet's distance search radius (m)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--write-obstacles", type=Path, metavar="DIR",
                        help="write three obstacle meshes at robot scale into DIR and exit")
    args = parser.parse_args(argv)
    if args.write_obstacles:
        write_obstacles(args.write_obstacles)
        return 0
    if not 1 <= len(args.obstacle) <= 3:
        parser.error("give one to three --obstacle MODEL=MESH@x,y,z")
    try:
        import pybullet  # noqa: F401
    except ImportError:
        print("this example needs pybullet: pip install 'lipsdf[examples]'", file=sys.stderr)
        return 1
    try:
        return run(args)
    except LipsdfError as exc:
        print(f"lipsdf: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
