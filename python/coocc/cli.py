"""The ``coocc`` command."""

from __future__ import annotations

import time
from pathlib import Path

import click
from rich.console import Console
from rich.progress import Progress

console = Console()


@click.group()
@click.version_option(package_name="coocc")
def main() -> None:
    """coocc: multi-modal (LiDAR + camera) 3D semantic occupancy prediction."""


@main.command()
@click.option(
    "--preset",
    type=click.Choice(["nusc-tiny", "kitti"]),
    default="nusc-tiny",
    show_default=True,
    help="Sensor rig, grids and output layout.",
)
@click.option(
    "--out",
    type=click.Path(file_okay=False, path_type=Path),
    required=True,
    help="Dataset root to write.",
)
@click.option("--samples", type=click.IntRange(1), default=8, show_default=True)
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the first sample.")
@click.option("--split", default="train", show_default=True, help="Split name (nuScenes index).")
@click.option("--sweeps", type=click.IntRange(1), default=None, help="LiDAR sweeps per sample.")
@click.option(
    "--miscalib-rot",
    type=click.FloatRange(0),
    default=0.0,
    show_default=True,
    help="Std (degrees) of the rotation error of the written camera calibration.",
)
@click.option(
    "--miscalib-trans",
    type=click.FloatRange(0),
    default=0.0,
    show_default=True,
    help="Std (cm) of the translation error of the written camera calibration.",
)
def synth(
    preset: str,
    out: Path,
    samples: int,
    seed: int,
    split: str,
    sweeps: int | None,
    miscalib_rot: float,
    miscalib_trans: float,
) -> None:
    """Generate a synthetic multi-sensor dataset in the nuScenes or SemanticKITTI layout."""
    from coocc.synth.presets import LAYOUTS
    from coocc.synth.presets import preset as make_preset
    from coocc.synth.sample import make_sample
    from coocc.synth.writers import write_kitti, write_nuscenes

    overrides: dict[str, object] = {
        "miscalib_rot_deg": miscalib_rot,
        "miscalib_trans_cm": miscalib_trans,
    }
    if sweeps is not None:
        overrides["sweeps"] = sweeps
    cfg = make_preset(preset, **overrides)
    made = []
    start = time.perf_counter()
    with Progress(console=console, transient=True) as progress:
        task = progress.add_task("rendering", total=samples)
        for i in range(samples):
            made.append(make_sample(seed + i, cfg))
            progress.advance(task)
    if LAYOUTS[preset] == "nuscenes":
        where = write_nuscenes(out, made, split=split)
    else:
        where = write_kitti(out, made)
    elapsed = time.perf_counter() - start
    console.print(
        f"wrote {samples} samples to {where} in {elapsed:.1f} s "
        f"({elapsed / samples:.2f} s per sample)"
    )


@main.group()
def data() -> None:
    """Dataset tools."""


@data.command("nuscenes-index")
@click.option(
    "--dataroot",
    type=click.Path(exists=True, file_okay=False, path_type=Path),
    help="nuScenes root (holding the version folder of tables).",
)
@click.option(
    "--version",
    "version",
    default="v1.0-trainval",
    show_default=True,
    type=click.Choice(["v1.0-trainval", "v1.0-mini", "v1.0-test"]),
)
@click.option(
    "--gt-layout",
    type=click.Choice(["surroundocc", "nuscenes-occupancy"]),
    default="surroundocc",
    show_default=True,
)
@click.option(
    "--occ-root", default="gts", show_default=True, help="GT folder, relative to the dataroot."
)
@click.option(
    "--scenes-file",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    help="Scene names of the split, one per line (default: every scene).",
)
@click.option("--split", default="all", show_default=True, help="Split name to record.")
@click.option("--sweeps", type=click.IntRange(1), default=10, show_default=True)
@click.option(
    "--from-infos-pickle",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    help="Convert the field's infos .pkl instead of reading the tables.",
)
@click.option(
    "--allow-pickle",
    is_flag=True,
    help="Required with --from-infos-pickle: unpickling runs code from the file.",
)
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), required=True)
def nuscenes_index(
    dataroot: Path | None,
    version: str,
    gt_layout: str,
    occ_root: str,
    scenes_file: Path | None,
    split: str,
    sweeps: int,
    from_infos_pickle: Path | None,
    allow_pickle: bool,
    out: Path,
) -> None:
    """Build coocc's JSON sample index (versioned, safe) for a nuScenes-layout dataset."""
    from coocc.data.formats.nuscenes_index import save_index
    from coocc.data.nuscenes_tables import build_index, index_from_infos_pickle

    if from_infos_pickle is not None:
        if not allow_pickle:
            raise click.UsageError(
                "--from-infos-pickle needs --allow-pickle (unpickling runs code)"
            )
        index = index_from_infos_pickle(
            from_infos_pickle, allow_pickle=True, gt_layout=gt_layout, split=split
        )
    else:
        if dataroot is None:
            raise click.UsageError("--dataroot is required (or --from-infos-pickle)")
        scenes = None
        if scenes_file is not None:
            scenes = [ln.strip() for ln in scenes_file.read_text().splitlines() if ln.strip()]
        elif split != "all":
            scenes = official_split(split)
        index = build_index(
            dataroot,
            version,
            gt_layout=gt_layout,
            occ_root=occ_root,
            scenes=scenes,
            split=split,
            sweeps=sweeps,
        )
    save_index(out, index)
    console.print(f"wrote {len(index.samples)} samples to {out}")


@main.group()
def viz() -> None:
    """Pictures of samples and predictions."""


@viz.command("sample")
@click.option(
    "--data",
    type=click.Path(exists=True, path_type=Path),
    required=True,
    help="A nuScenes-layout index (index_*.json) or a SemanticKITTI root.",
)
@click.option("--sequence", default="00", show_default=True, help="SemanticKITTI sequence.")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True)
@click.option("--count", type=click.IntRange(1), default=4, show_default=True)
def viz_sample(data: Path, sequence: str, out: Path, count: int) -> None:
    """One PNG per sample: cameras with projected LiDAR depth, BEV and 3D view of the GT."""
    from coocc.data.datasets import NuScenesOccupancy, SemanticKittiSSC
    from coocc.data.formats import semantickitti as kitti
    from coocc.data.labels import KITTI_PALETTE, NUSCENES_PALETTE
    from coocc.viz import sample_figure

    ds: NuScenesOccupancy | SemanticKittiSSC
    if data.is_file():
        nusc = NuScenesOccupancy(data, sweeps=1)
        ds = nusc
        vs, rng, palette = nusc.layout.voxel_size, nusc.layout.pc_range, NUSCENES_PALETTE
    else:
        ds = SemanticKittiSSC(data, [sequence])
        vs, rng, palette = kitti.VOXEL_SIZE, kitti.PC_RANGE, KITTI_PALETTE
    out.mkdir(parents=True, exist_ok=True)
    for i in range(min(count, len(ds))):
        sample = ds[i]
        name = sample["meta"].get("token") or sample["meta"].get("frame")
        path = out / f"{name}.png"
        sample_figure(sample, vs, rng, palette).save(path)
        console.print(f"wrote {path}")


def official_split(name: str) -> list[str]:
    """Scene names of an official nuScenes split, from nuscenes-devkit's lists.

    The devkit pins numpy < 2, so it is not a dependency: install it beside coocc with
    ``pip install --no-deps nuscenes-devkit`` (only its split lists are used), or pass the
    scene names with --scenes-file.
    """
    try:
        from nuscenes.utils.splits import create_splits_scenes
    except ImportError:
        raise click.UsageError(
            f"--split {name} needs nuscenes-devkit's split lists "
            "(pip install --no-deps nuscenes-devkit) or --scenes-file"
        ) from None
    splits = create_splits_scenes()
    if name not in splits:
        raise click.UsageError(f"--split: unknown split {name!r}; choose from {sorted(splits)}")
    return list(splits[name])
