"""The synthetic scene generator and its ray-cast sensors."""

import numpy as np
import pytest

from coocc.synth.scene import SceneGrid, generate_scene
from coocc.synth.sensors import Lidar, nuscenes_rig, render, scan

GRID = SceneGrid()


@pytest.fixture(scope="module")
def scene():
    return generate_scene(0, GRID)


def test_deterministic_by_seed_and_varied(scene):
    np.testing.assert_array_equal(generate_scene(0, GRID), scene)
    assert (generate_scene(1, GRID) != scene).mean() > 0.01


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_every_nuscenes_class_appears(seed):
    counts = np.bincount(generate_scene(seed, GRID).reshape(-1), minlength=17)
    assert (counts[1:] > 0).all(), np.nonzero(counts[1:] == 0)[0] + 1


def test_lidar_returns_lie_in_voxels_of_their_class(scene):
    sweep = scan(scene, GRID, Lidar(), np.random.default_rng(0), noise=False)
    assert len(sweep.points) > 20_000
    pts = sweep.points[:, :3].astype(np.float64)
    dirs = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    inside = pts + 1e-4 * dirs  # just past the surface the beam entered
    idx = np.floor((inside - np.array(GRID.pc_range[:3])) / GRID.voxel_size).astype(int)
    np.testing.assert_array_equal(scene[tuple(idx.T)], sweep.labels)
    assert (sweep.labels > 0).all()


def test_noise_and_dropout_change_the_sweep(scene):
    clean = scan(scene, GRID, Lidar(), np.random.default_rng(0), noise=False)
    noisy = scan(scene, GRID, Lidar(), np.random.default_rng(0))
    assert 0.9 * len(clean.points) < len(noisy.points) < len(clean.points)
    assert np.isfinite(noisy.points).all() and (noisy.points[:, 3] >= 0).all()


def test_lidar_points_project_where_the_camera_sees_the_same_surface(scene):
    sweep = scan(scene, GRID, Lidar(), np.random.default_rng(0), noise=False)
    cam = nuscenes_rig(0.2)[0]
    img = render(scene, GRID, cam, np.random.default_rng(0))
    lidar_to_cam = np.linalg.inv(cam.cam_to_lidar.astype(np.float64))
    p = sweep.points[:, :3].astype(np.float64) @ lidar_to_cam[:3, :3].T + lidar_to_cam[:3, 3]
    uv = p @ cam.intrinsics.astype(np.float64).T
    front = p[:, 2] > 1.0
    u = np.round(uv[front, 0] / uv[front, 2]).astype(int)
    v = np.round(uv[front, 1] / uv[front, 2]).astype(int)
    h, w = cam.image_size
    ok = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    z = p[front, 2][ok]
    seen_depth = img.depth[v[ok], u[ok]]
    same = np.abs(seen_depth - z) < 0.05 * z + 0.3  # not occluded from the camera
    assert ok.sum() > 1000 and same.mean() > 0.7
    labels = sweep.labels[front][ok][same]
    assert (img.labels[v[ok][same], u[ok][same]] == labels).mean() > 0.95
