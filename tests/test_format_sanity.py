"""Data the formats cannot tell apart by size alone, caught by sanity checks, and every
way a GT file can fail to read: a DataFormatError naming the file, never a traceback."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from coocc.data.errors import DataFormatError
from coocc.data.formats import occupancy as occ
from coocc.data.formats import semantickitti as kitti


def _nuscenes_scan(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    xyz = rng.uniform(-40, 40, size=(n, 3))
    intensity = rng.integers(0, 120, size=(n, 1))
    ring = rng.integers(0, 32, size=(n, 1))
    return np.concatenate([xyz, intensity, ring], axis=1).astype("<f4")


def test_a_real_shaped_nuscenes_scan_reads(tmp_path: Path) -> None:
    scan = _nuscenes_scan(64)
    (tmp_path / "a.pcd.bin").write_bytes(scan.tobytes())
    np.testing.assert_array_equal(occ.read_nuscenes_points(tmp_path / "a.pcd.bin"), scan)


def test_float64_scan_whose_size_fits_is_refused(tmp_path: Path) -> None:
    scan = _nuscenes_scan(64).astype("<f8")  # 40 bytes a point: a whole number of 20s
    path = tmp_path / "f64.pcd.bin"
    path.write_bytes(scan.tobytes())
    with pytest.raises(DataFormatError, match=r"f64\.pcd\.bin.*not a"):
        occ.read_nuscenes_points(path)


def test_nuscenes_scan_read_as_kitti_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "000000.bin"
    path.write_bytes(_nuscenes_scan(64).tobytes())  # 64 · 20 bytes = 80 KITTI records
    with pytest.raises(DataFormatError, match=r"000000\.bin.*remission"):
        kitti.read_velodyne(path)


def test_empty_scan_is_an_error_unless_asked(tmp_path: Path) -> None:
    path = tmp_path / "empty.pcd.bin"
    path.write_bytes(b"")
    with pytest.raises(DataFormatError, match="empty scan"):
        occ.read_nuscenes_points(path)
    assert occ.read_nuscenes_points(path, allow_empty=True).shape == (0, 5)
    with pytest.raises(DataFormatError, match="empty scan"):
        kitti.read_velodyne(path)


def _gt(tmp_path: Path, name: str, rows: object) -> Path:
    path = tmp_path / name
    np.save(path, rows)
    return path


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda p: p.write_bytes(b""), "not a readable .npy"),
        (lambda p: p.write_bytes(b"PK\x03\x04garbage"), "not a readable .npy"),
        (lambda p: p.write_bytes(b"\x93NUMPY\x01\x00"), "not a readable .npy"),
    ],
    ids=["zero-bytes", "bad-zip", "truncated-header"],
)
def test_unreadable_gt_files_are_named(tmp_path: Path, make, message: str) -> None:
    path = tmp_path / "gt.npy"
    make(path)
    with pytest.raises(DataFormatError, match=message) as e:
        occ.read_sparse(path, occ.SURROUNDOCC)
    assert "gt.npy" in str(e.value)


def test_npz_where_npy_expected_is_named(tmp_path: Path) -> None:
    path = tmp_path / "gt.npy"
    with path.open("wb") as f:
        np.savez(f, rows=np.zeros((1, 4), np.int64))
    with pytest.raises(DataFormatError, match=r"\.npz archive"):
        occ.read_sparse(path, occ.SURROUNDOCC)


def test_complex_and_duplicate_gt_rows_are_refused(tmp_path: Path) -> None:
    rows = np.array([[1, 2, 3, 4], [5, 6, 7, 8]], np.int64)
    assert occ.read_sparse(_gt(tmp_path, "ok.npy", rows), occ.SURROUNDOCC)[1, 2, 3] == 4
    with pytest.raises(DataFormatError, match="dtype <c8; expected bool, int, uint, float"):
        occ.read_sparse(_gt(tmp_path, "c.npy", rows.astype(np.complex64)), occ.SURROUNDOCC)
    twice = np.array([[1, 2, 3, 4], [1, 2, 3, 9]], np.int64)
    with pytest.raises(DataFormatError, match="listed twice"):
        occ.read_sparse(_gt(tmp_path, "dup.npy", twice), occ.SURROUNDOCC)


def test_zero_byte_gt_through_eval_is_one_line_not_aborted(tmp_path: Path) -> None:
    """A zero-byte .npy once surfaced as click's bare "Aborted!" (an EOFError)."""
    from click.testing import CliRunner

    from coocc.cli import main
    from tests.test_output_paths import one_line_error, write_checkpoint, write_dataset

    root = write_dataset(tmp_path / "data")
    index = json.loads((root / "index_train.json").read_text())
    gt = root / index["samples"][0]["occ_path"]
    gt.write_bytes(b"")
    ckpt = write_checkpoint(tmp_path / "last.pt")
    res = CliRunner().invoke(
        main, ["eval", "--ckpt", str(ckpt), "--data", str(root), "--split", "train"]
    )
    line = one_line_error(res)
    assert str(gt) in line and "not a readable .npy" in line and "Aborted" not in res.output
