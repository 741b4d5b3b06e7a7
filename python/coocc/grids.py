"""The ground-truth grids of the benchmarks coocc reads: shape (X, Y, Z), voxel size
(metres) and range (x0, y0, z0, x1, y1, z1) in the LiDAR / ego frame. One place for the
config's presets and the format readers (docs/design.md §3)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class BenchmarkGrid:
    shape: tuple[int, int, int]
    voxel_size: float
    pc_range: tuple[float, float, float, float, float, float]


SURROUNDOCC = BenchmarkGrid((200, 200, 16), 0.5, (-50.0, -50.0, -5.0, 50.0, 50.0, 3.0))
NUSC_OCCUPANCY = BenchmarkGrid((512, 512, 40), 0.2, (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0))
OCC3D = BenchmarkGrid((200, 200, 16), 0.4, (-40.0, -40.0, -1.0, 40.0, 40.0, 5.4))
SEMANTICKITTI = BenchmarkGrid((256, 256, 32), 0.2, (0.0, -25.6, -2.0, 51.2, 25.6, 4.4))
