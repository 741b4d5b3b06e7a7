"""Torch twins of the Rust kernels: same semantics, for tensors on any device.

They run on CPU too, which is how their parity with the Rust path is tested here.
Inputs are already validated by the public functions in :mod:`coocc.ops`.
"""

from __future__ import annotations

import math

import numpy as np
import torch


def voxelize(
    points: torch.Tensor,
    voxel_size: tuple[float, ...],
    pc_range: tuple[float, ...],
    grid_shape: tuple[int, int, int],
    *,
    batch: torch.Tensor | None,
    max_points: int | None,
    max_voxels: int | None,
    with_max: bool,
) -> tuple[torch.Tensor, ...] | tuple[torch.Tensor | None, ...]:
    """See :func:`coocc.ops.voxelize`; returns its fields in order."""
    dev = points.device
    n, f = points.shape
    lo = torch.tensor(pc_range[:3], dtype=torch.float32, device=dev)
    vs = torch.tensor(voxel_size, dtype=torch.float32, device=dev)
    dims = torch.tensor(grid_shape, dtype=torch.int64, device=dev)
    fidx = torch.floor((points[:, :3] - lo) / vs)
    inside = ((fidx >= 0) & (fidx < dims.to(torch.float32))).all(dim=1)
    idx = fidx.to(torch.int64)
    cells = int(np.prod(grid_shape))
    b = batch if batch is not None else torch.zeros(n, dtype=torch.int64, device=dev)
    key = b * cells + (idx[:, 0] * grid_shape[1] + idx[:, 1]) * grid_shape[2] + idx[:, 2]
    key = torch.where(inside, key, torch.full_like(key, -1))

    point_ids = torch.nonzero(inside).squeeze(1)
    sorted_keys, order = torch.sort(key[point_ids], stable=True)
    members = point_ids[order]  # kept points in (key, index) order
    uniq, counts_all = torch.unique_consecutive(sorted_keys, return_counts=True)
    m_all = uniq.shape[0]
    seg_start = torch.cumsum(counts_all, 0) - counts_all
    voxel_of_member = torch.repeat_interleave(torch.arange(m_all, device=dev), counts_all)
    rank = torch.arange(members.shape[0], device=dev) - seg_start[voxel_of_member]

    keep_voxel = torch.ones(m_all, dtype=torch.bool, device=dev)
    if max_voxels is not None and max_voxels < m_all:
        firsts = members[seg_start]
        threshold = torch.kthvalue(firsts, max_voxels).values
        keep_voxel = firsts <= threshold
    keep_member = keep_voxel[voxel_of_member]
    if max_points is not None:
        keep_member &= rank < max_points
    new_id = torch.cumsum(keep_voxel.to(torch.int64), 0) - 1
    m = int(keep_voxel.sum())

    kept = members[keep_member]
    kept_voxel = new_id[voxel_of_member[keep_member]]
    kept_rank = rank[keep_member]
    point_voxel = torch.full((n,), -1, dtype=torch.int64, device=dev)
    point_voxel[kept] = kept_voxel

    vkey = uniq[keep_voxel]
    cell = vkey % cells
    coords = torch.stack(
        [
            cell // (grid_shape[1] * grid_shape[2]),
            (cell // grid_shape[2]) % grid_shape[1],
            cell % grid_shape[2],
        ],
        dim=1,
    ).to(torch.int32)
    batch_out = (vkey // cells).to(torch.int32)
    counts = torch.bincount(kept_voxel, minlength=m).to(torch.int32)
    feats = points[kept]
    sums = torch.zeros((m, f), dtype=torch.float64, device=dev)
    sums.index_add_(0, kept_voxel, feats.to(torch.float64))
    mean = (sums / counts.clamp(min=1).to(torch.float64)[:, None]).to(torch.float32)
    vmax = None
    if with_max:
        vmax = torch.full((m, f), -math.inf, dtype=torch.float32, device=dev)
        vmax.scatter_reduce_(
            0, kept_voxel[:, None].expand(-1, f), feats, reduce="amax", include_self=True
        )
    padded = None
    if max_points is not None:
        padded = torch.zeros((m, max_points, f), dtype=torch.float32, device=dev)
        padded[kept_voxel, kept_rank] = feats
    return point_voxel, coords, batch_out, counts, mean, vmax, padded


def _pair_distance(q: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
    """The kernels' one distance: float32, summed in x, y, z order, then sqrt.

    The sqrt is taken in float64 and rounded to float32, which gives the correctly
    rounded float32 sqrt (torch's vectorised CPU sqrt is not always correctly rounded).
    """
    dx = q[:, 0] - r[:, 0]
    dy = q[:, 1] - r[:, 1]
    dz = q[:, 2] - r[:, 2]
    return torch.sqrt((dx * dx + dy * dy + dz * dz).to(torch.float64)).to(torch.float32)


_OFFSETS = torch.tensor(
    [[x, y, z] for x in (-1, 0, 1) for y in (-1, 0, 1) for z in (-1, 0, 1)], dtype=torch.int64
)


def knn_radius(
    queries: torch.Tensor,
    refs: torch.Tensor,
    k: int,
    radius: float,
    *,
    query_batch: torch.Tensor | None,
    ref_batch: torch.Tensor | None,
    chunk_pairs: int = 1 << 24,
) -> tuple[torch.Tensor, torch.Tensor]:
    """See :func:`coocc.ops.knn_radius`. Cells of edge ``radius``: every match lies in
    the 27 cells around the query's. Candidate pairs are generated per query chunk,
    filtered, and ordered by (query, distance, ref index)."""
    dev = queries.device
    nq, nr = queries.shape[0], refs.shape[0]
    out_idx = torch.full((nq, k), -1, dtype=torch.int64, device=dev)
    out_dist = torch.full((nq, k), math.inf, dtype=torch.float32, device=dev)
    if nq == 0 or nr == 0:
        return out_idx, out_dist
    r32 = float(np.float32(radius))
    cell = float(radius)
    origin = refs.to(torch.float64).min(dim=0).values - cell / 2
    ref_cell = torch.floor((refs.to(torch.float64) - origin) / cell).to(torch.int64)
    dims = ref_cell.max(dim=0).values + 1
    qb = query_batch if query_batch is not None else torch.zeros(nq, dtype=torch.int64, device=dev)
    rb = ref_batch if ref_batch is not None else torch.zeros(nr, dtype=torch.int64, device=dev)
    nb = int(max(int(qb.max()), int(rb.max()))) + 1
    d0, d1, d2 = (int(v) for v in dims)
    if d0 * d1 * d2 * nb >= 2**62:
        raise ValueError("argument 'radius': the refs span too many cells for the grid search")

    def key(b: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        return ((b * d0 + c[..., 0]) * d1 + c[..., 1]) * d2 + c[..., 2]

    ref_keys = key(rb, ref_cell)
    sorted_keys, perm = torch.sort(ref_keys, stable=True)
    q_cell = torch.floor((queries.to(torch.float64) - origin) / cell)
    q_cell = q_cell.clamp(-(2**40), 2**40).to(torch.int64)
    offsets = _OFFSETS.to(dev)

    # Choose a query chunk so that the candidate pairs stay near chunk_pairs.
    per_query = max(1.0, 27.0 * nr / max(1, d0 * d1 * d2 * nb))
    step = max(1, min(nq, int(chunk_pairs / per_query)))
    for s in range(0, nq, step):
        e = min(nq, s + step)
        cells = q_cell[s:e, None, :] + offsets[None]  # (c, 27, 3)
        inside = ((cells >= 0) & (cells < dims)).all(dim=-1)
        ck = key(qb[s:e, None].expand(-1, 27), cells)
        lo = torch.searchsorted(sorted_keys, ck, right=False)
        hi = torch.searchsorted(sorted_keys, ck, right=True)
        cnt = torch.where(inside, hi - lo, torch.zeros_like(lo)).reshape(-1)
        total = int(cnt.sum())
        if total == 0:
            continue
        starts = lo.reshape(-1)
        run = torch.repeat_interleave(torch.arange(cnt.shape[0], device=dev), cnt)
        first = torch.cumsum(cnt, 0) - cnt
        pos = starts[run] + (torch.arange(total, device=dev) - first[run])
        ref_ids = perm[pos]
        q_ids = s + torch.div(run, 27, rounding_mode="floor")
        dist = _pair_distance(queries[q_ids], refs[ref_ids])
        ok = dist <= r32
        q_ids, ref_ids, dist = q_ids[ok], ref_ids[ok], dist[ok]
        # Lexicographic (query, distance, ref) by stable sorts from the last key.
        o = torch.argsort(ref_ids, stable=True)
        o = o[torch.argsort(dist[o], stable=True)]
        o = o[torch.argsort(q_ids[o], stable=True)]
        q_ids, ref_ids, dist = q_ids[o], ref_ids[o], dist[o]
        n_per = torch.bincount(q_ids - s, minlength=e - s)
        group_start = torch.cumsum(n_per, 0) - n_per
        slot = torch.arange(q_ids.shape[0], device=dev) - group_start[q_ids - s]
        take = slot < k
        out_idx[q_ids[take], slot[take]] = ref_ids[take]
        out_dist[q_ids[take], slot[take]] = dist[take]
    return out_idx, out_dist


def sample_depths(near: float, far: float, n: int, device: torch.device) -> torch.Tensor:
    """``near + (far − near) · s / (n − 1)`` in float64, then float32 (as the kernel)."""
    near32, far32 = float(np.float32(near)), float(np.float32(far))
    s = torch.arange(n, dtype=torch.float64, device=device)
    return (near32 + (far32 - near32) * s / (n - 1)).to(torch.float32)


def ray_samples(
    intrinsics: torch.Tensor,
    cam_to_lidar: torch.Tensor,
    image_size: tuple[int, int],
    *,
    downsample: int,
    n_samples: int,
    near: float,
    far: float,
    post_transform: torch.Tensor | None,
    pc_range: tuple[float, ...] | None,
    with_grid: bool,
) -> tuple[torch.Tensor | None, ...]:
    """See :func:`coocc.ops.ray_samples`; returns its fields in order."""
    dev = intrinsics.device
    f = downsample
    hd, wd = image_size[0] // f, image_size[1] // f
    proj = intrinsics.to(torch.float64)
    if post_transform is not None:
        proj = post_transform.to(torch.float64) @ proj
    det = torch.linalg.det(proj)
    scale = proj.abs().amax(dim=(1, 2))
    if bool((det.abs() <= 1e-12 * scale**3).any()):
        name = "post_transform" if post_transform is not None else "intrinsics"
        raise ValueError(f"argument '{name}': the pixel projection is singular")
    bottom = cam_to_lidar[:, 3, :]
    expect = torch.tensor([0.0, 0.0, 0.0, 1.0], device=dev)
    if not bool((bottom == expect).all()):
        raise ValueError("argument 'cam_to_lidar': last row must be [0, 0, 0, 1]")
    pixel_to_cam = torch.linalg.inv(proj)  # (N, 3, 3)
    half = (f - 1) / 2.0
    v = torch.arange(hd, dtype=torch.float64, device=dev) * f + half
    u = torch.arange(wd, dtype=torch.float64, device=dev) * f + half
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    pix = torch.stack([uu, vv, torch.ones_like(uu)], dim=-1)  # (Hd, Wd, 3)
    dc = torch.einsum("nij,hwj->nhwi", pixel_to_cam, pix)
    dc = dc / dc[..., 2:3]
    rot = cam_to_lidar[:, :3, :3].to(torch.float64)
    dl = torch.einsum("nij,nhwj->nhwi", rot, dc)
    norm = torch.linalg.vector_norm(dl, dim=-1)
    d32 = dl.to(torch.float32)
    norm32 = norm.to(torch.float32)
    directions = (dl / norm[..., None]).to(torch.float32)
    trans = cam_to_lidar[:, :3, 3]  # float32
    depths = sample_depths(near, far, n_samples, dev)
    steps = torch.empty_like(depths)
    steps[:-1] = depths[1:] - depths[:-1]
    steps[-1] = depths[-1] - depths[-2]
    points = (
        trans[:, None, None, None, :] + depths[None, None, None, :, None] * d32[:, :, :, None, :]
    )
    deltas = steps[None, None, None, :] * norm32[..., None]
    n = intrinsics.shape[0]
    origins = trans[:, None, None, :].expand(n, hd, wd, 3).contiguous()
    valid = grid = None
    if pc_range is not None:
        lo = torch.tensor(pc_range[:3], dtype=torch.float32, device=dev)
        hi = torch.tensor(pc_range[3:], dtype=torch.float32, device=dev)
        valid = ((points >= lo) & (points < hi)).all(dim=-1)
        if with_grid:
            sc = torch.tensor(
                [np.float32(2.0 / (pc_range[a + 3] - pc_range[a])) for a in range(3)],
                dtype=torch.float32,
                device=dev,
            )
            grid = ((points - lo) * sc - 1.0).flip(-1).contiguous()
    return depths, points, deltas, directions, norm32, origins, valid, grid


def raycast(
    labels: torch.Tensor,
    lo: tuple[float, float, float],
    voxel_size: tuple[float, ...],
    origins: torch.Tensor,
    directions: torch.Tensor,
    max_distance: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """See :func:`coocc.ops.raycast`: the same DDA, all rays stepping together (the
    active set shrinks as rays hit or leave), in the same float64 operation order."""
    dev = origins.device
    n = origins.shape[0]
    dims = torch.tensor(labels.shape, dtype=torch.int64, device=dev)
    lo_t = torch.tensor(lo, dtype=torch.float64, device=dev)
    vs = torch.tensor(voxel_size, dtype=torch.float64, device=dev)
    o = origins.to(torch.float64)
    d = directions.to(torch.float64)
    if bool((d == 0).all(dim=1).any()):
        raise ValueError("argument 'directions': a ray has a zero direction")
    # Traverse with the direction as given, in units of its length (as the kernel does).
    norm = torch.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2])
    hi = lo_t + dims.to(torch.float64) * vs

    t_enter = torch.zeros(n, dtype=torch.float64, device=dev)
    t_exit = float(np.float32(max_distance)) / norm
    face = torch.full((n,), -1, dtype=torch.int64, device=dev)
    miss = torch.zeros(n, dtype=torch.bool, device=dev)
    for a in range(3):
        da, oa = d[:, a], o[:, a]
        flat = da == 0
        miss |= flat & ((oa < lo_t[a]) | (oa >= hi[a]))
        safe = torch.where(flat, torch.ones_like(da), da)
        t0, t1 = (lo_t[a] - oa) / safe, (hi[a] - oa) / safe
        near, far = torch.minimum(t0, t1), torch.maximum(t0, t1)
        update = ~flat & (near > t_enter)
        t_enter = torch.where(update, near, t_enter)
        face = torch.where(update, 2 * a + (da < 0).long(), face)
        t_exit = torch.where(flat, t_exit, torch.minimum(t_exit, far))
    miss |= t_enter > t_exit

    p = o + t_enter[:, None] * d
    idx = torch.floor((p - lo_t) / vs).long().clamp(min=torch.zeros_like(dims), max=dims - 1)
    pos = d > 0
    step = torch.where(pos, 1, torch.where(d < 0, -1, 0))
    boundary = lo_t + (idx + pos.long()).to(torch.float64) * vs
    safe_d = torch.where(d == 0, torch.ones_like(d), d)
    t_max = torch.where(d == 0, torch.inf, (boundary - o) / safe_d)
    t_delta = torch.where(d == 0, torch.inf, vs / safe_d.abs())

    out_t = torch.full((n,), math.inf, dtype=torch.float32, device=dev)
    out_label = torch.zeros(n, dtype=torch.uint8, device=dev)
    out_voxel = torch.full((n, 3), -1, dtype=torch.int32, device=dev)
    out_face = torch.full((n,), -1, dtype=torch.int8, device=dev)
    active = torch.nonzero(~miss).squeeze(1)
    t = t_enter[active]
    idx, step, t_max, t_delta = idx[active], step[active], t_max[active], t_delta[active]
    face, t_exit = face[active], t_exit[active]
    strides = torch.tensor(
        [labels.shape[1] * labels.shape[2], labels.shape[2], 1], dtype=torch.int64, device=dev
    )
    flat_labels = labels.reshape(-1)
    while active.numel():
        lab = flat_labels[(idx * strides).sum(dim=1)]
        hit = lab != 0
        if bool(hit.any()):
            rows = active[hit]
            out_t[rows] = (t[hit] * norm[rows]).to(torch.float32)
            out_label[rows] = lab[hit]
            out_voxel[rows] = idx[hit].to(torch.int32)
            out_face[rows] = face[hit].to(torch.int8)
        # Step across the nearest boundary (argmin takes the first, i.e. lowest, axis).
        axis = torch.argmin(t_max, dim=1)
        r = torch.arange(axis.shape[0], device=dev)
        t = t_max[r, axis]
        new_idx = idx.clone()
        new_idx[r, axis] += step[r, axis]
        inside = (new_idx[r, axis] >= 0) & (new_idx[r, axis] < dims[axis])
        keep = ~hit & (t <= t_exit) & inside
        t_max[r, axis] += t_delta[r, axis]
        face = 2 * axis + (step[r, axis] < 0).long()
        active, t, idx = active[keep], t[keep], new_idx[keep]
        step, t_max, t_delta, face, t_exit = (
            step[keep],
            t_max[keep],
            t_delta[keep],
            face[keep],
            t_exit[keep],
        )
    return out_t, out_label, out_voxel, out_face
