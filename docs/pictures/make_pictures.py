"""The README's pictures of coocc's scene outputs, each drawn from the output file itself.

    .venv/bin/python docs/pictures/make_pictures.py --ckpt RUN/last.pt --data DATA [--split val]

writes, beside this script:

- ``prediction.png``: ``coocc viz prediction``'s picture of the first sample;
- ``video_frame.png``: the first frame of ``coocc viz video``'s GIF, read back with Pillow;
- ``ply.png``: ``coocc viz export --format ply --mode points``'s prediction file, parsed
  back with plyfile and drawn from above and from the side;
- ``recording.png``: ``coocc viz rerun``'s recording, read back with Rerun's dataframe API:
  the predicted boxes and the error boxes from above, the cameras at their logged poses.
  (Rerun's own viewer, in headless Chromium with software rendering, did not finish
  loading such a 0.2 m frame in 150 s here: docs/results/viewer.md.)
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from click.testing import CliRunner
from PIL import Image

from coocc.cli import main

HERE = Path(__file__).parent


def _run(*args: str) -> None:
    result = CliRunner().invoke(main, list(args))
    if result.exit_code != 0:
        raise SystemExit(f"coocc {' '.join(args)}: {result.output}")


def _save(image: Image.Image, path: Path) -> None:
    """256 adaptive colours: a tenth of the bytes, no visible change for these pictures."""
    image.convert("RGB").quantize(256).save(path, optimize=True)


def main_(ckpt: Path, data: Path, split: str) -> None:
    import plyfile
    import rerun as rr

    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        source = ["--data", str(data), "--split", split]
        _run("viz", "prediction", "--ckpt", str(ckpt), *source, "--count", "1",
             "--out", str(work / "png"))  # fmt: skip
        (png,) = sorted((work / "png").glob("*.png"))[:1]
        _save(Image.open(png), HERE / "prediction.png")
        _run("predict", "--ckpt", str(ckpt), *source, "--out", str(work / "pred"))
        from_files = ["--pred", str(work / "pred"), *source, "--samples", "3"]
        _run("viz", "video", *from_files, "--out", str(work / "scene.gif"))
        with Image.open(work / "scene.gif") as gif:
            gif.seek(0)
            _save(gif.convert("RGB"), HERE / "video_frame.png")
        _run("viz", "export", "--format", "ply", "--mode", "points", *from_files,
             "--out", str(work / "ply"))  # fmt: skip
        (ply_path,) = sorted((work / "ply").glob("*_prediction.ply"))[:1]
        vertex = plyfile.PlyData.read(str(ply_path))["vertex"]
        xyz = np.stack([vertex["x"], vertex["y"], vertex["z"]], axis=1)
        rgb = np.stack([vertex["red"], vertex["green"], vertex["blue"]], axis=1) / 255
        fig, axes = plt.subplots(1, 2, figsize=(12, 5))
        axes[0].scatter(xyz[:, 1], xyz[:, 0], c=rgb, s=0.3, marker="s")
        axes[0].set(xlabel="y (m)", ylabel="x (m)", title=f"{ply_path.name}: from above")
        axes[0].invert_xaxis()
        axes[0].set_aspect("equal")
        side = np.abs(xyz[:, 1]) < 4
        axes[1].scatter(xyz[side, 0], xyz[side, 2], c=rgb[side], s=1, marker="s")
        axes[1].set(xlabel="x (m)", ylabel="z (m)", title="the |y| < 4 m slice, from the side")
        fig.tight_layout()
        fig.savefig(HERE / "ply.png", dpi=90)
        plt.close(fig)
        _run("viz", "rerun", *from_files, "--out", str(work / "scene.rrd"))
        with rr.server.Server(datasets={"scene": [str(work / "scene.rrd")]}) as server:
            client = server.client()
            table = client.get_dataset("scene").reader(index="frame").to_arrow_table()
        fig, ax = plt.subplots(figsize=(7, 7))
        boxes = np.asarray(table.column("/world/prediction:Boxes3D:centers")[0].as_py())
        ax.scatter(
            boxes[:, 1], boxes[:, 0], s=2, c="0.75", marker="s", linewidths=0, label="prediction"
        )
        for kind, colour in (("false_positive", "tab:red"), ("false_negative", "tab:blue"),
                             ("wrong_class", "tab:orange")):  # fmt: skip
            centres = np.asarray(table.column(f"/world/errors/{kind}:Boxes3D:centers")[0].as_py())
            if len(centres):
                ax.scatter(centres[:, 1], centres[:, 0], s=2, c=colour, marker="s", linewidths=0,
                           label=kind.replace("_", " "))  # fmt: skip
        for name in table.column_names:
            if name.endswith(":Transform3D:translation"):
                t = np.asarray(table.column(name)[0].as_py()).reshape(3)
                mat = name.replace(":translation", ":mat3x3")
                forward = np.asarray(table.column(mat)[0].as_py()).reshape(3, 3).T[:, 2]
                tip = t + 8 * forward  # each camera's optical axis, 8 m long
                ax.annotate("", (tip[1], tip[0]), (t[1], t[0]),
                            arrowprops={"arrowstyle": "->", "color": "k"})  # fmt: skip
                label = name.split("/")[3].split(":")[0].removeprefix("CAM_").lower()
                ax.annotate(label, (tip[1], tip[0]), fontsize=7)
        ax.invert_xaxis()
        ax.set_aspect("equal")
        ax.set(
            xlabel="y (m)", ylabel="x (m)", title="scene.rrd, frame 0, read back: boxes and cameras"
        )
        ax.legend(markerscale=4, fontsize=8, loc="upper right")
        fig.tight_layout()
        fig.savefig(HERE / "recording.png", dpi=90)
        plt.close(fig)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--ckpt", type=Path, required=True)
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--split", default="val")
    args = parser.parse_args()
    main_(args.ckpt, args.data, args.split)
