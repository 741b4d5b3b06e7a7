"""Exact radius-bounded KNN: ``coocc.ops.knn_radius``.

For each query, the ``k`` refs whose Euclidean distance is ``<= radius`` (inclusive),
sorted by (distance, ref index); missing slots hold index -1 and distance +inf.
Distances are float32, computed as ``sqrt(dx*dx + dy*dy + dz*dz)`` in that order by
every backend, so all backends (and brute force) agree exactly, ties included.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from coocc import _native
from coocc.ops import _arrays as arr
from coocc.ops import torch_twins

BACKENDS = ("auto", "grid", "kdtree", "bruteforce")


@dataclass(frozen=True)
class Neighbours:
    """Result of :func:`knn_radius`.

    Attributes:
        indices: (Q, k) int64 ref indices, -1 where fewer than k refs are within radius.
        distances: (Q, k) float32 distances, +inf where missing.
    """

    indices: Any
    distances: Any

    @property
    def mask(self) -> Any:
        """(Q, k) bool: which slots hold a neighbour."""
        return self.indices >= 0


def knn_radius(
    queries: arr.Array,
    refs: arr.Array,
    k: int,
    radius: float,
    *,
    query_batch: arr.Array | None = None,
    ref_batch: arr.Array | None = None,
    backend: str = "auto",
    cell_size: float | None = None,
    engine: str = "auto",
) -> Neighbours:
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
        raise ValueError(
            f"argument 'backend': unknown backend {backend!r}; choose one of {BACKENDS}"
        )
    if cell_size is not None:
        cell_size = arr.check_float("cell_size", cell_size, positive=True)
    q = arr.check_array("queries", queries, np.float32, (None, 3))
    rf = arr.check_array("refs", refs, np.float32, (None, 3))
    arr.same_kind("refs", "queries", rf, q)
    if (query_batch is None) != (ref_batch is None):
        missing = "ref_batch" if ref_batch is None else "query_batch"
        raise ValueError(f"argument '{missing}': query_batch and ref_batch go together")
    qb = rb = None
    if query_batch is not None and ref_batch is not None:
        qb = arr.check_batch_ids("query_batch", query_batch, q.shape[0])
        rb = arr.check_batch_ids("ref_batch", ref_batch, rf.shape[0])
        arr.same_kind("query_batch", "queries", qb, q)
        arr.same_kind("ref_batch", "queries", rb, q)

    if arr.use_torch(engine, q, rf):
        arr.check_array("queries", q, np.float32, (None, 3), finite=True)
        arr.check_array("refs", rf, np.float32, (None, 3), finite=True)
        idx, dist = torch_twins.knn_radius(
            arr.to_torch(q),
            arr.to_torch(rf),
            k,
            r,
            query_batch=None if qb is None else arr.to_torch(qb),
            ref_batch=None if rb is None else arr.to_torch(rb),
        )
        return Neighbours(arr.from_torch_like(q, idx), arr.from_torch_like(q, dist))

    idx_np, dist_np = _native.knn_radius(
        arr.to_numpy(q),
        arr.to_numpy(rf),
        k,
        r,
        query_batch=None if qb is None else arr.to_numpy(qb),
        ref_batch=None if rb is None else arr.to_numpy(rb),
        backend=backend,
        cell_size=cell_size,
    )
    return Neighbours(arr.like(q, idx_np), arr.like(q, dist_np))
