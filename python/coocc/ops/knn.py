"""Exact radius-bounded KNN: ``coocc.ops.knn_radius``.

For each query, the ``k`` refs whose Euclidean distance is ``<= radius`` (inclusive),
sorted by (distance, ref index); missing slots hold index -1 and distance +inf.
Distances are float32, computed as ``sqrt(dx*dx + dy*dy + dz*dz)`` in that order by
every backend, so all backends (and brute force) agree exactly, ties included.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Generic

import numpy as np
import torch

from coocc import _native
from coocc.ops import _arrays as arr
from coocc.ops._arrays import ArrayT
from coocc.ops._dispatch import dispatch

BACKENDS = ("auto", "grid", "kdtree", "bruteforce")


@dataclass(frozen=True)
class Neighbours(Generic[ArrayT]):
    """Result of :func:`knn_radius`.

    Attributes:
        indices: (Q, k) int64 ref indices, -1 where fewer than k refs are within radius.
        distances: (Q, k) float32 distances, +inf where missing.
    """

    indices: ArrayT
    distances: ArrayT

    @property
    def mask(self) -> ArrayT:
        """(Q, k) bool: which slots hold a neighbour."""
        return self.indices >= 0


def knn_radius(
    queries: ArrayT,
    refs: ArrayT,
    k: int,
    radius: float,
    *,
    query_batch: ArrayT | None = None,
    ref_batch: ArrayT | None = None,
    backend: str = "auto",
    cell_size: float | None = None,
    engine: str = "auto",
) -> Neighbours[ArrayT]:
    """The k nearest refs within ``radius`` of every query.

    Args:
        queries: (Q, 3) float32 points.
        refs: (R, 3) float32 points.
        k: neighbours per query, >= 1.
        radius: inclusive search radius, > 0.
        query_batch, ref_batch: (Q,) and (R,) int64 batch ids (give both or neither);
            a query never matches a ref of another batch element.
        backend: "grid" (uniform cells; best for voxel coordinates and small radius),
            "kdtree" (kiddo; general points), "bruteforce", or "auto" (grid for
            near-integer coordinates with radius <= 8, else kdtree). All agree exactly.
        cell_size: grid cell edge (default radius / 2; at least radius / 8).
        engine: "auto" (Rust for numpy/CPU tensors, torch for CUDA), "native" or "torch".
            The torch twin is a grid search with the same results for every backend.

    Returns:
        :class:`Neighbours` as numpy arrays or tensors, like the input.
    """
    k = arr.check_positive_int("k", k)
    r = arr.check_float("radius", radius, positive=True)
    if backend not in BACKENDS:
        raise arr.InvalidArgumentError(
            f"argument 'backend': unknown backend {backend!r}; choose one of {BACKENDS}"
        )
    if cell_size is not None:
        cell_size = arr.check_float("cell_size", cell_size, positive=True)
    q = arr.check_array("queries", queries, np.float32, (None, 3), finite=True)
    rf = arr.check_array("refs", refs, np.float32, (None, 3), finite=True)
    arr.same_kind("refs", "queries", rf, q)
    if (query_batch is None) != (ref_batch is None):
        missing = "ref_batch" if ref_batch is None else "query_batch"
        raise arr.InvalidArgumentError(
            f"argument '{missing}': query_batch and ref_batch go together"
        )
    qb = rb = None
    if query_batch is not None and ref_batch is not None:
        qb = arr.check_batch_ids("query_batch", query_batch, q.shape[0])
        rb = arr.check_batch_ids("ref_batch", ref_batch, rf.shape[0])
        arr.same_kind("query_batch", "queries", qb, q)
        arr.same_kind("ref_batch", "queries", rb, q)

    return dispatch(
        Neighbours,
        engine,
        {"queries": q, "refs": rf, "query_batch": qb, "ref_batch": rb},
        native=_native.knn_radius,
        twin=_knn_radius_torch,
        k=k,
        radius=r,
        backend=backend,
        cell_size=cell_size,
    )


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


def _knn_radius_torch(
    queries: torch.Tensor,
    refs: torch.Tensor,
    query_batch: torch.Tensor | None,
    ref_batch: torch.Tensor | None,
    *,
    k: int,
    radius: float,
    backend: str,
    cell_size: float | None,
    chunk_pairs: int = 1 << 24,
) -> Neighbours[torch.Tensor]:
    """The torch twin of :func:`knn_radius`, for tensors on any device: a grid search
    whose results equal every native backend's, so ``backend`` and ``cell_size`` (the
    native search's tuning) do not change it. Cells of edge ``radius``: every match lies
    in the 27 cells around the query's. Candidate pairs are generated per query chunk,
    filtered, and ordered by (query, distance, ref index)."""
    del backend, cell_size
    dev = queries.device
    nq, nr = queries.shape[0], refs.shape[0]
    out_idx = torch.full((nq, k), -1, dtype=torch.int64, device=dev)
    out_dist = torch.full((nq, k), math.inf, dtype=torch.float32, device=dev)
    if nq == 0 or nr == 0:
        return Neighbours(indices=out_idx, distances=out_dist)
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
        raise arr.RequestTooLargeError(
            "argument 'radius': the refs span too many cells for the grid search"
        )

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
    return Neighbours(indices=out_idx, distances=out_dist)
