"""The nusc-sim test bed: deterministic per seed; its LiDAR follows its physical model
(intensity, divergence, echoes, dropout against incidence and reflectivity); its
visibility masks follow a naive ray march; its files read back."""

import dataclasses

import numpy as np
import pytest
from PIL import Image

from coocc.data.formats import occ3d
from coocc.data.formats import occupancy as occ
from coocc.data.formats.nuscenes_index import load_index
from coocc.data.formats.testbed import boxes_path, masks_path
from coocc.labels import IGNORE
from coocc.ops import traversed
from coocc.synth.annotations import read_boxes
from coocc.synth.presets import generate, preset
from coocc.synth.scene import MANMADE, SceneGrid
from coocc.synth.sim_sample import under_ground
from coocc.synth.sim_scene import OBJECTS, PAINT, Instances, Lighting, SimScene, generate_sim_scene
from coocc.synth.sim_sensors import (
    PhysicalLidar,
    intensity_of,
    received_power,
    scan_physical,
    select_echoes,
)
from coocc.synth.writers import GENERAL_TO_NUSC, write_nuscenes

GRID = SceneGrid((-20.0, -20.0, -4.0, 20.0, 20.0, 4.0), 0.25, -1.75)


@pytest.fixture(scope="module")
def samples():
    cfg = preset("nusc-sim")
    return [generate(seed, cfg) for seed in (11, 12)]


def test_deterministic_per_seed_and_varied(samples):
    again = generate(11, preset("nusc-sim"))
    first = samples[0]
    np.testing.assert_array_equal(again.occupancy, first.occupancy)
    np.testing.assert_array_equal(again.sweeps[0].points, first.sweeps[0].points)
    for a, b in zip(again.images, first.images, strict=True):
        np.testing.assert_array_equal(a.image, b.image)
    assert (samples[1].occupancy != first.occupancy).mean() > 0.01


def _painted_scene(labels: np.ndarray, reflectivity: float) -> SimScene:
    """A scene of untextured ground-material voxels (paint) of one reflectivity."""
    x, y = labels.shape[:2]
    empty = Instances(
        np.zeros(1, np.uint8), np.zeros((1, 3)), np.zeros(1), np.zeros((1, 3)),
        np.zeros((1, 3), np.float32), np.zeros((1, 3), np.float32), np.zeros(1, np.float32),
        np.zeros(1, np.int8),
    )  # fmt: skip
    sun = Lighting(np.array([0, 0, 1.0]), np.ones(3), np.full(3, 0.3), False)
    return SimScene(
        labels, np.zeros(labels.shape, np.uint16), empty, np.zeros((x, y), int),
        np.full((x, y, 3), 0.8, np.float32), np.full((x, y), reflectivity, np.float32),
        np.full((x, y), PAINT, np.uint8), sun,
    )  # fmt: skip


def _wall(x_metres: float, reflectivity: float) -> SimScene:
    labels = np.zeros(GRID.shape, np.uint8)
    i = int((x_metres - GRID.pc_range[0]) / GRID.voxel_size)
    labels[i, :, :] = MANMADE
    return _painted_scene(labels, reflectivity)


LIDAR = PhysicalLidar(ego_boxes=())


def _on_the_wall(points: np.ndarray) -> np.ndarray:
    """The points of beams whose whole footprint lies on the wall (clear of the grid's edges)."""
    inner = (points[:, 0] > 0) & (np.abs(points[:, 1]) < 18) & (np.abs(points[:, 2]) < 3.5)
    return points[inner]


def test_intensity_and_range_follow_the_model_on_a_wall():
    wall_x = 10.0
    scene = _wall(wall_x, 0.5)
    sweep = scan_physical(scene, GRID, LIDAR, np.random.default_rng(0), noise=False)
    pts = _on_the_wall(sweep.points)
    assert len(pts) > 1000
    r = np.linalg.norm(pts[:, :3], axis=1)
    axis = pts[:, :3] / r[:, None]
    cos = np.abs(axis[:, 0])
    # On the wall's face: the footprint's sub-rays meet an oblique wall at spread ranges,
    # r · tan(δ / 2) · tan θ apart, whose power-weighted mean the point takes.
    spread = r * np.tan(0.5e-3 * LIDAR.divergence_mrad) * np.tan(np.arccos(cos))
    assert (np.abs(pts[:, 0] - wall_x) <= spread + 2e-3).all()
    want = intensity_of(np.ones(len(r)), 0.5 * cos, r, LIDAR)
    np.testing.assert_allclose(pts[:, 3], want, atol=2e-3)
    # The formula itself: ρ cos θ (r_ref / r)^γ below r_ref's bound.
    far = r > LIDAR.reference_range
    np.testing.assert_allclose(
        want[far], 0.5 * cos[far] * (LIDAR.reference_range / r[far]) ** 0.5, rtol=1e-6
    )


def test_dark_surfaces_return_exactly_where_their_power_passes():
    wall_x, dark_rho = 19.0, 0.005
    rng = np.random.default_rng(0)
    bright = scan_physical(_wall(wall_x, 0.6), GRID, LIDAR, rng, noise=False)
    dark = scan_physical(_wall(wall_x, dark_rho), GRID, LIDAR, rng, noise=False)
    every, kept = _on_the_wall(bright.points), _on_the_wall(dark.points)
    r = np.linalg.norm(every[:, :3], axis=1)
    power = dark_rho * (every[:, 0] / r) * (LIDAR.reference_range / r) ** 2
    passes = int((power >= LIDAR.min_power * 1.02).sum())
    borderline = int((np.abs(power / LIDAR.min_power - 1) < 0.02).sum())
    assert 0 < passes < 0.9 * len(every)  # the oblique part of the wall drops out
    assert passes <= len(kept) <= passes + borderline


def test_grazing_ground_returns_exactly_where_its_power_passes():
    labels = np.zeros(GRID.shape, np.uint8)
    top = round((GRID.ground_z - GRID.pc_range[2]) / GRID.voxel_size)
    labels[:, :, :top] = 11
    rho = 0.3
    scene = _painted_scene(labels, rho)
    sweep = scan_physical(scene, GRID, LIDAR, np.random.default_rng(0), noise=False)
    height = -(GRID.pc_range[2] + top * GRID.voxel_size)
    axes = LIDAR.directions()
    down = axes[:, 2] < 0
    r = height / -axes[down, 2]
    inside = np.all(np.abs(axes[down, :2] * r[:, None]) < 19.5, axis=1)
    power = received_power(np.full(len(r), rho), -axes[down, 2], r, LIDAR) * LIDAR.subrays
    expected = int((inside & (power >= LIDAR.min_power * 1.05)).sum())
    borderline = int((inside & (np.abs(power / LIDAR.min_power - 1) < 0.05)).sum())
    on_ground = sweep.points[:, 2] < -height + 0.01
    got = int((on_ground & np.all(np.abs(sweep.points[:, :2]) < 19.5, axis=1)).sum())
    assert expected <= got <= expected + borderline
    # The cut-off range r* of ρ (h / r)(r_ref / r)² = P_min.
    r_star = (rho * height * LIDAR.reference_range**2 / LIDAR.min_power) ** (1 / 3)
    ground = np.linalg.norm(sweep.points[:, :2], axis=1)
    assert ground.max() <= r_star * 1.02


def test_subrays_spread_over_the_divergence():
    axes = LIDAR.directions()[:50]
    sub = LIDAR.subray_directions(axes)
    np.testing.assert_allclose(sub[:, 0], axes, atol=1e-12)
    angles = np.arccos(np.clip(np.einsum("bkc,bc->bk", sub[:, 1:], axes), -1, 1))
    np.testing.assert_allclose(angles, 0.5e-3 * LIDAR.divergence_mrad, rtol=1e-3)


def test_echoes_take_the_first_strong_enough_group():
    lidar = dataclasses.replace(LIDAR, min_power=1.0, echo_gap=0.5)
    inf = np.inf
    distance = np.array(
        [[20.0, 20.1, 30.0, 30.0, 30.2],  # a thin pole half in front of a wall
         [20.0, 20.1, 30.0, 30.0, 30.2],
         [20.0, inf, inf, inf, inf],
         [inf] * 5]
    )  # fmt: skip
    power = np.array(
        [[0.6, 0.6, 0.3, 0.3, 0.3],  # the pole's echo (1.2) passes
         [0.3, 0.3, 0.4, 0.4, 0.4],  # the pole's (0.6) fails: the wall's (1.2) returns
         [0.9, 0, 0, 0, 0],  # too weak, nothing behind
         [0] * 5]
    )  # fmt: skip
    got = select_echoes(distance, power, lidar, None)
    np.testing.assert_array_equal(
        got,
        [[1, 1, 0, 0, 0], [0, 0, 1, 1, 1], [0, 0, 0, 0, 0], [0, 0, 0, 0, 0]],
    )


def test_traversal_matches_a_naive_ray_march():
    rng = np.random.default_rng(3)
    labels = (rng.random((16, 12, 8)) < 0.04).astype(np.uint8)
    pc_range = (-4.0, -3.0, -2.0, 4.0, 3.0, 2.0)
    origins = rng.uniform([-3, -2, -1.5], [3, 2, 1.5], (200, 3)).astype(np.float32)
    dirs = rng.normal(size=(200, 3)).astype(np.float32)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    got = traversed(labels, origins, dirs, voxel_size=0.5, pc_range=pc_range, max_distance=6.0)
    want = np.zeros_like(got)
    lo = np.array(pc_range[:3])
    steps = np.arange(0, 6.0, 0.5 / 400)
    for o, d in zip(origins.astype(np.float64), dirs.astype(np.float64), strict=True):
        idx = np.floor((o + steps[:, None] * d - lo) / 0.5).astype(int)
        idx = idx[np.all((idx >= 0) & (idx < labels.shape), axis=1)]
        for i in idx:
            want[tuple(i)] = True
            if labels[tuple(i)]:
                break
    # A march can step past the corner of a voxel the ray barely clips: tolerate a few.
    assert (got & ~want).sum() <= 0.01 * want.sum()
    assert (want & ~got).sum() == 0


def test_under_ground_marks_the_layers_below_the_lowest_surface():
    tops = np.array([[5, 5, 7, 9], [5, 6, 7, 9]])  # solid fine voxels per column
    got = under_ground(tops, 2, 6)
    # Target column 0 holds fine tops 5, 5, 5, 6: the lowest surface voxel is fine layer 4,
    # target layer 2; column 1 holds 7, 9, 7, 9: layer 6 → target layer 3.
    np.testing.assert_array_equal(got[0, 0], [1, 1, 0, 0, 0, 0])
    np.testing.assert_array_equal(got[0, 1], [1, 1, 1, 0, 0, 0])


def test_ground_truth_is_scored_only_where_the_sensors_look(samples):
    for s in samples:
        scored = s.occupancy != IGNORE
        assert 0.05 < scored.mean() < 0.6
        seen = s.mask_lidar | s.mask_camera
        assert seen[scored].mean() > 0.85
        # Nothing under the ground is scored: each column's scored voxels start at its surface.
        assert not (scored[:, :, 0] & (s.occupancy[:, :, 0] == 0)).any()


def test_files_read_back(tmp_path, samples):
    index = load_index(write_nuscenes(tmp_path, samples, split="train"))
    for info, s in zip(index.samples, samples, strict=True):
        gt = occ.read_sparse(tmp_path / info.occ_path, occ.SURROUNDOCC)
        np.testing.assert_array_equal(gt, s.occupancy)
        lidar, camera = occ3d.read_masks(tmp_path / masks_path(info.occ_path), gt.shape)
        np.testing.assert_array_equal(lidar, s.mask_lidar)
        np.testing.assert_array_equal(camera, s.mask_camera)
        panoptic = np.load(tmp_path / f"panoptic/{info.token}_panoptic.npz")["data"]
        np.testing.assert_array_equal(GENERAL_TO_NUSC[panoptic // 1000], s.sweeps[0].labels)
        np.testing.assert_array_equal(panoptic % 1000, s.sweeps[0].instances % 1000)
        front = np.asarray(Image.open(tmp_path / f"semantic/CAM_FRONT/{info.token}.png"))
        np.testing.assert_array_equal(front, s.images[0].labels)
        boxes = read_boxes(tmp_path / boxes_path(info.token))
        for name in ("instance", "label", "centre", "lidar_points", "camera_pixels"):
            np.testing.assert_array_equal(getattr(boxes, name), getattr(s.boxes, name))


def test_boxes_list_every_object_with_its_returns_and_pixels(samples):
    for s in samples:
        b = s.boxes
        assert set(np.unique(b.label)) <= set(OBJECTS)
        table = generate_sim_scene(s.seed, preset("nusc-sim").scene).instances
        assert len(b) == int(np.isin(table.label, OBJECTS).sum())
        key = s.sweeps[0].instances
        for i, inst in enumerate(b.instance):
            assert b.lidar_points[i] == int((key == inst).sum())
            assert b.camera_pixels[i] == sum(int((im.instances == inst).sum()) for im in s.images)
        # Some objects no sensor reaches, some only the cameras: the audit counts both.
        assert (b.camera_pixels == 0).any()
        assert ((b.camera_pixels > 0) & (b.lidar_points == 0)).any()


def test_a_malformed_boxes_file_is_named(tmp_path):
    from coocc.data.errors import DataFormatError
    from coocc.data.formats.files import write_npz

    path = tmp_path / "x_boxes.npz"
    n = np.zeros(3, np.int32)
    write_npz(path, instance=n, label=n.astype(np.uint8), centre=np.zeros((3, 2), np.float32),
              size=np.zeros((3, 3), np.float32), yaw=np.zeros(3, np.float32), lidar_points=n,
              camera_pixels=n)  # fmt: skip
    with pytest.raises(DataFormatError, match=r"x_boxes\.npz.*centre.*shape \(3, 2\)"):
        read_boxes(path)
    write_npz(path, instance=n)
    with pytest.raises(DataFormatError, match=r"label.*missing"):
        read_boxes(path)


def test_audit_needs_enough_samples(tmp_path, samples):
    from click.testing import CliRunner

    from coocc.cli import main

    write_nuscenes(tmp_path, samples, split="train")
    result = CliRunner().invoke(main, ["synth", "audit", "--data", str(tmp_path)])
    assert result.exit_code == 1
    assert result.output.strip().count("\n") == 0
    assert "argument 'data': 2 samples; the audit needs 8" in result.output


@pytest.mark.slow
def test_audit_prints_every_diagnostic(tmp_path):
    import json

    from click.testing import CliRunner

    from coocc.cli import main

    runner = CliRunner()
    data = tmp_path / "sim"
    made = runner.invoke(
        main, ["synth", "--preset", "nusc-sim", "--out", str(data), "--samples", "8"]
    )
    assert made.exit_code == 0, made.output
    out = tmp_path / "audit.json"
    result = runner.invoke(main, ["synth", "audit", "--data", str(data), "--json", str(out)])
    assert result.exit_code == 0, result.output
    rows = json.loads(out.read_text())
    assert len(rows) == 8
    assert all(np.isfinite(row["value"]) and isinstance(row["met"], bool) for row in rows)
