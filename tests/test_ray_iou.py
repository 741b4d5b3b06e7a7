"""coocc.metrics.ray_iou: analytic cases, a naive per-ray marcher, both casters, threads."""

import json
import math

import numpy as np
import pytest
import torch

from coocc.metrics import RayIoU, query_directions, query_origins
from coocc.metrics.ray_iou import first_hits
from tests.reference import first_hit_loop, ray_iou_loop
from tests.test_boundary import outputs_per_thread_count

# A 20 m × 20 m × 4 m room at 0.5 m voxels: walls moved by whole voxels move the depth
# along a perpendicular ray by exactly that much.
RANGE = (-10.0, -10.0, -2.0, 10.0, 10.0, 2.0)
VS = 0.5
SHAPE = (40, 40, 8)
WALL = 28  # x index: the wall's near face at x = 4 m
ALONG_X = np.array([[1.0, 0.0, 0.0]], np.float32)
ORIGINS = np.array([[0.1, -3.3, 0.2], [-2.6, 1.7, -0.6], [1.2, 4.4, 1.1]], np.float32)


def _wall(x: int, label: int = 5) -> np.ndarray:
    v = np.zeros(SHAPE, np.uint8)
    v[x, :, :] = label
    return v


def _score(pred, gt, origins=ORIGINS, directions=ALONG_X, **kw):
    m = RayIoU(16, **kw)
    m.update(pred, gt, origins, voxel_size=VS, pc_range=RANGE, directions=directions)
    return m


def test_query_rays_are_sparseoccs_pattern():
    d = query_directions()
    assert d.shape == (39 * 360, 3) and d.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-6)
    pitch = np.degrees(np.arcsin(d[::360, 2].astype(np.float64)))
    assert pitch[0] == pytest.approx(-45.0, abs=1e-4)
    assert pitch[9] == pytest.approx(-math.degrees(math.atan(0.1)), abs=1e-4)
    assert (np.diff(pitch) > 0).all() and 12.0 < pitch[-1] < 12.6
    azimuth = np.degrees(np.arctan2(d[:360, 1], d[:360, 0])) % 360
    np.testing.assert_allclose(azimuth, np.arange(360), atol=1e-3)


def test_origins_inside_the_margin_chosen_evenly():
    o = np.stack([np.linspace(-45, 45, 31), np.zeros(31), np.full(31, 1.8)], axis=1)
    kept = query_origins(o, (-40, -40, -1, 40, 40, 5.4))
    inside = o[np.abs(o[:, 0]) < 39]
    assert kept.shape == (8, 3)
    np.testing.assert_allclose(kept[[0, -1]], inside[[0, -1]])  # first and last kept
    assert (np.abs(kept[:, 0]) < 39).all() and (np.diff(kept[:, 0]) > 0).all()
    few = query_origins(o[14:17], (-40, -40, -1, 40, 40, 5.4))
    np.testing.assert_allclose(few, o[14:17])


@pytest.mark.parametrize(
    ("shift_m", "expected"),
    [(0.0, (1, 1, 1)), (0.5, (1, 1, 1)), (1.5, (0, 1, 1)), (3.0, (0, 0, 1))],
)
def test_a_wall_moved_back_scores_by_its_distance(shift_m, expected):
    gt = _wall(WALL)
    pred = _wall(WALL + round(shift_m / VS))
    r = _score(pred, gt).result()
    assert [r["ray_iou@1"], r["ray_iou@2"], r["ray_iou@4"]] == list(map(float, expected))
    assert r["ray_iou"] == pytest.approx(sum(expected) / 3)
    assert r["depth_error"] == pytest.approx(shift_m, abs=1e-5)
    assert r["rays"] == len(ORIGINS) and r["pred_missed"] == 0


def test_depth_is_to_the_exit_face_of_the_hit_voxel():
    label, depth = first_hits(_wall(WALL), ORIGINS, ALONG_X, voxel_size=VS, pc_range=RANGE)
    far_face = RANGE[0] + (WALL + 1) * VS
    np.testing.assert_allclose(depth, far_face - ORIGINS[:, 0], atol=1e-5)
    assert label.tolist() == [5, 5, 5]


def test_a_swapped_class_and_an_empty_prediction_score_zero():
    gt = _wall(WALL, 5)
    swapped = _score(_wall(WALL, 7), gt)
    iou = swapped.iou()
    assert iou[:, 4].tolist() == [0.0] * 3 and iou[:, 6].tolist() == [0.0] * 3
    assert swapped.result()["ray_iou"] == 0.0
    empty = _score(np.zeros(SHAPE, np.uint8), gt).result()
    assert empty["ray_iou"] == 0.0 and empty["pred_missed"] == empty["rays"] == 3
    assert math.isnan(empty["depth_error"])


def test_rays_the_gt_lets_through_or_ignores_do_not_count():
    gt = np.zeros(SHAPE, np.uint8)
    gt[WALL, :, :] = 255
    m = _score(_wall(WALL), gt)
    assert m.rays == 0 and math.isnan(m.result()["ray_iou"])


def _random_volume(rng, fill=0.04, classes=4):
    v = (rng.random(SHAPE) < fill) * rng.integers(1, classes + 1, SHAPE)
    return v.astype(np.uint8)


def test_first_hits_agree_with_a_naive_marcher():
    rng = np.random.default_rng(3)
    vol = _random_volume(rng)
    d = rng.normal(size=(300, 3)).astype(np.float32)
    label, depth = first_hits(vol, ORIGINS[:1], d, voxel_size=VS, pc_range=RANGE)
    for r in range(len(d)):
        lab, t = first_hit_loop(vol, ORIGINS[0], d[r], VS, RANGE)
        assert int(label[r]) == lab, r
        if lab:
            assert float(depth[r]) == pytest.approx(t, abs=1e-4), r
        else:
            assert math.isinf(float(depth[r]))


def test_ray_iou_equals_the_naive_marcher_on_random_volumes():
    rng = np.random.default_rng(11)
    d = query_directions()[::97]
    pairs = [(_random_volume(rng), _random_volume(rng, 0.06), ORIGINS[:2]) for _ in range(2)]
    # The prediction of the second pair is the GT blurred one voxel along x: partial agreement.
    pairs[1] = (np.roll(pairs[1][1], 1, axis=0), pairs[1][1], ORIGINS[1:])
    m = RayIoU(16)
    for pred, gt, o in pairs:
        m.update(pred, gt, o, voxel_size=VS, pc_range=RANGE, directions=d)
    expected = ray_iou_loop(pairs, 16, (1.0, 2.0, 4.0), d, VS, RANGE)
    np.testing.assert_allclose(m.iou(), expected, equal_nan=True)
    assert 0 < m.result()["ray_iou"] < 1


def test_the_torch_caster_scores_the_same():
    rng = np.random.default_rng(5)
    gt, d = _random_volume(rng), query_directions()[::13]
    pred = np.roll(gt, 1, axis=1)
    native = _score(pred, gt, directions=d).result()
    twin = _score(torch.from_numpy(pred), torch.from_numpy(gt), directions=d, engine="torch")
    assert twin.result() == native


@pytest.mark.gpu
def test_cuda_volumes_score_the_same():
    rng = np.random.default_rng(6)
    gt, d = _random_volume(rng), query_directions()[::13]
    pred = np.roll(gt, 2, axis=2)
    cpu = _score(pred, gt, directions=d).result()
    cuda = _score(torch.from_numpy(pred).cuda(), torch.from_numpy(gt).cuda(), directions=d)
    assert cuda.result() == cpu


RUN = """
import json, numpy as np
from coocc import _native
from coocc.metrics import RayIoU
rng = np.random.default_rng(2)
gt = ((rng.random((40, 40, 8)) < 0.05) * rng.integers(1, 5, (40, 40, 8))).astype(np.uint8)
m = RayIoU(16)
m.update(np.roll(gt, 1, 0), gt, np.array([[0.1, -3.3, 0.2], [1.2, 4.4, 1.1]], np.float32),
         voxel_size=0.5, pc_range=(-10, -10, -2, 10, 10, 2))
r = m.result()
print(json.dumps({"threads": _native.num_threads(), "result": r, "tp": m.true_positive.tolist()}))
"""


def test_results_do_not_depend_on_the_thread_count():
    seen = {
        json.dumps([info["result"], info["tp"]], sort_keys=True)
        for info in outputs_per_thread_count(RUN).values()
    }
    assert len(seen) == 1


def test_bad_inputs_name_the_argument():
    gt = _wall(WALL)
    with pytest.raises(ValueError, match="argument 'prediction': shape"):
        _score(gt[:-1], gt)
    with pytest.raises(TypeError, match="argument 'prediction': expected a uint8"):
        _score(gt.astype(np.int64), gt)
    with pytest.raises(ValueError, match="label 40 above 16"):
        _score(_wall(WALL, 40), gt)
    with pytest.raises(ValueError, match="argument 'num_classes'"):
        RayIoU(0)
    with pytest.raises(ValueError, match="argument 'thresholds'"):
        RayIoU(16, thresholds=(1.0, -2.0))
