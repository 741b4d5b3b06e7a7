"""What a hostile dataset file may cause when a sample is read (``coocc viz sample``): one
``Error:`` line and exit status 1, or, for a file that is valid but padded with what is
never needed, success; never a traceback or memory beyond a small bound, whatever the
file claims (docs/design.md §4, threat model). Sizes are checked against the format
before reading: a sparse 2 GB scan is refused by its size, a PNG is measured by its
header, an ``.npz`` is read member by member with each ``.npy`` header checked first."""

from __future__ import annotations

import json
import re
import shutil
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from coocc.synth.presets import OCC3D_LIDAR_IN_EGO, preset
from coocc.synth.sample import make_sample
from coocc.synth.writers import write_kitti, write_nuscenes
from tests import hostile as h
from tests.test_output_paths import root_and_split

BOUND_MB = 200  # one sample's arrays and a figure; the blow-ups were gigabytes
GB = 1 << 30

# nuScenes-layout cases: (dataset, index field to point at the case file, file suffix,
# the file's bytes or a writer of it, the message expected or None for success)
Writer = Callable[[Path], None]


def _bytes(raw: bytes) -> Writer:
    return lambda p: p.write_bytes(raw)


def _sparse(size: int) -> Writer:
    return lambda p: (h.sparse_file(p, size), None)[1]


def _labels(**members: bytes) -> dict[str, bytes]:
    ok = h.npy_bytes(np.zeros((200, 200, 16), np.uint8))
    return {"semantics": ok, "mask_lidar": ok, "mask_camera": ok, **members}


_BIG_UNUSED = h.npz(_labels(unused=h.npy_bytes(np.zeros(300 << 20, np.uint8))))

NUSC_CASES: dict[str, tuple[str, str, str, Writer, str | None]] = {
    "a sparse 1 GB LiDAR scan": ("nusc", "lidar", ".pcd.bin", _sparse(20 * 50_000_000),
                                 "records, more than this format's"),
    "a LiDAR scan of a partial record": ("nusc", "lidar", ".pcd.bin", _bytes(b"\0" * 21),
                                         "not a whole number of 20-byte records"),
    "a GT header claiming (10**11, 4)": ("nusc", "occ", ".npy",
                                         _bytes(h.npy_header((10**11, 4), "<i8")),
                                         "more than this format's"),
    "a GT of objects": ("nusc", "occ", ".npy", _bytes(h.npy_bytes(np.array([{}], object))),
                        "pickled"),
    "a GT of timedeltas": ("nusc", "occ", ".npy",
                           _bytes(h.npy_bytes(np.zeros((1, 4), "m8[s]"))), "dtype <m8"),
    "a GT padded after its data": ("nusc", "occ", ".npy",
                                   _bytes(h.npy_bytes(np.zeros((1, 4), np.int64)) + b"\0" * 64),
                                   "truncated or padded"),
    "a 8000 x 8000 PNG header": ("nusc", "camera", ".png", _bytes(h.png_header(8000, 8000)),
                                 "pixels \\(more than"),
    "a 12000 x 12000 PNG header": ("nusc", "camera", ".png", _bytes(h.png_header(12000, 12000)),
                                   "claims more pixels"),
    "a 30000 x 30000 PNG header": ("nusc", "camera", ".png", _bytes(h.png_header(30000, 30000)),
                                   "claims more pixels"),
    "an image of another size": ("nusc", "camera", ".png", _bytes(h.png_header(64, 36)),
                                 "size \\(H, W\\) = \\(36, 64\\)"),
    "a PNG cut short": ("nusc", "camera", ".png", _bytes(h.png_header(160, 90)[:40]),
                        "image: unreadable"),
    "labels with an unused 300 MB member": ("occ3d", "occ", ".npz", _bytes(_BIG_UNUSED), None),
    "semantics that is no .npy": ("occ3d", "occ", ".npz",
                                  _bytes(h.npz(_labels(semantics=b"\0" * (1 << 20)))),
                                  "semantics: not a readable .npy"),
    "semantics claiming (10**11, 4)": ("occ3d", "occ", ".npz",
                                       _bytes(h.npz(_labels(semantics=h.npy_header((10**11, 4))))),
                                       "more than this format's"),
    "timedelta semantics": ("occ3d", "occ", ".npz",
                            _bytes(h.npz(_labels(semantics=h.npy_bytes(
                                np.zeros((200, 200, 16), "m8[s]"))))), "dtype <m8"),
    "an encrypted member": ("occ3d", "occ", ".npz",
                            _bytes(h.patch_central(h.npz(_labels()), 8, 1)), "encrypted"),
    "an unknown compression": ("occ3d", "occ", ".npz",
                               _bytes(h.patch_central(h.npz(_labels()), 10, 99)),
                               "compression method 99"),
    "a corrupt deflate stream": ("occ3d", "occ", ".npz",
                                 _bytes(h.corrupt_first_member(h.npz(_labels()))),
                                 "not a readable .npz"),
    "a stored member": ("occ3d", "occ", ".npz",
                        _bytes(h.npz(_labels(), zipfile.ZIP_STORED)), None),
}  # fmt: skip

KITTI_CASES: dict[str, tuple[str, Writer, str]] = {
    "a sparse 2 GB velodyne scan": ("velodyne/000000.bin", _sparse(2 * GB),
                                    "records, more than this format's"),
    "an oversized .label": ("voxels/000000.label", _sparse(1 << 30),
                             "records, more than this format's"),
    "a sparse 2 GB .invalid": ("voxels/000000.invalid", _sparse(2 * GB),
                               "bytes, more than this format's"),
    "a calib.txt of 100 MB": ("calib.txt", _sparse(100 << 20), "bytes, more than this format's"),
}  # fmt: skip


def _point_index(root: Path, i: int, field: str, rel: str) -> Path:
    doc = json.loads((root / "index_train.json").read_text())
    s = doc["samples"][0]
    if field == "lidar":
        s["lidar_path"] = rel
    elif field == "occ":
        s["occ_path"] = rel
    else:
        next(iter(s["cameras"].values()))["path"] = rel
    path = root / f"index_case{i}.json"
    path.write_text(json.dumps(doc))
    return path


@pytest.fixture(scope="module")
def outcomes(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[h.Outcome, Path]]:
    base = tmp_path_factory.mktemp("hostile-files")
    roots = {"nusc": base / "nusc", "occ3d": base / "occ3d"}
    write_nuscenes(roots["nusc"], [make_sample(40, preset("nusc-tiny", sweeps=1))])
    write_nuscenes(roots["occ3d"], [make_sample(41, preset("occ3d-tiny", sweeps=1))],
                   gt_layout="occ3d", lidar_in_ego=OCC3D_LIDAR_IN_EGO)  # fmt: skip
    kitti = base / "kitti"
    write_kitti(kitti, [make_sample(42, preset("kitti", sweeps=1))])
    # The first command reads a good sample: torch's and the figure's first allocations are
    # not charged to a case.
    batch = [["viz", "sample", "--data", str(roots["nusc"]), "--split", "train",
              "--count", "1", "--out", str(base / "warm-up")]]  # fmt: skip
    outs = {}
    for i, (case, (dataset, field, suffix, write, _)) in enumerate(sorted(NUSC_CASES.items())):
        rel = f"cases/{i}{suffix}"
        (roots[dataset] / "cases").mkdir(exist_ok=True)
        write(roots[dataset] / rel)
        index = _point_index(roots[dataset], i, field, rel)
        outs[case] = base / f"out{i}"
        batch.append(["viz", "sample", *root_and_split(index), "--count", "1",
                      "--out", str(outs[case])])  # fmt: skip
    for i, (case, (rel, write, _)) in enumerate(sorted(KITTI_CASES.items())):
        root = base / f"kitti{i}"
        shutil.copytree(kitti, root)
        target = root / "sequences" / "00" / rel
        target.unlink()
        write(target)
        outs[case] = base / f"kout{i}"
        batch.append(["viz", "sample", "--data", str(root), "--count", "1",
                      "--out", str(outs[case])])  # fmt: skip
    results = h.run_measured(batch, base, preload=("coocc.data.datasets", "coocc.viz"))
    assert results[0].exit_code == 0, results[0]
    names = sorted(NUSC_CASES) + sorted(KITTI_CASES)
    return {c: (r, outs[c]) for c, r in zip(names, results[1:], strict=True)}


def _expected(case: str) -> str | None:
    return NUSC_CASES[case][4] if case in NUSC_CASES else KITTI_CASES[case][2]


@pytest.mark.parametrize("case", sorted(NUSC_CASES) + sorted(KITTI_CASES))
def test_a_hostile_dataset_file_is_one_line_and_costs_little(outcomes, case: str):
    outcome, out = outcomes[case]
    want = _expected(case)
    if want is None:  # valid, with what is never read around it
        assert outcome.exit_code == 0 and outcome.raised is None, outcome
        assert list(out.glob("*.png"))
    else:
        line = h.one_error_line(outcome)
        assert re.search(want, line), line
        assert not out.exists()  # nothing written
    assert outcome.added_mb < BOUND_MB, outcome
