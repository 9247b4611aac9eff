"""Procedural street, simulated LiDAR and the simulate command."""
import json

import numpy as np
import pytest
import trimesh
from trimesh.ray.ray_pyembree import RayMeshIntersector

from hessianforge_ros.datasets.kitti import KittiSequence
from hessianforge_ros.simulation.lidar import LidarConfig, beam_directions, scan
from hessianforge_ros.trajectory import sweep_poses
from hessianforge_ros.simulation import make_scene
from hessianforge_ros.simulation.street import StreetConfig, street_parts
from hessianforge_ros.tools import simulate

SMALL = LidarConfig(beams=16, columns=256)


def _pose(x=0.0, y=0.0, z=1.73, yaw=0.0):
    pose = np.eye(4)
    pose[:3, :3] = trimesh.transformations.rotation_matrix(yaw, [0, 0, 1])[:3, :3]
    pose[:3, 3] = [x, y, z]
    return pose


def _distance_to_mesh(mesh, points, margin=0.05):
    """Distance (m) from each point (K, 3) to the mesh, brute force over triangles near the point."""
    triangles = mesh.triangles
    lo, hi = triangles.min(axis=1) - margin, triangles.max(axis=1) + margin
    distances = np.full(len(points), np.inf)
    for i, p in enumerate(points):
        near = np.flatnonzero(np.all((lo <= p) & (p <= hi), axis=1))
        if len(near):
            closest = trimesh.triangles.closest_point(triangles[near], np.repeat(p[None], len(near), 0))
            distances[i] = np.linalg.norm(closest - p, axis=1).min()
    return distances


@pytest.fixture(scope="module")
def street():
    return street_parts(StreetConfig(length=60.0, seed=3))


def test_street_has_every_kind_in_place(street):
    cfg = StreetConfig(length=60.0, seed=3)
    assert set(street) == {"ground", "buildings", "poles", "trees", "cars"}
    curb = cfg.road_width / 2
    buildings, cars, poles = street["buildings"], street["cars"], street["poles"]
    assert len(buildings.split(only_watertight=False)) >= 4
    assert buildings.bounds[1, 2] >= cfg.building_height[0] + cfg.curb_height
    assert np.all(np.abs(buildings.vertices[:, 1]) >= curb + cfg.sidewalk_width - 1e-9)
    assert np.all(np.abs(cars.vertices[:, 1]) <= curb) and cars.bounds[1, 2] < 2.0
    assert np.all(np.abs(poles.vertices[:, 1]) > curb) and poles.bounds[1, 2] > 5.0
    ys = np.concatenate([m.vertices[:, 1] for m in street.values()])
    assert ys.min() < -curb and ys.max() > curb  # both sides
    mesh = make_scene("street", cfg)
    assert len(mesh.faces) == sum(len(m.faces) for m in street.values()) < 200_000
    assert mesh.is_winding_consistent
    assert abs(mesh.bounds[0, 2]) < 1e-9 and np.isclose(mesh.bounds[1, 0], 60.0, atol=5.0)


def test_visible_faces_face_the_street(street):
    """Outward normals: every face a sensor on the road sees points back at the sensor."""
    mesh = trimesh.util.concatenate(list(street.values()))
    intersector = RayMeshIntersector(mesh)
    directions = beam_directions(LidarConfig(beams=32, columns=360, fov_up=30.0, fov_down=-40.0)).reshape(-1, 3)
    for x in (5.0, 30.0, 55.0):
        origins = np.tile([x, 0.0, 1.73], (len(directions), 1))
        _, rays, tris = intersector.intersects_location(origins, directions, multiple_hits=False)
        assert len(rays) > 0.5 * len(directions)
        assert np.all(np.einsum("ij,ij->i", mesh.face_normals[tris], directions[rays]) < 0.0)


def test_street_is_seeded():
    a, b = (make_scene("street", StreetConfig(length=50.0, seed=7)) for _ in range(2))
    c = make_scene("street", StreetConfig(length=50.0, seed=8))
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)
    assert a.vertices.shape != c.vertices.shape or not np.allclose(a.vertices, c.vertices)
    with pytest.raises(ValueError, match="building_height"):
        StreetConfig(building_height=(10.0, 5.0))


def _plane(size=200.0):
    plane = trimesh.creation.box(bounds=[[-size, -size, -1.0], [size, size, 0.0]])
    return RayMeshIntersector(plane)


def test_plane_ranges_carry_the_configured_noise():
    height = 1.73
    pose = _pose(3.0, -2.0, height, yaw=0.4)
    sweep = scan(_plane(), pose, SMALL, np.random.default_rng(0))
    directions = sweep.points / np.linalg.norm(sweep.points, axis=1, keepdims=True)
    true_range = height / -directions[:, 2]
    error = np.linalg.norm(sweep.points, axis=1) - true_range
    assert len(error) > 3000
    assert abs(error.mean()) < 0.002 and 0.018 < error.std() < 0.022
    world_z = sweep.points.astype(np.float64) @ pose[:3, :3].T[:, 2] + height
    assert np.abs(world_z).max() < 0.15
    np.testing.assert_allclose(sweep.intensity, -directions[:, 2], atol=1e-5)  # cos of incidence

    exact = scan(_plane(), pose, LidarConfig(beams=16, columns=256, range_noise=0.0), np.random.default_rng(0))
    assert np.abs(exact.points.astype(np.float64) @ pose[:3, :3].T[:, 2] + height).max() < 1e-3
    assert np.all(np.linalg.norm(exact.points, axis=1) <= 80.0 + 1e-3)


def test_times_follow_the_spin():
    sweep = scan(_plane(), _pose(), LidarConfig(beams=16, columns=256, range_noise=0.0), np.random.default_rng(0))
    assert sweep.times.min() >= 0.0 and sweep.times.max() < 0.1
    assert np.all(np.diff(sweep.times) >= 0.0) and np.all(np.diff(sweep.column.astype(int)) >= 0)
    np.testing.assert_allclose(sweep.times, sweep.column / (256 * 10.0), atol=1e-7)
    # clockwise from behind: the azimuth falls from +pi to -pi as the columns advance
    azimuth = np.arctan2(sweep.points[:, 1], sweep.points[:, 0])
    np.testing.assert_allclose(azimuth, np.pi - 2 * np.pi * (sweep.column + 0.5) / 256, atol=1e-4)
    assert np.all(np.diff(azimuth) <= 1e-6)
    assert sweep.ring.dtype == np.uint16 and sweep.ring.max() == 15


def test_dropout_removes_points():
    rng = np.random.default_rng(0)
    full = scan(_plane(), _pose(), SMALL, rng)
    dropped = scan(_plane(), _pose(), LidarConfig(beams=16, columns=256, dropout=0.5), rng)
    assert 0.4 < len(dropped.points) / len(full.points) < 0.6


def test_distorted_points_lie_on_the_surface(street):
    mesh = trimesh.util.concatenate(list(street.values()))
    start, end = _pose(20.0, 0.0), _pose(22.0, 0.3, yaw=0.2)  # 20 m/s with a sharp turn
    cfg = LidarConfig(beams=16, columns=256, range_noise=0.0)
    sweep = scan(RayMeshIntersector(mesh), start, cfg, np.random.default_rng(0), pose_end=end)
    pick = np.random.default_rng(1).choice(len(sweep.points), 300, replace=False)
    points = sweep.points[pick].astype(np.float64)
    poses = sweep_poses(start, end, sweep.times[pick] * cfg.rate)
    world = np.einsum("kij,kj->ki", poses[:, :3, :3], points) + poses[:, :3, 3]
    assert np.percentile(_distance_to_mesh(mesh, world), 99) < 2e-3
    above_ground = world[:, 2] > 0.5  # ground points only slide along the ground when misplaced
    undistorted = points[above_ground] @ start[:3, :3].T + start[:3, 3]
    assert np.median(_distance_to_mesh(mesh, undistorted, margin=1.0)) > 0.05


def test_sweep_poses_interpolate():
    start, end = _pose(0.0, 0.0, yaw=0.0), _pose(2.0, 0.0, yaw=0.4)
    middle = sweep_poses(start, end, np.array([0.0, 0.5, 1.0]))
    np.testing.assert_allclose(middle[0], start, atol=1e-12)
    np.testing.assert_allclose(middle[2], end, atol=1e-12)
    np.testing.assert_allclose(middle[1], _pose(1.0, 0.0, yaw=0.2), atol=1e-12)


def test_simulate_writes_a_kitti_sequence(tmp_path):
    out = tmp_path / "sim"
    argv = ["--frames", "3", "--beams", "16", "--columns", "256", "--seed", "5", "--out", str(out), "--distortion"]
    assert simulate.main(argv) == 0
    for name in ("gt_mesh.ply", "scene.json", "times.txt", "poses.txt", "calib.txt"):
        assert (out / name).is_file(), name
    seq = KittiSequence(out)
    assert len(seq) == 3 and all(f.times is not None and len(f.points) > 1000 for f in seq)
    travelled = [simulate.Trajectory().distance(k / 10.0) for k in range(3)]  # pulling away at 10 Hz
    np.testing.assert_allclose(np.diff(seq.poses[:, 0, 3]), np.diff(travelled), atol=1e-6)
    assert np.all(seq[2].times < 0.1) and seq[2].intensity.max() <= 1.0
    scene = json.loads((out / "scene.json").read_text())
    assert scene["seed"] == 5 and scene["lidar"]["beams"] == 16 and scene["distortion"] is True
    gt = trimesh.load(out / "gt_mesh.ply")
    assert gt.bounds[1, 0] >= seq.poses[-1, 0, 3] + 10.0
    world = seq[0].points[::50].astype(np.float64) @ seq[0].pose[:3, :3].T + seq[0].pose[:3, 3]
    assert np.all(np.abs(world[:, 2]) < 30.0)



def test_simulate_takes_the_sensor_model_from_its_options(tmp_path):
    """Field of view, rate, range limits and dropout set on the command line reach the scans."""
    common = ["--frames", "2", "--beams", "16", "--columns", "256", "--fov-up", "15", "--fov-down", "-15",
              "--rate", "20", "--min-range", "2", "--max-range", "30", "--distortion"]
    assert simulate.main(common + ["--out", str(tmp_path / "full")]) == 0
    assert simulate.main(common + ["--dropout", "0.3", "--out", str(tmp_path / "lossy")]) == 0
    seq = KittiSequence(tmp_path / "full")
    np.testing.assert_allclose(seq.stamps, [0.0, 0.05])
    points, times = seq[1].points.astype(np.float64), seq[1].times
    ranges = np.linalg.norm(points, axis=1)
    elevation = np.degrees(np.arcsin(points[:, 2] / ranges))
    assert -15.5 < elevation.min() < -14.0 and 14.0 < elevation.max() < 15.5  # beams span +-15 deg
    assert 2.0 - 0.1 < ranges.min() and ranges.max() < 30.0 + 0.1  # 2 cm noise around the limits
    assert 0.045 < times.max() < 0.05  # one revolution at 20 Hz
    kept = len(KittiSequence(tmp_path / "lossy")[1].points) / len(points)
    assert 0.65 < kept < 0.75
    scene = json.loads((tmp_path / "lossy" / "scene.json").read_text())
    assert scene["lidar"]["rate"] == 20.0 and scene["lidar"]["dropout"] == 0.3


def test_simulate_takes_street_settings_and_names_a_wrong_one(tmp_path, capsys):
    out = tmp_path / "narrow"
    argv = ["--frames", "1", "--beams", "8", "--columns", "64", "--out", str(out),
            "--street", "road_width=6", "--street", "building_height=[30, 31]"]
    assert simulate.main(argv) == 0
    street = json.loads((out / "scene.json").read_text())["street"]
    assert street["road_width"] == 6 and street["building_height"] == [30.0, 31.0]
    top = trimesh.load(out / "gt_mesh.ply").bounds[1, 2]
    assert 30.0 <= top <= 31.0 + 0.15  # on the sidewalk; the default buildings are at most 24 m tall
    for bad, message in [("rood_width=6", "rood_width: not a street setting"),
                         ("building_height=[4, 3]", "lo <= hi"), ("length=10", "follows from --frames")]:
        with pytest.raises(SystemExit) as exit_info:
            simulate.main(["--out", str(tmp_path / "bad"), "--street", bad])
        assert exit_info.value.code == 2 and message in capsys.readouterr().err

@pytest.mark.parametrize("distortion", [True, False])
def test_simulated_point_times_say_whether_the_sensor_moved_in_the_sweep(tmp_path, distortion):
    """Firing times only with --distortion: a sweep taken from one pose has all its points at the
    stamp, or odometry would deskew motion that is not in the points."""
    out = tmp_path / "sim"
    argv = ["--frames", "2", "--beams", "8", "--columns", "128", "--out", str(out)]
    assert simulate.main(argv + (["--distortion"] if distortion else [])) == 0
    times = KittiSequence(out)[1].times
    if distortion:
        assert times.min() == 0.0 and 0.09 < times.max() < 0.1
    else:
        assert np.all(times == 0.0)


def test_simulate_help_and_bag_flag(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        simulate.main(["--help"])
    assert exit_info.value.code == 0
    assert "--distortion" in capsys.readouterr().out
    out = tmp_path / "seq"
    argv = ["--frames", "2", "--beams", "8", "--columns", "64", "--out", str(out), "--bag"]
    assert simulate.main(argv) == 0
    assert (out / "bag" / "metadata.yaml").is_file()


@pytest.mark.parametrize("scene", ["square", "hills"])
def test_the_other_scenes_are_driven_through_and_their_hits_lie_on_their_surface(tmp_path, scene):
    out = tmp_path / scene
    assert simulate.main(["--scene", scene, "--frames", "2", "--beams", "16", "--columns", "256",
                          "--noise", "0", "--out", str(out)]) == 0
    info = json.loads((out / "scene.json").read_text())
    assert info["scene"] == scene and scene in info
    gt = trimesh.load(out / "gt_mesh.ply")
    seq = KittiSequence(out)
    frame = seq[1]
    world = frame.points.astype(np.float64) @ frame.pose[:3, :3].T + frame.pose[:3, 3]
    pick = np.random.default_rng(0).choice(len(world), 200, replace=False)
    assert np.percentile(_distance_to_mesh(gt, world[pick]), 99) < 2e-3
    if scene == "hills":  # the sensor rides the terrain, pitched with it, 1.73 m above the road
        from hessianforge_ros.simulation.hills import HillsConfig, ground_height
        cfg = HillsConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in info["hills"].items()})
        x, y, z = frame.pose[:3, 3]
        assert z == pytest.approx(float(ground_height(cfg, x, y)) + 1.73, abs=1e-6)
        ring = world[np.linalg.norm(world[:, :2] - [x, y], axis=1) < 6.0]
        below = ring[:, 2] < z - 1.0  # the road around the sensor is hit, not missed under it
        assert below.sum() > 10


def test_street_settings_are_refused_for_another_scene(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        simulate.main(["--scene", "square", "--out", str(tmp_path / "x"), "--street", "road_width=6"])
    assert exit_info.value.code == 2 and "apply to --scene street" in capsys.readouterr().err
