"""ray_samples: Rust and the torch twin equal per-pixel ray maths; grid coordinates read
the (B, C, X, Y, Z) layout correctly through sample_volume."""

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from coocc.ops import ray_samples, sample_volume
from tests.reference import ray_loop

RANGE = [-10.0, -8.0, -3.0, 30.0, 8.0, 5.0]


def yaw_camera(yaw_deg, height=1.5, fx=400.0, cx=160.0, cy=120.0):
    """An OpenCV camera at `height` looking horizontally along LiDAR yaw `yaw_deg`."""
    yaw = np.deg2rad(yaw_deg)
    fwd = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    left = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
    up = np.array([0.0, 0.0, 1.0])
    rot = np.stack([-left, -up, fwd], axis=1)  # columns: camera x, y, z in LiDAR frame
    t = np.eye(4)
    t[:3, :3] = rot
    t[:3, 3] = [0.3, -0.2, height]
    k = np.array([[fx, 0, cx], [0, fx, cy], [0, 0, 1]])
    return k.astype(np.float32), t.astype(np.float32)


def rig(yaws):
    ks, ts = zip(*(yaw_camera(y) for y in yaws), strict=False)
    return np.stack(ks), np.stack(ts)


@pytest.mark.parametrize("with_post", [False, True])
def test_points_and_deltas_match_per_pixel_loop(with_post):
    k, t = rig([0, 55, -110])
    post = None
    if with_post:  # resize by 0.5 then crop 10 px from the left
        post = np.tile(np.array([[0.5, 0, -10], [0, 0.5, 0], [0, 0, 1]], np.float32), (3, 1, 1))
    depths, pts, deltas = ray_loop(k, t, (240, 320), 16, 7, 1.0, 19.0, post)
    for engine in ("native", "torch"):
        out = ray_samples(
            k,
            t,
            (240, 320),
            downsample=16,
            n_samples=7,
            near=1.0,
            far=19.0,
            post_transform=post,
            pc_range=RANGE,
            engine=engine,
        )
        assert out.points.shape == (3, 15, 20, 7, 3)
        np.testing.assert_allclose(out.depths, depths, rtol=1e-6)
        np.testing.assert_allclose(out.points, pts, rtol=1e-5, atol=1e-4)
        np.testing.assert_allclose(out.deltas, deltas, rtol=1e-5)
        inside = ((pts >= np.float32(RANGE[:3])) & (pts < np.float32(RANGE[3:]))).all(-1)
        # Points within float32 rounding of a face may legitimately differ.
        lo_gap = np.abs(pts - np.array(RANGE[:3])).min(-1)
        hi_gap = np.abs(pts - np.array(RANGE[3:])).min(-1)
        clear = np.minimum(lo_gap, hi_gap) > 1e-3
        assert (out.valid[clear] == inside[clear]).all()
        np.testing.assert_allclose(np.linalg.norm(out.directions, axis=-1), 1.0, rtol=1e-6)
        np.testing.assert_allclose(
            out.origins, np.broadcast_to(t[:, None, None, :3, 3], out.origins.shape)
        )


def test_samples_project_back_to_pixel_centres_at_their_depth():
    k, t = rig([30])
    out = ray_samples(k, t, (240, 320), downsample=8, n_samples=5, near=2.0, far=10.0)
    lidar_to_cam = np.linalg.inv(t[0].astype(np.float64))
    p = out.points[0].astype(np.float64)
    cam = p @ lidar_to_cam[:3, :3].T + lidar_to_cam[:3, 3]
    np.testing.assert_allclose(cam[..., 2], np.broadcast_to(out.depths, cam.shape[:-1]), rtol=1e-5)
    uv = cam @ k[0].astype(np.float64).T
    uv = uv[..., :2] / uv[..., 2:]
    j = np.arange(40) * 8 + 3.5
    i = np.arange(30) * 8 + 3.5
    np.testing.assert_allclose(
        uv[..., 0], np.broadcast_to(j[None, :, None], uv.shape[:-1]), atol=2e-3
    )
    np.testing.assert_allclose(
        uv[..., 1], np.broadcast_to(i[:, None, None], uv.shape[:-1]), atol=2e-3
    )
    # Metric spacing: consecutive samples are deltas apart along the ray.
    gaps = np.linalg.norm(np.diff(out.points[0], axis=-2), axis=-1)
    np.testing.assert_allclose(gaps, out.deltas[0][..., :-1], rtol=1e-4)
    assert out.valid is None and out.grid is None


def test_grid_coordinates_read_the_xyz_volume_layout():
    """A volume different along every axis: trilinear lookup of a linear function
    returns that function at the sample's continuous voxel coordinate."""
    k, t = rig([0, 20])
    rng = RANGE
    dims = (40, 16, 8)  # 1 m voxels
    out = ray_samples(
        k, t, (240, 320), downsample=16, n_samples=30, near=1.0, far=29.0, pc_range=rng
    )
    x, y, z = np.meshgrid(*(np.arange(d) for d in dims), indexing="ij")
    vol = torch.from_numpy((100.0 * x + 10.0 * y + 1.0 * z).astype(np.float32))[None, None]
    vol = vol.expand(2, 1, *dims)  # batch of two cameras' "samples"
    grid = torch.from_numpy(out.grid)  # (2, Hd, Wd, S, 3)
    got = sample_volume(vol, grid)[:, 0]  # (2, Hd, Wd, S)
    cont = (out.points - np.array(rng[:3])) / 1.0 - 0.5  # continuous voxel index
    expect = 100.0 * cont[..., 0] + 10.0 * cont[..., 1] + cont[..., 2]
    interior = ((cont >= 0) & (cont <= np.array(dims) - 1)).all(-1)
    assert interior.sum() > 1000
    np.testing.assert_allclose(got.numpy()[interior], expect[interior], rtol=1e-4, atol=2e-3)
    # Zero padding: a sample a full voxel or more outside the volume reads 0.
    far_out = ((cont <= -1) | (cont >= np.array(dims))).any(-1)
    assert far_out.sum() > 100
    assert (got.numpy()[far_out] == 0).all()


def test_tensors_in_tensors_out():
    k, t = rig([0])
    out = ray_samples(
        torch.from_numpy(k),
        torch.from_numpy(t),
        (240, 320),
        n_samples=4,
        near=1.0,
        far=4.0,
        pc_range=RANGE,
    )
    assert isinstance(out.points, torch.Tensor) and out.points.shape == (1, 15, 20, 4, 3)
    assert out.valid.dtype == torch.bool


@given(
    yaws=st.lists(st.floats(-180, 180), min_size=1, max_size=3),
    downsample=st.sampled_from([4, 8, 16]),
    n_samples=st.integers(2, 12),
    near=st.floats(0.0, 5.0),
    span=st.floats(0.5, 50.0),
)
def test_property_native_equals_twin(yaws, downsample, n_samples, near, span):
    k, t = rig(yaws)
    args = dict(
        downsample=downsample, n_samples=n_samples, near=near, far=near + span, pc_range=RANGE
    )
    a = ray_samples(k, t, (96, 128), **args)
    b = ray_samples(k, t, (96, 128), engine="torch", **args)
    for field in ("depths", "points", "deltas", "directions", "depth_to_distance", "valid", "grid"):
        np.testing.assert_allclose(
            getattr(a, field), getattr(b, field), rtol=1e-6, atol=1e-6, err_msg=field
        )
