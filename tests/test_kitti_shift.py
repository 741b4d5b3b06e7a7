"""SemanticKITTI voxel files from before the 2020-08-24 fix (semantic-kitti-api issue 49):
written with the counter advanced before each write, read back where they belong."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from coocc.data.formats import semantickitti as kitti
from coocc.labels import IGNORE

N = int(np.prod(kitti.GRID))


def _as_old_voxelizer_wrote(flat: np.ndarray) -> np.ndarray:
    """The buggy saveVoxelGrid: ``counter += 1; out[counter] = value`` — voxel i lands at
    i + 1, slot 0 keeps its zero, the last voxel falls off the end."""
    old = np.zeros_like(flat)
    old[1:] = flat[:-1]
    return old


def test_a_pre2020_frame_reads_back_where_it_belongs(tmp_path: Path):
    rng = np.random.default_rng(0)
    classes = rng.integers(0, 20, kitti.GRID).astype(np.uint8)
    invalid = rng.random(kitti.GRID) < 0.1
    kitti.write_label(tmp_path / "new.label", classes)
    raw = np.fromfile(tmp_path / "new.label", dtype="<u2")
    _as_old_voxelizer_wrote(raw).tofile(tmp_path / "old.label")
    old_invalid = _as_old_voxelizer_wrote(invalid.reshape(-1)).reshape(kitti.GRID)
    kitti.write_bitmask(tmp_path / "old.invalid", old_invalid)

    mask = kitti.read_bitmask(tmp_path / "old.invalid", "invalid", pre2020_shift=True)
    assert np.array_equal(mask.reshape(-1)[:-1], invalid.reshape(-1)[:-1])
    assert mask.reshape(-1)[-1]  # the lost voxel: invalid
    got = kitti.read_label(tmp_path / "old.label", mask, pre2020_shift=True).reshape(-1)
    want = np.where(invalid, IGNORE, classes).reshape(-1)
    assert np.array_equal(got[:-1], want[:-1]) and got[-1] == IGNORE
    # Read as if current, the old file is one voxel up: along z, wrapping to the next y.
    plain = kitti.read_label(tmp_path / "old.label").reshape(kitti.GRID)
    assert np.array_equal(plain[3, 4, 6], classes[3, 4, 5])
    assert np.array_equal(plain[3, 5, 0], classes[3, 4, 31])


def test_current_files_are_read_as_they_are(tmp_path: Path):
    classes = np.random.default_rng(1).integers(0, 20, kitti.GRID).astype(np.uint8)
    kitti.write_label(tmp_path / "a.label", classes)
    assert np.array_equal(kitti.read_label(tmp_path / "a.label"), classes)
