"""The scene viewers: the Rerun recording read back with Rerun's own dataframe reader, the
PLY export parsed back with plyfile, and the frame values they share (coocc.scene_frames)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from coocc.cli import main
from coocc.config import load_config
from coocc.data.build import open_dataset
from coocc.labels import NUSCENES_PALETTE
from coocc.scene_frames import CameraView, VoxelErrors, VoxelGrid

rr = pytest.importorskip("rerun")
plyfile = pytest.importorskip("plyfile")

FRAMES = 2


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, list[dict]]:
    """A two-frame synthetic nuScenes-layout split, and beside it the predictions a model
    would write (dense/NAME.npy): the GT with a block removed, a block added and a class
    changed, so every error set is non-empty."""
    root = tmp_path_factory.mktemp("scene")
    data = root / "data"
    result = CliRunner().invoke(main, ["synth", "--out", str(data), "--samples", str(FRAMES),
                                       "--seed", "7", "--split", "val"])  # fmt: skip
    assert result.exit_code == 0, result.output
    ds = open_dataset(data, "val", load_config("tiny-synth"), train=False, require_gt=False)
    pred_dir = root / "pred"
    (pred_dir / "dense").mkdir(parents=True)
    truth = []
    for i in range(FRAMES):
        sample = ds[i]
        gt = sample["occupancy"].numpy()
        pred = np.where(gt == 255, 0, gt).astype(np.uint8)
        occupied = np.argwhere((gt != 0) & (gt != 255))
        x, y, _ = occupied[len(occupied) // 2]
        pred[x - 2 : x + 2, y - 2 : y + 2, :] = 0  # false negatives
        pred[10:13, 10:13, 10:12] = 4  # false positives (or wrong class where occupied)
        changed = occupied[:: max(1, len(occupied) // 50)]
        pred[tuple(changed.T)] = np.where(pred[tuple(changed.T)] == 5, 6, 5)  # wrong class
        np.save(pred_dir / "dense" / f"{sample['meta']['token']}.npy", pred)
        truth.append({
            "gt": gt, "pred": pred, "projection": sample["projection"].numpy(),
            "cam_to_lidar": sample["cam_to_lidar"].numpy(), "cameras": sample["meta"]["cameras"],
        })  # fmt: skip
    return data, pred_dir, truth


def _centres(mask: np.ndarray, voxel_size: float, pc_range: list[float]) -> np.ndarray:
    return np.asarray(pc_range[:3]) + (np.argwhere(mask) + 0.5) * voxel_size


def _sorted(points: np.ndarray) -> np.ndarray:
    return points[np.lexsort(points.T[::-1])]


def test_the_recording_reads_back_as_the_scene(scene, tmp_path: Path) -> None:
    data, pred_dir, truth = scene
    out = tmp_path / "scene.rrd"
    result = CliRunner().invoke(main, ["viz", "rerun", "--data", str(data), "--pred",
                                       str(pred_dir), "--out", str(out)])  # fmt: skip
    assert result.exit_code == 0, result.output
    assert f"{FRAMES} frame(s)" in result.output and "MB per frame" in result.output
    cfg = load_config("tiny-synth")
    vs, rng = cfg.grid.occ_voxel_size, list(cfg.grid.pc_range)
    with rr.server.Server(datasets={"scene": [str(out)]}) as server:
        client = server.client()  # the reader's context lives as long as its client
        table = client.get_dataset("scene").reader(index="frame").to_arrow_table()
    assert table.column("frame").to_pylist() == list(range(FRAMES))
    index = json.loads((data / "index_val.json").read_text())
    names = set(table.column_names)
    for entity in ("/world/gt:Boxes3D:centers", "/world/prediction:Boxes3D:centers",
                   "/world/lidar:Points3D:positions", "/metrics/miou:Scalars:scalars",
                   "/world:AnnotationContext:context"):  # fmt: skip
        assert entity in names, entity

    def column(name: str, frame: int) -> np.ndarray:
        return np.asarray(table.column(name)[frame].as_py(), dtype=np.float64)

    for f, t in enumerate(truth):
        gt, pred = t["gt"], t["pred"]
        occupied = (gt != 0) & (gt != 255)
        got = column("/world/gt:Boxes3D:centers", f)
        np.testing.assert_allclose(_sorted(got), _sorted(_centres(occupied, vs, rng)), atol=1e-4)
        ids = np.asarray(table.column("/world/gt:Boxes3D:class_ids")[f].as_py())
        assert np.array_equal(np.sort(ids), np.sort(gt[occupied]))
        known = gt != 255
        expected = {
            "false_positive": known & (gt == 0) & (pred != 0),
            "false_negative": known & (gt != 0) & (pred == 0),
            "wrong_class": known & (gt != 0) & (pred != 0) & (gt != pred),
        }
        for kind, mask in expected.items():
            assert mask.any(), kind
            got = column(f"/world/errors/{kind}:Boxes3D:centers", f)
            np.testing.assert_allclose(_sorted(got), _sorted(_centres(mask, vs, rng)), atol=1e-4)
        info = index["samples"][f]
        for c, name in enumerate(t["cameras"]):
            path = f"/world/cameras/{name}"
            # Against the index file itself: the pose as written, and the camera matrix
            # as written times an axis-aligned image resize (the model's input size).
            written = info["cameras"][name]
            logged_pose = np.eye(4)
            logged_pose[:3, :3] = column(f"{path}:Transform3D:mat3x3", f).reshape(3, 3).T
            logged_pose[:3, 3] = column(f"{path}:Transform3D:translation", f).reshape(3)
            np.testing.assert_allclose(logged_pose, np.asarray(written["cam_to_lidar"]), atol=1e-5)
            logged_k = column(f"{path}:Pinhole:image_from_camera", f).reshape(3, 3).T
            resize = logged_k @ np.linalg.inv(np.asarray(written["intrinsics"]))
            np.testing.assert_allclose(resize[[0, 1, 2, 2], [1, 0, 0, 1]], 0, atol=1e-6)
            assert resize[0, 0] > 0 and resize[1, 1] > 0 and abs(resize[2, 2] - 1) < 1e-6
            k = column(f"{path}:Pinhole:image_from_camera", f).reshape(3, 3).T  # column-major
            np.testing.assert_allclose(k, t["projection"][c], rtol=1e-5)
            rotation = column(f"{path}:Transform3D:mat3x3", f).reshape(3, 3).T
            np.testing.assert_allclose(rotation, t["cam_to_lidar"][c][:3, :3], atol=1e-5)
            translation = column(f"{path}:Transform3D:translation", f).reshape(3)
            np.testing.assert_allclose(translation, t["cam_to_lidar"][c][:3, 3], atol=1e-5)
        gt_occ, pred_occ = occupied, known & (pred != 0)
        iou = (gt_occ & pred_occ).sum() / (gt_occ | pred_occ).sum()
        np.testing.assert_allclose(column("/metrics/iou:Scalars:scalars", f), [iou], rtol=1e-6)


def test_the_ply_export_parses_back_with_its_vertices_and_colours(scene, tmp_path: Path) -> None:
    data, pred_dir, truth = scene
    for mode, per_voxel in (("cubes", 8), ("points", 1)):
        out = tmp_path / mode
        result = CliRunner().invoke(main, ["viz", "export", "--format", "ply", "--mode", mode,
                                           "--data", str(data), "--pred", str(pred_dir),
                                           "--samples", "1", "--out", str(out)])  # fmt: skip
        assert result.exit_code == 0, result.output
        gt = truth[0]["gt"]
        occupied = (gt != 0) & (gt != 255)
        (path,) = out.glob("*_gt.ply")
        ply = plyfile.PlyData.read(str(path))
        vertex = ply["vertex"]
        assert vertex.count == per_voxel * int(occupied.sum())
        colours = np.stack([vertex["red"], vertex["green"], vertex["blue"]], axis=1)
        expected = np.repeat(NUSCENES_PALETTE[gt[occupied]], per_voxel, axis=0)
        assert np.array_equal(colours, expected)
        if mode == "cubes":
            faces = ply["face"]["vertex_indices"]
            assert len(faces) == 6 * int(occupied.sum())
            assert all(len(f) == 4 for f in faces[:12])
            xyz = np.stack([vertex["x"], vertex["y"], vertex["z"]], axis=1).reshape(-1, 8, 3)
            cfg = load_config("tiny-synth")
            centres = _centres(occupied, cfg.grid.occ_voxel_size, list(cfg.grid.pc_range))
            np.testing.assert_allclose(xyz.mean(axis=1), centres, atol=1e-4)
        assert {p.name.rsplit("_", 1)[1] for p in out.glob("*.ply")} == {
            "gt.ply",
            "prediction.ply",
            "errors.ply",
        }


def test_the_errors_of_a_hand_made_volume() -> None:
    gt = np.array([[[0, 1, 2, 255, 0]]], np.uint8)
    pred = np.array([[[3, 0, 1, 4, 0]]], np.uint8)
    e = VoxelErrors.of(gt, pred)
    assert e.false_positive.ravel().tolist() == [True, False, False, False, False]
    assert e.false_negative.ravel().tolist() == [False, True, False, False, False]
    assert e.wrong_class.ravel().tolist() == [False, False, True, False, False]


def test_a_camera_sees_the_voxel_in_front_of_it() -> None:
    """A camera at the origin looking along +x (camera z = LiDAR x), one voxel of class 7
    straight ahead: the centre pixel sees 7, a corner pixel nothing."""
    grid = VoxelGrid(1.0, (-8.0, -8.0, -8.0, 8.0, 8.0, 8.0))
    labels = np.zeros((16, 16, 16), np.uint8)
    labels[12, 8, 8] = 7  # x in [4, 5), y in [0, 1), z in [0, 1)
    cam_to_lidar = np.eye(4)
    cam_to_lidar[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]  # x right, y down, z forward
    image = np.zeros((9, 9, 3), np.uint8)
    k = np.array([[10.0, 0, 4], [0, 10.0, 4], [0, 0, 1]])
    seen = CameraView("front", image, k, cam_to_lidar).first_labels(labels, grid)
    # Pixel (4, 4) looks along +x through y = z = 0: the voxel's corner edge; the pixel
    # left-up of it (u 3, v 3) looks at y, z > 0, inside the voxel.
    assert seen[3, 3] == 7
    assert seen[0, 8] == 0 and seen.shape == (9, 9)


def test_a_missing_prediction_file_is_one_line_naming_it(scene, tmp_path: Path) -> None:
    data, _, _ = scene
    empty = tmp_path / "empty"
    empty.mkdir()
    result = CliRunner().invoke(main, ["viz", "rerun", "--data", str(data), "--pred", str(empty),
                                       "--out", str(tmp_path / "x.rrd")])  # fmt: skip
    assert result.exit_code != 0
    assert "dense/" in result.output and "Traceback" not in result.output
    assert not (tmp_path / "x.rrd").exists()


def test_bad_viewer_arguments_are_one_line(scene, tmp_path: Path) -> None:
    data = scene[0]
    base = ["viz", "rerun", "--data", str(data), "--out", str(tmp_path / "x.rrd")]
    result = CliRunner().invoke(main, [*base, "--scene", "no-such-scene"])
    assert result.exit_code == 2 and "--scene: no scene 'no-such-scene'" in result.output
    result = CliRunner().invoke(main, [*base, "--layers", "gate,colour"])
    assert result.exit_code == 2 and "unknown layer 'colour'" in result.output
    result = CliRunner().invoke(main, ["viz", "rerun", "--data", str(data)])
    assert result.exit_code == 2 and "--out / --serve" in result.output
    assert not (tmp_path / "x.rrd").exists()


def test_a_checkpoint_s_recording_holds_what_predict_writes(scene, tmp_path: Path) -> None:
    """--ckpt predicts on the fly: its predicted boxes are the voxels `coocc predict` writes
    with the same checkpoint, each camera's prediction layer holds only predicted classes,
    and the depth layer is the rendering head's."""
    from tests.test_output_paths import write_checkpoint
    from tests.test_training import FAST

    data = scene[0]
    ckpt = write_checkpoint(tmp_path / "last.pt")
    out = tmp_path / "model.rrd"
    args = ["--samples", "1", "--layers", "gate,depth", "--out", str(out)]
    run = CliRunner().invoke(
        main, ["viz", "rerun", "--data", str(data), "--ckpt", str(ckpt), *args]
    )
    assert run.exit_code == 0, run.output
    written = CliRunner().invoke(main, ["predict", "--ckpt", str(ckpt), "--data", str(data),
                                        "--out", str(tmp_path / "pred")])  # fmt: skip
    assert written.exit_code == 0, written.output
    (first,) = sorted((tmp_path / "pred" / "dense").glob("*.npy"))[:1]
    pred = np.load(first)
    with rr.server.Server(datasets={"model": [str(out)]}) as server:
        client = server.client()
        table = client.get_dataset("model").reader(index="frame").to_arrow_table()
    boxes = np.asarray(table.column("/world/prediction:Boxes3D:centers")[0].as_py())
    assert len(boxes) == int((pred != 0).sum())
    ids = set(table.column("/world/prediction:Boxes3D:class_ids")[0].as_py())
    cameras = [
        c.split(":")[0]
        for c in table.column_names
        if c.endswith("/prediction:SegmentationImage:buffer")
    ]
    assert len(cameras) == 6
    for name in table.column_names:
        if name.endswith("/prediction:SegmentationImage:buffer"):
            seen = set(np.unique(np.asarray(table.column(name)[0].as_py()[0])).tolist())
            assert seen <= ids | {0}, name
    assert any(c.endswith("/rendered_depth:DepthImage:buffer") for c in table.column_names)
    # The gate: one point per gated LiDAR voxel, at a fused-grid voxel centre.
    from coocc.config import load_config as config_of

    cfg = config_of("tiny-synth", FAST)
    gate = np.asarray(table.column("/world/gate:Points3D:positions")[0].as_py())
    assert len(gate) > 0
    cells = (gate - np.asarray(cfg.grid.pc_range[:3])) / cfg.fused_voxel_size - 0.5
    np.testing.assert_allclose(cells, np.round(cells), atol=1e-3)
    zero = table.column("/metrics/gate_zero:Scalars:scalars")[0].as_py()[0]
    assert 0.0 <= zero <= 1.0


def test_the_video_has_a_picture_per_frame(scene, tmp_path: Path) -> None:
    import imageio_ffmpeg
    from PIL import Image

    data, pred_dir, _ = scene
    for suffix in (".mp4", ".gif"):
        out = tmp_path / f"scene{suffix}"
        result = CliRunner().invoke(main, ["viz", "video", "--data", str(data), "--pred",
                                           str(pred_dir), "--out", str(out)])  # fmt: skip
        assert result.exit_code == 0, result.output
        if suffix == ".mp4":
            reader = imageio_ffmpeg.read_frames(str(out))
            width, height = next(reader)["size"]
            reader.close()  # ends its ffmpeg process (an exhausted reader leaks the pipes)
            frames = list(range(imageio_ffmpeg.count_frames_and_secs(str(out))[0]))
            assert width % 16 == 0 and height % 16 == 0
        else:
            with Image.open(out) as gif:
                width, height = gif.size
                frames = list(range(gif.n_frames))
        assert len(frames) == FRAMES
        assert f"{FRAMES} frame(s) of {width}×{height}" in result.output
    bad = CliRunner().invoke(main, ["viz", "video", "--data", str(data), "--out",
                                    str(tmp_path / "scene.avi")])  # fmt: skip
    assert bad.exit_code == 2 and "choose a .mp4 or .gif file" in bad.output


def test_the_picture_marks_each_error_and_names_each_class() -> None:
    """One column per error kind, seen from above: each BEV error pixel has its kind's
    colour; the legend shows every class's swatch in the palette's colour."""
    from coocc.frame_pictures import PANEL, error_bev, frame_picture, masked_prediction
    from coocc.labels import NUSCENES_CLASSES
    from coocc.scene_frames import ERROR_COLOURS, SceneFrame

    gt = np.zeros((4, 4, 2), np.uint8)
    pred = np.zeros_like(gt)
    pred[0, 0, 0] = 3  # false positive
    gt[1, 1, 0] = 4  # false negative
    gt[2, 2, 0], pred[2, 2, 0] = 4, 5  # wrong class
    gt[3, 3, :] = 255
    pred[3, 3, 0] = 6  # unobserved: not an error, and masked out of the picture
    grid = VoxelGrid(1.0, (0.0, 0.0, 0.0, 4.0, 4.0, 2.0))
    frame = SceneFrame("f", grid, NUSCENES_CLASSES, NUSCENES_PALETTE, np.zeros((0, 5), np.float32),
                       (), gt, pred)  # fmt: skip
    errors = error_bev(frame)
    assert errors is not None
    # bev() flips both axes: voxel (x, y) is pixel (3 − x, 3 − y).
    for (x, y), kind in zip([(0, 0), (1, 1), (2, 2)], ERROR_COLOURS, strict=True):
        assert tuple(errors[3 - x, 3 - y]) == ERROR_COLOURS[kind]
    assert tuple(errors[0, 0]) == (30, 30, 30)  # voxel (3, 3): ignored, no error
    shown = masked_prediction(frame)
    assert shown is not None and shown[3, 3, 0] == 255 and shown[0, 0, 0] == 3
    picture = np.asarray(frame_picture(frame))
    assert picture.shape[0] == PANEL and picture.shape[1] == 3 * PANEL + 170
    swatch = picture[4 + 2, 3 * PANEL + 4 + 2]  # the first legend entry: barrier
    assert tuple(swatch) == tuple(NUSCENES_PALETTE[1])


def test_every_viewer_reads_a_dataset_root_and_a_split(scene, tmp_path: Path) -> None:
    """One meaning for --data: the dataset root, as everywhere; an index file or a missing
    split says so in one line."""
    data = scene[0]
    out = str(tmp_path / "pictures")
    ok = CliRunner().invoke(main, ["viz", "sample", "--data", str(data), "--split", "val",
                                   "--count", "1", "--out", out])  # fmt: skip
    assert ok.exit_code == 0, ok.output
    assert len(list((tmp_path / "pictures").glob("*.png"))) == 1
    file = CliRunner().invoke(main, ["viz", "sample", "--data", str(data / "index_val.json"),
                                     "--out", out])  # fmt: skip
    assert file.exit_code == 2 and "is a file; give the dataset root" in file.output
    missing = CliRunner().invoke(main, ["viz", "sample", "--data", str(data), "--split", "test",
                                        "--out", out])  # fmt: skip
    assert missing.exit_code == 2 and "the splits there: index_val.json" in missing.output


def test_a_prediction_file_with_a_label_beyond_the_classes_is_one_line(scene, tmp_path) -> None:
    data, pred_dir, _ = scene
    bad = tmp_path / "bad"
    (bad / "dense").mkdir(parents=True)
    for f in (pred_dir / "dense").glob("*.npy"):
        labels = np.load(f)
        labels[0, 0, 0] = 99
        np.save(bad / "dense" / f.name, labels)
    res = CliRunner().invoke(main, ["viz", "rerun", "--data", str(data), "--pred", str(bad),
                                    "--out", str(tmp_path / "x.rrd")])  # fmt: skip
    assert res.exit_code == 1 and "label 99 outside 0..16" in res.output
    assert "Traceback" not in res.output and not (tmp_path / "x.rrd").exists()
    layers = CliRunner().invoke(main, ["viz", "rerun", "--data", str(data), "--pred",
                                       str(pred_dir), "--layers", "gate", "--out",
                                       str(tmp_path / "x.rrd")])  # fmt: skip
    assert layers.exit_code == 2 and "give --ckpt" in layers.output
