"""Class-coloured voxels as PLY files that MeshLab, CloudCompare and Blender open: one cube
per voxel (8 vertices, 6 quads, the colour on every vertex) or one point per voxel centre.
Binary little-endian PLY 1.0; coordinates in the LiDAR / ego frame the GT uses (metres)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np

from coocc.atomic import write_bytes_atomic

Mode = Literal["cubes", "points"]

# The unit cube's corners (x, y, z in {0, 1}) and its faces, counter-clockwise seen from
# outside, so every normal points out.
_CORNERS = np.array(
    [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]],
    dtype=np.float64,
)
_FACES = np.array(
    [[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]],
    dtype=np.int32,
)


def voxels_ply(centres: np.ndarray, colours: np.ndarray, size: float, mode: Mode) -> bytes:
    """The PLY bytes of voxels at ``centres`` (M, 3) metres with ``colours`` (M, 3) uint8
    RGB: ``cubes`` of edge ``size``, or ``points`` at the centres."""
    if centres.ndim != 2 or centres.shape[1] != 3 or colours.shape != centres.shape:
        raise ValueError(
            f"argument 'centres': expected (M, 3) with colours (M, 3), got {centres.shape} "
            f"and {colours.shape}"
        )
    if mode not in ("cubes", "points"):
        raise ValueError(f"argument 'mode': unknown mode {mode!r}; choose cubes, points")
    vertex = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                       ("red", "u1"), ("green", "u1"), ("blue", "u1")])  # fmt: skip
    if mode == "points":
        xyz, rgb, faces = centres.astype(np.float64), colours, None
    else:
        corners = centres[:, None, :] - size / 2 + _CORNERS[None] * size  # (M, 8, 3)
        xyz = corners.reshape(-1, 3)
        rgb = np.repeat(colours, 8, axis=0)
        faces = _FACES[None] + 8 * np.arange(len(centres), dtype=np.int32)[:, None, None]
    vertices = np.empty(len(xyz), vertex)
    for k, name in enumerate("xyz"):
        vertices[name] = xyz[:, k]
    for k, name in enumerate(("red", "green", "blue")):
        vertices[name] = rgb[:, k]
    header = ["ply", "format binary_little_endian 1.0", "comment written by coocc",
              f"element vertex {len(vertices)}", "property float x", "property float y",
              "property float z", "property uchar red", "property uchar green",
              "property uchar blue"]  # fmt: skip
    body = [vertices.tobytes()]
    if faces is not None:
        header += [f"element face {len(faces) * 6}", "property list uchar int vertex_indices"]
        face = np.dtype([("n", "u1"), ("v", "<i4", (4,))])
        rows = np.empty(len(faces) * 6, face)
        rows["n"] = 4
        rows["v"] = faces.reshape(-1, 4)
        body.append(rows.tobytes())
    header.append("end_header")
    return ("\n".join(header) + "\n").encode("ascii") + b"".join(body)


def write_voxels_ply(
    path: Path, centres: np.ndarray, colours: np.ndarray, size: float, mode: Mode = "cubes"
) -> None:
    """Writes :func:`voxels_ply` to ``path`` atomically."""
    write_bytes_atomic(path, voxels_ply(centres, colours, size, mode))
