"""Scenes in the core: poses, the far-field bound and the union's queries against exact oracles.

The objects are analytic bundles (exact sphere networks, one with a random
detail field, and an exact thin plate), so every scene answer has a closed
form or the minimum of the objects' own answers to compare with.
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from onnx import helper, numpy_helper

from lipsdf.service.core.bundle import write_bundle
from lipsdf.service.core.engine import EngineConfig, SdfModel
from lipsdf.service.core.errors import InvalidInput
from lipsdf.service.core.scene_field import SceneField
from lipsdf.service.core.scenes import matrix_to_quaternion, parse_pose, quaternion_to_matrix
from tests.service_fixtures import SPHERE_RADIUS, bumpy_model, make_sphere_bundle, sdf_network

PLATE_HALF = np.array([0.4, 0.4, 0.01])  # normalised half-extents of the thin plate


@pytest.fixture(scope="module")
def executor():
    with ThreadPoolExecutor(2) as pool:
        yield pool


def random_rotation(rng) -> np.ndarray:
    q = rng.normal(size=4)
    return quaternion_to_matrix(q / np.linalg.norm(q))


def pose(rotation, translation) -> np.ndarray:
    matrix = np.eye(4)
    matrix[:3, :3], matrix[:3, 3] = rotation, translation
    return matrix


# ---------------------------------------------------------------- poses

def test_both_pose_forms_give_the_same_rigid_transform():
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        t = rng.normal(size=3)
        from_quaternion = parse_pose({"translation": t.tolist(), "rotation": q.tolist()})
        from_matrix = parse_pose(from_quaternion.tolist())
        np.testing.assert_allclose(from_matrix, from_quaternion, atol=1e-12)
        rotation = from_matrix[:3, :3]
        np.testing.assert_allclose(rotation.T @ rotation, np.eye(3), atol=1e-12)
        back = matrix_to_quaternion(rotation)
        np.testing.assert_allclose(back, q if q[0] >= 0 else -q, atol=1e-9)
    # a quarter turn about z, both ways: x goes to y
    quarter = parse_pose({"rotation": [math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)]})
    np.testing.assert_allclose(quarter[:3, :3] @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(parse_pose({}), np.eye(4))
    # a float32 round trip of a rotation is accepted and made exactly rigid
    noisy = parse_pose(np.asarray(quarter, dtype=np.float32).astype(np.float64).tolist())
    np.testing.assert_allclose(noisy[:3, :3].T @ noisy[:3, :3], np.eye(3), atol=1e-14)


def test_a_list_of_poses_reads_as_each_pose_alone_and_names_a_bad_one():
    from lipsdf.service.core.scenes import parse_objects, parse_poses

    rng = np.random.default_rng(9)
    pairs = [{"translation": rng.normal(size=3).tolist(), "rotation": (q / np.linalg.norm(q)).tolist()}
             for q in rng.normal(size=(30, 4))]
    matrices = [parse_pose(pair).tolist() for pair in pairs]
    for poses in (pairs, matrices, pairs[:10] + matrices[10:]):
        np.testing.assert_allclose(parse_poses(poses, 30), np.stack([parse_pose(p) for p in poses]), atol=1e-12)
    _, from_objects = parse_objects([{"model": "m", "pose": p} for p in matrices[:5]] + [{"model": "m"}])
    np.testing.assert_allclose(from_objects[5], np.eye(4))
    bad = [dict(pair) for pair in pairs]
    bad[17]["rotation"] = [0.0, 0.0, 0.0, 3.0]
    with pytest.raises(InvalidInput, match=r"poses\[17\]\.rotation must be a unit quaternion"):
        parse_poses(bad, 30)
    sheared = [list(map(list, m)) for m in matrices]
    sheared[4][0][1] += 0.01
    with pytest.raises(InvalidInput, match=r"poses\[4\] is not rigid"):
        parse_poses(sheared, 30)


@pytest.mark.parametrize("value, message", [
    ((np.diag([2.0, 1.0, 1.0, 1.0])).tolist(), "not orthonormal"),
    ((np.diag([-1.0, 1.0, 1.0, 1.0])).tolist(), "mirrors"),
    ([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]], "last row"),
    ([[1, 0.1, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], "not orthonormal"),
    ([[1, 0, 0], [0, 1, 0], [0, 0, 1]], "shape"),
    ([[1, 0, 0, float("nan")], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], "finite"),
    ({"rotation": [2.0, 0.0, 0.0, 0.0]}, "unit quaternion"),
    ({"rotation": [0.0, 0.0, 0.0, 0.0]}, "unit quaternion"),
    ({"rotation": [1.0, 0.0, 0.0]}, "shape"),
    ({"translation": [0.0, "x", 0.0]}, "numbers"),
    ({"position": [0.0, 0.0, 0.0]}, "unknown key"),
    ("identity", "numbers"),
])
def test_bad_poses_are_refused_with_the_reason(value, message):
    with pytest.raises(InvalidInput, match=message):
        parse_pose(value, "objects[0].pose")


# ---------------------------------------------------------------- the far-field bound

def test_the_far_field_bound_never_exceeds_F_and_its_balls_hold_no_zero(tmp_path, executor):
    model, oracle = bumpy_model("quadratic", tmp_path, executor, np.array([1.0, -2.0, 0.5]), 2.0)
    bound = model.far_field_bound()
    assert bound.nbytes <= 1 << 20 and bound.describe()["reach"] >= 1e6
    rng = np.random.default_rng(1)
    directions = rng.normal(size=(20000, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    distance = np.exp(rng.uniform(np.log(0.05), np.log(1e5), size=20000))
    x = directions * (0.6 + distance)[:, None]  # normalised, from just outside the sphere to 1e5 away
    world = model.center + model.scale * x
    lower = bound.lower_bound(x)
    exact = oracle(world) / model.scale
    outside = (x < bound.box_lo).any(axis=1) | (x > bound.box_hi).any(axis=1)
    assert np.isneginf(lower[~outside]).all()
    assert (lower[outside] <= exact[outside]).all()
    assert (lower[outside] <= model.value(world[outside]) / model.scale).all()  # the computed F too
    # and it is useful: beyond one model size from the box it keeps most of the distance
    far = outside & (distance > 2.0)
    assert (lower[far] > 0.6 * exact[far]).all()
    # the ball of the free radius holds F > 0 (dense samples on its boundary and inside)
    radius = bound.free_radius(x[:300])
    assert (radius[~outside[:300]] == 0).all()
    for centre, r in zip(x[:300][radius > 0], radius[radius > 0]):
        samples = centre + rng.normal(size=(50, 3)) * r / math.sqrt(3) * 0.99
        samples = samples[np.linalg.norm(samples - centre, axis=1) < r]
        assert (oracle(model.center + model.scale * samples) > 0).all()


# ---------------------------------------------------------------- the union

SPHERES = [  # (bundle centre, scale) of the three analytic spheres
    (np.array([0.0, 0.0, 0.0]), 1.0),
    (np.array([1.0, -2.0, 0.5]), 2.0),
    (np.array([-0.5, 0.3, 0.0]), 0.5),
]


@pytest.fixture(scope="module")
def scene(tmp_path_factory, executor):
    """Three objects: two exact spheres and a bumpy sphere, at random rigid poses, far enough apart."""
    root = tmp_path_factory.mktemp("scene")
    rng = np.random.default_rng(2)
    models, oracles = [], []
    for index, (center, scale) in enumerate(SPHERES[:2]):
        bundle = make_sphere_bundle(root / f"sphere{index}", center=center, scale=scale)
        models.append(SdfModel(bundle, executor, EngineConfig(chunk_points=256)))
        oracles.append(lambda p, c=center, s=scale: np.linalg.norm(p - c, axis=1) - SPHERE_RADIUS * s)
    bumpy, bumpy_oracle = bumpy_model("quadratic", root, executor, SPHERES[2][0], SPHERES[2][1])
    models.append(bumpy)
    oracles.append(bumpy_oracle)
    poses = np.stack([pose(random_rotation(rng), translation)
                      for translation in ([0.0, 0.0, 0.0], [3.0, 1.0, 0.0], [0.0, 2.5, 1.0])])
    for model in models:  # the scene's answers and each object's own are then marched with the same certificates
        model.warm(timeout=None)
    return models, oracles, poses


def local_points(poses, k, world):
    """World points in object k's frame by the inverse 4x4 (not the code's formula)."""
    homogeneous = np.column_stack([world, np.ones(len(world))])
    return (np.linalg.inv(poses[k]) @ homogeneous.T).T[:, :3]


def exact_scene(models, oracles, poses, world):
    return np.stack([oracle(local_points(poses, k, world)) for k, oracle in enumerate(oracles)], axis=1)


def world_points(rng, n, spread=4.0):
    return np.array([1.5, 1.2, 0.3]) + rng.uniform(-spread, spread, size=(n, 3))


@pytest.mark.parametrize("far_field", [True, False], ids=["far field", "every object"])
def test_scene_value_and_gradient_are_the_minimum_over_the_objects(scene, far_field):
    models, oracles, poses = scene
    field = SceneField(models, poses, far_field=far_field)
    rng = np.random.default_rng(3)
    world = world_points(rng, 4000)
    own = np.stack([model.value(local_points(poses, k, world)) for k, model in enumerate(models)], axis=1)
    distance, objects = field.value(world)
    np.testing.assert_allclose(distance, own.min(axis=1), rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(objects, own.argmin(axis=1))
    exact = exact_scene(models, oracles, poses, world)
    np.testing.assert_allclose(distance, exact.min(axis=1), atol=1e-5)
    g_distance, gradient, g_objects = field.gradient(world)
    np.testing.assert_allclose(g_distance, distance, rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(g_objects, objects)
    # the winner's gradient, rotated into the world: finite differences of the exact union
    step = 1e-5
    plain = np.array([0, 1])
    rows = np.flatnonzero(np.isin(objects, plain))[:200]
    numeric = np.stack([(exact_scene(models, oracles, poses, world[rows] + step * e).min(axis=1)
                         - exact_scene(models, oracles, poses, world[rows] - step * e).min(axis=1)) / (2 * step)
                        for e in np.eye(3)], axis=1)
    np.testing.assert_allclose(gradient[rows], numeric, atol=1e-3)


def test_far_objects_are_not_evaluated(scene, monkeypatch):
    """Points near object 0 cost one model's evaluation: the others are ruled out by their bounds."""
    models, _, poses = scene
    field = SceneField(models, poses)
    rng = np.random.default_rng(4)
    directions = rng.normal(size=(2000, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    near_zero = poses[0][:3, 3] + directions * rng.uniform(0.3, 0.9, size=(2000, 1))
    calls = {k: 0 for k in range(3)}
    for k, model in enumerate(models):
        original = model.value

        def counted(points, k=k, original=original):
            calls[k] += len(points)
            return original(points)

        monkeypatch.setattr(model, "value", counted)
    _, objects = field.value(near_zero)
    assert (objects == 0).all()
    assert calls[0] == 2000 and calls[1] == 0 and calls[2] == 0


def test_scene_clearance_is_the_minimum_and_its_flags_are_sound(scene):
    models, oracles, poses = scene
    field = SceneField(models, poses)
    rng = np.random.default_rng(5)
    centres = world_points(rng, 4000)
    radius = rng.uniform(0.0, 0.4, size=4000)
    spheres = np.column_stack([centres, radius])
    own = np.stack([model.clearance(np.column_stack([local_points(poses, k, centres), radius]))[0]
                    for k, model in enumerate(models)], axis=1)
    clearance, free, objects = field.clearance(spheres)
    np.testing.assert_allclose(clearance, own.min(axis=1), rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(objects, own.argmin(axis=1))
    gap = exact_scene(models, oracles, poses, centres).min(axis=1) - radius
    assert not free[gap <= 0].any()
    assert free[gap > np.maximum(0.05 * radius, 1e-3)].mean() > 0.9
    c_free, margin, c_objects = field.collision(spheres)
    assert not c_free[gap <= 0].any()
    assert (margin[c_free] <= gap[c_free] + 1e-5).all() and (margin[~c_free] == 0).all()
    assert c_free[gap > np.maximum(0.05 * radius, 1e-3)].mean() > 0.9
    assert (c_objects[c_free] == -1).all() and (c_objects[~c_free] >= 0).all()


def ray_sphere(origins, units, centre, radius):
    """Exact first hit parameter of unit rays with a sphere (inf for a miss; rays start outside)."""
    d = origins - centre
    b = np.einsum("ij,ij->i", d, units)
    disc = b * b - (np.einsum("ij,ij->i", d, d) - radius ** 2)
    t = -b - np.sqrt(np.maximum(disc, 0.0))
    return np.where((disc >= 0) & (t >= 0), t, np.inf)


def test_scene_raycast_returns_the_nearest_object_hit(scene):
    models, oracles, poses = scene
    field = SceneField(models, poses)
    rng = np.random.default_rng(6)
    origins = np.array([1.5, 1.2, 0.3]) + rng.normal(size=(1500, 3)) * 0.5 + np.array([0.0, 0.0, 8.0])
    targets = np.array([1.5, 1.2, 0.3]) + rng.uniform(-3.5, 3.5, size=(1500, 3))
    directions = targets - origins
    hit, t, points, normals, objects = field.raycast(origins, directions)
    units = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    # the two exact spheres' world centres and radii
    exact = np.full((1500, 2), np.inf)
    for k in range(2):
        centre, scale = SPHERES[k]
        exact[:, k] = ray_sphere(origins, units, poses[k][:3, :3] @ centre + poses[k][:3, 3], SPHERE_RADIUS * scale)
    own = []
    for k, model in enumerate(models):
        own_hit, own_t, _, _ = model.raycast(local_points(poses, k, origins), units @ poses[k][:3, :3])
        own.append(np.where(own_hit, own_t, np.inf))
    own = np.stack(own, axis=1)
    np.testing.assert_array_equal(hit, np.isfinite(own).any(axis=1))
    # the same marches up to the rounding of the transformed rays: both land where |F| <= the hit tolerance,
    # 1e-5 normalised, so up to 2e-5 world on the larger object
    np.testing.assert_allclose(t[hit], own.min(axis=1)[hit], atol=2e-5)
    np.testing.assert_array_equal(objects, np.where(hit, own.argmin(axis=1), -1))
    # against the exact spheres: never beyond the first crossing, and on the surface to the hit tolerance
    plain = hit & (objects < 2)
    assert (t[plain] <= exact.min(axis=1)[plain] + 1e-9).all()
    surface = exact_scene(models, oracles, poses, points[plain]).min(axis=1)
    assert np.abs(surface).max() <= 2e-5 + 1e-7  # 1e-5 x the larger scale
    np.testing.assert_allclose(points[hit], origins[hit] + t[hit, None] * units[hit], atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(normals[hit], axis=1), 1.0, atol=1e-6)
    assert np.isnan(t[~hit]).all() and np.isnan(points[~hit]).all()


def test_scene_closest_point_projects_onto_the_winning_object(scene):
    models, oracles, poses = scene
    field = SceneField(models, poses)
    rng = np.random.default_rng(7)
    world = world_points(rng, 300)
    closest, distance, converged, objects = field.closest_point(world, tolerance=1e-6)
    assert converged.mean() > 0.95
    rows = np.flatnonzero(converged)
    on_surface = np.array([oracles[objects[i]](local_points(poses, objects[i], closest[i:i + 1]))[0] for i in rows])
    assert np.abs(on_surface).max() < 1e-5
    np.testing.assert_allclose(distance, field.value(world)[0], rtol=1e-12)


def first_touch(start, end, r, centre, radius):
    d, offset = start - centre, end - start
    a = np.einsum("ij,ij->i", offset, offset)
    b = 2 * np.einsum("ij,ij->i", d, offset)
    c = np.einsum("ij,ij->i", d, d) - (radius + r) ** 2
    disc = b * b - 4 * a * c
    root = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2 * a)
    return np.where(c <= 0, 0.0, np.where((disc >= 0) & (root <= 1.0) & (root >= 0.0), root, np.inf))


def test_scene_sweeps_report_the_first_contact_and_its_object(scene):
    models, oracles, poses = scene
    field = SceneField(models, poses)
    rng = np.random.default_rng(8)
    start = world_points(rng, 3000)
    end = start + rng.normal(size=(3000, 3)) * 0.8
    radius = rng.uniform(0.0, 0.3, size=3000)
    free, contact, clearance, objects = field.sweep(np.column_stack([start, end, radius]))
    touch = np.stack([first_touch(start, end, radius, poses[k][:3, :3] @ SPHERES[k][0] + poses[k][:3, 3],
                                  SPHERE_RADIUS * SPHERES[k][1]) for k in range(2)], axis=1)
    # dense sampling along every segment (all three objects): the true least gap
    steps = np.linspace(0.0, 1.0, 201)
    gaps = np.stack([exact_scene(models, oracles, poses, start + s * (end - start)).min(axis=1) for s in steps])
    least_gap = gaps.min(axis=0) - radius
    assert not free[least_gap <= 0].any()
    assert (clearance[free] <= least_gap[free] + 1e-5).all()
    assert free[least_gap > np.maximum(0.05 * radius, 1e-3)].mean() > 0.9
    # contacts with the exact spheres never after the true first touch, and named by the object
    plain = ~free & (objects < 2) & np.isfinite(touch.min(axis=1))
    assert (contact[plain] <= touch.min(axis=1)[plain] + 1e-6).all()
    assert (objects[free] == -1).all() and np.isnan(contact[free]).all()
    # the answers are the objects' own sweeps combined
    own = [model.sweep(np.column_stack([local_points(poses, k, start), local_points(poses, k, end), radius]))
           for k, model in enumerate(models)]
    np.testing.assert_array_equal(free, np.all([o[0] for o in own], axis=0))
    own_contact = np.stack([np.where(o[0], np.inf, o[1]) for o in own], axis=1)
    np.testing.assert_allclose(contact[~free], own_contact.min(axis=1)[~free], rtol=1e-12)


def plate_network() -> bytes:
    """Exact SDF of the box of half-extents PLATE_HALF: |max(q, 0)| + min(max_i q_i, 0), q = |x| - h."""
    constants = [numpy_helper.from_array(PLATE_HALF.astype(np.float32), "half"),
                 numpy_helper.from_array(np.array(0.0, dtype=np.float32), "zero"),
                 numpy_helper.from_array(np.array([1], dtype=np.int64), "axis"),
                 numpy_helper.from_array(np.array(1e-30, dtype=np.float32), "tiny")]
    nodes = [
        helper.make_node("Abs", ["points"], ["absolute"]),
        helper.make_node("Sub", ["absolute", "half"], ["q"]),
        helper.make_node("Max", ["q", "zero"], ["outer"]),
        helper.make_node("Mul", ["outer", "outer"], ["outer2"]),
        helper.make_node("ReduceSum", ["outer2", "axis"], ["outer_sum"], keepdims=1),
        helper.make_node("Sqrt", ["outer_sum"], ["outer_norm"]),
        helper.make_node("ReduceMax", ["q"], ["q_max"], axes=[1], keepdims=1),
        helper.make_node("Min", ["q_max", "zero"], ["inner"]),
        helper.make_node("Add", ["outer_norm", "inner"], ["value"]),
        helper.make_node("Sign", ["points"], ["signs"]),
        helper.make_node("Max", ["outer_norm", "tiny"], ["safe_norm"]),
        helper.make_node("Div", ["outer", "safe_norm"], ["direction"]),
        helper.make_node("Mul", ["direction", "signs"], ["gradient"]),
    ]
    return sdf_network(nodes, constants, "plate_sdf")


def test_a_thin_plate_between_two_free_configurations_is_a_contact(tmp_path, executor):
    """Tunnelling through a scene: both ends certified free, the motion through the plate is not."""
    manifest = {"name": "plate", "created": "2024-01-01T00:00:00Z", "source": {"file_name": "plate.obj"},
                "normalisation": {"center": [0.0, 0.0, 0.0], "scale": 1.0},
                "network": {"input": "points", "outputs": ["value", "gradient"]},
                "detail": {"kernel": "quadratic", "sigma_normalised": 0.05, "sigma_world": 0.05,
                           "levels": [{"sigma_normalised": 0.05, "kernel": "quadratic", "count": 0}]},
                "lipschitz_bound": 1.0, "quality": {"note": "analytic plate"},
                "bounds_world": {"min": (-PLATE_HALF).tolist(), "max": PLATE_HALF.tolist()}}
    plate = SdfModel(write_bundle(tmp_path / "plate", manifest, plate_network(), np.zeros((0, 3), np.float32),
                                  np.zeros(0, np.float32)), executor)
    sphere = SdfModel(make_sphere_bundle(tmp_path / "sphere"), executor)
    # the plate stands upright at x = 2 (its normal along world x), the sphere at the origin
    upright = quaternion_to_matrix([math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0])
    field = SceneField([sphere, plate], np.stack([np.eye(4), pose(upright, [2.0, 0.0, 0.0])]))
    starts = np.array([[1.7, 0.0, 0.0], [1.7, 0.1, -0.2], [1.7, 0.0, 0.0]])
    ends = np.array([[2.3, 0.0, 0.0], [2.3, -0.1, 0.2], [1.95, 0.0, 0.0]])
    radius = np.array([0.02, 0.05, 0.02])
    _, ends_free, _ = field.clearance(np.column_stack([np.vstack([starts, ends]), np.tile(radius, 2)]))
    assert ends_free[[0, 1, 3, 4]].all()
    free, contact, _, objects = field.sweep(np.column_stack([starts, ends, radius]))
    assert not free[:2].any() and (objects[:2] == 1).all()
    # the sphere first touches the plate's face at x = 2 - 0.01 - r
    touch = (2.0 - PLATE_HALF[2] - radius[:2] - starts[:2, 0]) / (ends[:2, 0] - starts[:2, 0])
    assert (contact[:2] <= touch + 1e-6).all() and (contact[:2] > touch - 0.05).all()
    assert free[2] and objects[2] == -1  # stops short of the plate


def test_scene_inputs_are_checked(scene):
    models, _, poses = scene
    field = SceneField(models, poses)
    with pytest.raises(InvalidInput):
        field.value(np.zeros((3, 2)))
    with pytest.raises(InvalidInput, match="non-negative"):
        field.clearance([[0.0, 0.0, 0.0, -1.0]])
    with pytest.raises(InvalidInput, match="non-zero"):
        field.raycast([[0.0, 0.0, 0.0]], [[0.0, 0.0, 0.0]])
    with pytest.raises(InvalidInput, match="finite"):
        field.value([[np.nan, 0.0, 0.0]])
    with pytest.raises(InvalidInput, match="reach"):
        field.value([[1e12, 0.0, 0.0]])
    empty = field.value(np.zeros((0, 3)))
    assert empty[0].shape == (0,) and empty[1].shape == (0,)
