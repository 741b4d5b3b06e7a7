"""The rendered-depth supervision mask against a per-pixel loop, and L_rd seeing only
pixels a ray sample can reach."""

import numpy as np
import pytest
import torch

from coocc.models.render import depth_supervision_mask, render_losses

PC_RANGE = [-12.0, -10.0, -2.0, 12.0, 10.0, 3.0]
NEAR, FAR = 1.0, 30.0


def random_cameras(seed, b=3, h=12, w=16):
    """K, an augmentation (scale, shift, some flipped), a random rigid pose, and a depth
    map with empty pixels and depths spread over and beyond [NEAR, FAR]."""
    rng = np.random.default_rng(seed)
    k = np.zeros((b, 3, 3))
    k[:, 0, 0] = rng.uniform(6, 20, b)
    k[:, 1, 1] = rng.uniform(6, 20, b)
    k[:, 0, 2] = rng.uniform(0.3, 0.7, b) * w
    k[:, 1, 2] = rng.uniform(0.3, 0.7, b) * h
    k[:, 2, 2] = 1.0
    post = np.tile(np.eye(3), (b, 1, 1))
    s = rng.uniform(0.7, 1.4, b)
    post[:, 0, 0] = np.where(np.arange(b) % 2 == 1, -s, s)  # odd cameras flipped
    post[:, 1, 1] = s
    post[:, :2, 2] = rng.uniform(-3, 3, (b, 2))
    post[:, 0, 2] += np.where(np.arange(b) % 2 == 1, w - 1, 0)
    pose = np.tile(np.eye(4), (b, 1, 1))
    for i in range(b):
        q, r = np.linalg.qr(rng.normal(size=(3, 3)))
        pose[i, :3, :3] = q * np.sign(np.diag(r))
    pose[:, :3, 3] = rng.uniform(-2, 2, (b, 3))
    depth = rng.uniform(0.0, 45.0, (b, h, w))
    depth[rng.random((b, h, w)) < 0.2] = 0.0
    as32 = lambda a: torch.from_numpy(a.astype(np.float32))  # noqa: E731
    return as32(depth), as32(k), as32(post), as32(pose)


def naive_mask(depth, k, post, pose, pc_range, near, far):
    """Pixel by pixel in float64; also counts why pixels were dropped."""
    d64 = depth.double().numpy()
    b, h, w = d64.shape
    mask = np.zeros((b, h, w), bool)
    why = {"none": 0, "near_far": 0, "x": 0, "y": 0, "z": 0}
    for i in range(b):
        to_cam = np.linalg.inv(post[i].double().numpy() @ k[i].double().numpy())
        rot = pose[i, :3, :3].double().numpy()
        trans = pose[i, :3, 3].double().numpy()
        for v in range(h):
            for u in range(w):
                d = d64[i, v, u]
                if d <= 0:
                    why["none"] += 1
                    continue
                if not near <= d <= far:
                    why["near_far"] += 1
                    continue
                ray = to_cam @ np.array([u, v, 1.0])  # integer pixel = pixel centre
                p = rot @ (ray / ray[2] * d) + trans
                ok = True
                for a, name in enumerate("xyz"):
                    if not pc_range[a] <= p[a] < pc_range[a + 3]:
                        why[name] += 1
                        ok = False
                mask[i, v, u] = ok
    return mask, why


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_mask_equals_a_per_pixel_loop(seed):
    depth, k, post, pose = random_cameras(seed)
    got = depth_supervision_mask(
        depth,
        intrinsics=k,
        post_transform=post,
        cam_to_lidar=pose,
        pc_range=PC_RANGE,
        near=NEAR,
        far=FAR,
    )
    expected, why = naive_mask(depth, k, post, pose, PC_RANGE, NEAR, FAR)
    assert got.shape == depth.shape and got.dtype == torch.bool
    np.testing.assert_array_equal(got.numpy(), expected)
    # Every way of being dropped occurs, and some pixels are kept.
    assert all(n > 0 for n in why.values()), why
    assert 0 < expected.sum() < expected.size


def test_bounds_follow_the_ray_conventions():
    """Hand-built camera looking along LiDAR z: [near, far] inclusive, the volume
    half-open [lo, hi) as the ray samples' ``valid``."""
    k = torch.tensor([[[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]]])
    post, pose = torch.eye(3)[None], torch.eye(4)[None]
    depth = torch.tensor([[[1.0, 2.0, 5.0, 5.5]]])  # pixel centres u = 0..3, v = 0
    args = {"intrinsics": k, "post_transform": post, "cam_to_lidar": pose}
    rng = [-10.0, -10.0, 1.0, 10.0, 10.0, 5.0]
    got = depth_supervision_mask(depth, pc_range=rng, near=0.5, far=9.0, **args)
    # z = 1 = lo kept, z = 5 = hi dropped; x = u·d: 0, 2, 10 (= hi, dropped), 16.5.
    assert got[0, 0].tolist() == [True, True, False, False]
    got = depth_supervision_mask(depth, pc_range=[-20, -1, 0, 20, 1, 9], near=1.0, far=5.0, **args)
    assert got[0, 0].tolist() == [True, True, True, False]  # near, far inclusive


def test_depth_loss_ignores_returns_no_sample_can_reach():
    """Rendered depth = LiDAR depth where reachable, garbage everywhere else → L_rd = 0;
    garbage at one reachable pixel → L_rd > 0."""
    depth, k, post, pose = random_cameras(7)
    b, h, w = depth.shape
    cams = {"intrinsics": k, "post_transform": post, "cam_to_lidar": pose}
    bounds = {"pc_range": PC_RANGE, "near": NEAR, "far": FAR}
    mask = depth_supervision_mask(depth, **cams, **bounds)
    garbage = torch.rand(b, h, w, generator=torch.Generator().manual_seed(0)) * 1000 + 1
    rendered_depth = torch.where(mask, depth, garbage)
    # The garbage sits on pixels with a LiDAR return: the old "depth > 0" rule would see it.
    assert bool(((depth > 0) & ~mask).any())
    image = torch.rand(b, 3, h, w)
    rendered = {"colour": image.permute(0, 2, 3, 1).reshape(b, h * w, 3)}
    rendered["depth"] = rendered_depth.reshape(b, h * w)
    losses = render_losses(
        rendered["colour"], rendered["depth"], (h, w), image, depth, **cams, **bounds
    )  # 1 ray per pixel
    assert float(losses["depth"]) < 1e-6
    assert float(losses["colour"]) == 0.0
    i = torch.nonzero(mask)[0]
    rendered_depth[tuple(i)] += 5.0
    rendered["depth"] = rendered_depth.reshape(b, h * w)
    losses = render_losses(
        rendered["colour"], rendered["depth"], (h, w), image, depth, **cams, **bounds
    )
    assert float(losses["depth"]) == pytest.approx(5.0 / int(mask.sum()), rel=1e-4)


def test_no_reachable_pixel_gives_a_zero_loss_with_a_gradient():
    depth, k, post, pose = random_cameras(3, b=1)
    rendered = {
        "colour": torch.rand(1, depth[0].numel(), 3),
        "depth": torch.rand(1, depth[0].numel(), requires_grad=True),
    }
    losses = render_losses(
        rendered["colour"],
        rendered["depth"],
        tuple(depth.shape[1:]),
        torch.rand(1, 3, *depth.shape[1:]),
        depth,
        intrinsics=k,
        post_transform=post,
        cam_to_lidar=pose,
        pc_range=[100.0, 100.0, 100.0, 101.0, 101.0, 101.0],
        near=NEAR,
        far=FAR,
    )
    assert float(losses["depth"].detach()) == 0.0
    losses["depth"].backward()  # the graph stays intact: a zero gradient, no error
    grad = rendered["depth"].grad
    assert grad is not None and torch.equal(grad, torch.zeros_like(grad))


@pytest.mark.parametrize(
    ("change", "name"),
    [
        ({"depth": torch.zeros(2, 4)}, "'depth'"),
        ({"intrinsics": torch.eye(3)[None].repeat(2, 1, 1)}, "'intrinsics'"),
        ({"post_transform": torch.eye(4)[None]}, "'post_transform'"),
        ({"cam_to_lidar": torch.eye(3)[None]}, "'cam_to_lidar'"),
        ({"pc_range": [0, 0, 0, 1, -1, 1]}, "'pc_range'"),
        ({"pc_range": [0, 0, 0, 1, 1]}, "'pc_range'"),
        ({"near": -1.0}, "'near'"),
        ({"far": 0.5}, "'far'"),
    ],
)
def test_bad_arguments_are_named(change, name):
    args = {
        "depth": torch.ones(1, 2, 2),
        "intrinsics": torch.eye(3)[None],
        "post_transform": torch.eye(3)[None],
        "cam_to_lidar": torch.eye(4)[None],
        "pc_range": [-1, -1, -1, 1, 1, 1],
        "near": 1.0,
        "far": 2.0,
    } | change
    depth = args.pop("depth")
    with pytest.raises(ValueError, match=name):
        depth_supervision_mask(depth, **args)
