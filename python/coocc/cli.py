"""The ``coocc`` command."""

from __future__ import annotations

import json
import os
import signal
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click
from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from coocc.atomic import check_writable, write_text_atomic
from coocc.data.errors import error_line
from coocc.experiments import TABLE_NAMES
from coocc.preset_names import PRESET_NAMES

console = Console()

if TYPE_CHECKING:
    from coocc.evaluation import Scores
    from coocc.experiments.runner import Plan
    from coocc.scene_frames import SceneFrame
    from coocc.synth.sample import SynthSample


def miscalib_options(what: str) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """--miscalib-rot / --miscalib-trans: Gaussian calibration errors, in degrees and cm."""

    def apply(f: Callable[..., Any]) -> Callable[..., Any]:
        # Bounds far beyond any calibration error (and NaN, which no range holds, refused).
        for name, unit, top in (("--miscalib-trans", "cm", 1000.0),
                                ("--miscalib-rot", "degrees", 90.0)):  # fmt: skip
            kind = "rotation" if unit == "degrees" else "translation"
            f = click.option(
                name, type=_FiniteRange(0.0, top), default=0.0, show_default=True,
                help=f"Std ({unit}) of a {kind} error of {what}, per camera.",
            )(f)  # fmt: skip
        return f

    return apply


class _FiniteRange(click.FloatRange):
    """A float in [min, max]; NaN, which compares false with both ends, is refused too."""

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> Any:
        out = super().convert(value, param, ctx)
        if out != out:
            self.fail(
                f"{value!r} is not a number in the range {self._describe_range()}.", param, ctx
            )
        return out


class _Group(click.Group):
    """Turns coocc's own errors (bad config, data, checkpoint, device) and the file
    system's (full disk, no permission, a file where a folder should be) into a one-line
    message and exit status 1 instead of a traceback; ``--debug`` shows the traceback."""

    def invoke(self, ctx: click.Context) -> object:
        try:
            return super().invoke(ctx)
        except Exception as e:
            if ctx.params.get("debug"):
                raise
            if isinstance(e, _user_error_types()):
                raise click.ClickException(one_line(error_line(e))) from None
            if isinstance(e, OSError):
                raise click.ClickException(one_line(os_error_line(e))) from None
            raise


# The errors that report a user's mistake or a bad file, by module: a module that was never
# imported raised none of them, so a command that needs no torch never imports it here.
_USER_ERRORS = (
    ("coocc.audit", "AuditError"),
    ("coocc.authors_checkpoint", "ConversionError"),
    ("coocc.config", "ConfigError"),
    ("coocc.data.errors", "DataFormatError"),
    ("coocc.distributed", "DeviceError"),
    ("coocc.training.checkpoint", "CheckpointError"),
    ("coocc.training.trainer", "TrainingStoppedError"),
)


def _user_error_types() -> tuple[type[BaseException], ...]:
    found = (getattr(sys.modules.get(m), name, None) for m, name in _USER_ERRORS)
    return tuple(t for t in found if isinstance(t, type))


def one_line(text: str) -> str:
    """``text`` on one line: a file's name or value may hold line breaks."""
    return text.replace("\r", "\\r").replace("\n", "\\n")


def os_error_line(e: OSError) -> str:
    """``PATH: reason`` for a file-system error (torch's and numpy's wrap the errno)."""
    import errno

    path = e.filename if e.filename is not None else "output"
    reason = e.strerror or str(e).splitlines()[0]
    if e.errno == errno.ENOSPC or "No space left" in str(e):
        reason = "no space left on the device"
    return f"{path}: {reason}"


@click.group(cls=_Group)
@click.version_option(package_name="coocc")
@click.option("--debug", is_flag=True, help="Show the Python traceback of an error.")
def main(debug: bool) -> None:
    """coocc: multi-modal (LiDAR + camera) 3D semantic occupancy prediction."""


def entry() -> None:
    """The ``coocc`` command: :func:`main` in a process with coocc's malloc tunables
    (:mod:`coocc.runtime`; re-executed once, before torch is imported)."""
    from coocc.runtime import reexec_with_tuned_malloc

    reexec_with_tuned_malloc()
    main()


@main.group(cls=_Group, invoke_without_command=True)
@click.option(
    "--preset",
    type=click.Choice(
        ["nusc-tiny", "nusc-full", "occ3d-tiny", "openocc-tiny", "kitti", "nusc-sim"]
    ),
    default="nusc-tiny",
    show_default=True,
    help="Sensor rig, grids and output layout (nusc-full: nusc-tiny at nuScenes' real "
    "sizes, six 1600×900 cameras and 10 sweeps; occ3d-tiny: Occ3D-nuScenes GT with masks; "
    "openocc-tiny: nuScenes-Occupancy's 0.2 m GT; nusc-sim: the test bed, with per-point "
    "panoptic labels, per-pixel classes and masks).",
)
@click.option(
    "--out",
    type=click.Path(file_okay=False, path_type=Path),
    help="Dataset root to write (required unless a subcommand is given).",
)
@click.option(
    "--samples",
    type=click.IntRange(1),
    default=8,
    show_default=True,
    help="How many samples to write (scenes, each its own).",
)
@click.option(
    "--seed", type=click.IntRange(0, 2**31), default=None,
    help="Seed of the first sample (sample i: seed + i). Default: each split its own range, "
    "so a val split never repeats the training scenes (train 0, val 1000000, test "
    "2000000, any other split from its name).",
)  # fmt: skip
@click.option(
    "--split", default="train", show_default=True, callback=lambda c, p, v: _file_token(p, v),
    help="Split name (nuScenes index: index_SPLIT.json; kitti: train, val or test, written "
    "as that split's first sequence, 00, 08 or 11).",
)  # fmt: skip
@click.option("--sweeps", type=click.IntRange(1), default=None, help="LiDAR sweeps per sample.")
@click.option(
    "--image-format",
    type=click.Choice(["png", "jpg"]),
    default="png",
    show_default=True,
    help="Camera files of the nuScenes layout: lossless PNG, or JPEG at quality 90 like "
    "nuScenes' own (what a loader decodes there).",
)
@miscalib_options("the written camera calibration")
@click.option(
    "--ignore-interior",
    is_flag=True,
    help="Mark solid voxels without a free face neighbour 255 (surface-only GT, like GT "
    "built from accumulated LiDAR).",
)
@click.pass_context
def synth(
    ctx: click.Context,
    preset: str,
    out: Path | None,
    samples: int,
    seed: int | None,
    split: str,
    sweeps: int | None,
    image_format: str,
    miscalib_rot: float,
    miscalib_trans: float,
    ignore_interior: bool,
) -> None:
    """Generate a synthetic multi-sensor dataset in the nuScenes or SemanticKITTI layout
    (``coocc synth audit``: the test bed's diagnostics)."""
    if ctx.invoked_subcommand is not None:
        return
    if out is None:
        raise click.UsageError("Missing option '--out'.")
    if seed is None:
        seed = default_synth_seed(split)
    from coocc.data.formats.semantickitti import SPLITS as KITTI_SPLITS
    from coocc.synth.presets import LAYOUTS, generate
    from coocc.synth.presets import preset as make_preset

    overrides: dict[str, object] = {
        "miscalib_rot_deg": miscalib_rot,
        "miscalib_trans_cm": miscalib_trans,
    }
    if ignore_interior:  # occ3d-tiny's GT is surface-only without the flag too
        overrides["ignore_interior"] = True
    if sweeps is not None:
        overrides["sweeps"] = sweeps
    if image_format != "png" and (LAYOUTS[preset] == "kitti" or preset == "nusc-sim"):
        raise click.UsageError(
            f"--image-format: {image_format} is for the nuScenes layout without per-pixel "
            "class images (their files are PNG beside the camera's)"
        )
    if LAYOUTS[preset] == "kitti" and split not in KITTI_SPLITS:
        raise click.UsageError(
            f"--split: {split!r}; the kitti layout writes one of {sorted(KITTI_SPLITS)}"
        )
    cfg = make_preset(preset, **overrides)
    start = time.perf_counter()
    with Progress(console=console, transient=True) as progress:
        task = progress.add_task("rendering", total=samples)

        def made() -> Iterator[SynthSample]:  # one at a time: each is written, then freed
            for i in range(samples):
                yield generate(seed + i, cfg)
                progress.advance(task)

        where = _write_synth(LAYOUTS[preset], out, made(), split, image_format)
    elapsed = time.perf_counter() - start
    console.print(
        f"wrote {samples} samples to {where} in {elapsed:.1f} s "
        f"({elapsed / samples:.2f} s per sample)"
    )


SPLIT_SEEDS = {"train": 0, "val": 1_000_000, "test": 2_000_000}
SEEDS_PER_SPLIT = 1_000_000


def default_synth_seed(split: str) -> int:
    """The first seed ``coocc synth`` draws for ``split`` when none is given: a range of
    a million seeds per split, the named ones fixed and any other placed by its name."""
    if split in SPLIT_SEEDS:
        return SPLIT_SEEDS[split]
    import zlib

    return SEEDS_PER_SPLIT * (3 + zlib.crc32(split.encode()) % 2000)


@synth.command("audit")
@click.option(
    "--data",
    type=click.Path(exists=True, file_okay=False, path_type=Path),
    required=True,
    help="A set written by coocc synth --preset nusc-sim.",
)
@click.option(
    "--split",
    default="train",
    show_default=True,
    callback=lambda c, p, v: _file_token(p, v),
    help="Split to audit (index_SPLIT.json).",
)
@click.option("--json", "json_path", type=click.Path(dir_okay=False, path_type=Path),
              help="Also write the diagnostics here.")  # fmt: skip
def synth_audit(data: Path, split: str, json_path: Path | None) -> None:
    """Measure the test bed's diagnostics on a generated set, each beside its target."""
    import json

    from coocc.atomic import replace_atomic
    from coocc.audit import as_json, audit

    diagnostics = audit(data, split)
    table = Table(title=f"test bed audit: {data}")
    for column in ("diagnostic", "value", "target", "met"):
        table.add_column(column)
    for d in diagnostics:
        table.add_row(d.name, f"{d.value:.3f}", d.target, "yes" if d.met else "NO")
        if d.breakdown:
            parts = ", ".join(f"{key} {value:.2f}" for key, value in d.breakdown)
            table.add_row(f"  [dim]{parts}[/dim]", "", "", "")
    console.print(table)
    if json_path is not None:
        text = json.dumps(as_json(diagnostics), indent=2, allow_nan=False)
        replace_atomic(json_path, lambda f: f.write(text.encode()))


def _write_synth(
    layout: str, out: Path, made: Iterator[SynthSample], split: str, image_format: str
) -> Path:
    from coocc.data.formats.semantickitti import SPLITS as KITTI_SPLITS
    from coocc.synth.presets import OCC3D_LIDAR_IN_EGO
    from coocc.synth.writers import write_kitti, write_nuscenes

    if layout == "occ3d":
        return write_nuscenes(
            out, made, split=split, gt_layout="occ3d", lidar_in_ego=OCC3D_LIDAR_IN_EGO,
            image_format=image_format,
        )  # fmt: skip
    if layout in ("surroundocc", "nuscenes-occupancy"):
        return write_nuscenes(out, made, split=split, gt_layout=layout, image_format=image_format)
    return write_kitti(out, made, sequence=KITTI_SPLITS[split][0])


def _file_token(param: click.Parameter, value: str) -> str:
    """A value that names a file (``index_SPLIT.json``): one plain file name."""
    from coocc.data.formats.nuscenes_index import SAFE_NAME_RULE, is_safe_name

    if not is_safe_name(value):
        raise click.BadParameter(f"must be a plain name ({SAFE_NAME_RULE})", param=param)
    return value


@main.group(cls=_Group)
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
    help="nuScenes release: the tables folder under --dataroot.",
)
@click.option(
    "--gt-layout",
    type=click.Choice(["surroundocc", "nuscenes-occupancy", "occ3d"]),
    default="surroundocc",
    show_default=True,
    help="occ3d: Occ3D-nuScenes' OCC_ROOT/<scene>/<token>/labels.npz (ego frame, masks).",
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
@click.option(
    "--sweeps",
    type=click.IntRange(1),
    default=10,
    show_default=True,
    help="LiDAR sweeps per sample the index records (the key frame and the ones before it).",
)
@click.option(
    "--from-infos-pickle",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    help="Convert the field's info .pkl (mmdet3d >= 1.x data_list, or the older infos) "
    "instead of reading the tables; its paths are rewritten relative to --dataroot.",
)
@click.option(
    "--allow-pickle",
    is_flag=True,
    help="Required with --from-infos-pickle: you mean to read a pickle (it is read by a "
    "restricted unpickler: plain containers and numpy arrays only).",
)
@click.option(
    "--gt-optional",
    is_flag=True,
    help="A split without GT (nuScenes' test split): a sample whose GT file is missing "
    "gets none (predict and viz read it; train and eval name it).",
)
@click.option(
    "--out",
    type=click.Path(dir_okay=False, path_type=Path),
    required=True,
    help="The index file to write (index_SPLIT.json beside the data).",
)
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
    gt_optional: bool,
    out: Path,
) -> None:
    """Build coocc's JSON sample index (versioned, safe) for a nuScenes-layout dataset."""
    from coocc.data.formats.nuscenes_index import save_index
    from coocc.data.infos import index_from_infos
    from coocc.data.nuscenes_tables import build_index, official_split
    from coocc.data.paths import inside

    if from_infos_pickle is not None:
        if not allow_pickle:
            raise click.UsageError("--from-infos-pickle needs --allow-pickle (it reads a pickle)")
        if dataroot is None:
            raise click.UsageError("--from-infos-pickle needs --dataroot (its paths lead there)")
        if not inside(Path(os.path.realpath(out.parent)), dataroot):
            raise click.UsageError(
                "--out: the index must sit in --dataroot or a folder above it (it names "
                "files under its own folder only)"
            )
        index = index_from_infos(
            from_infos_pickle, dataroot, gt_layout=gt_layout, occ_root=occ_root, split=split,
            index_dir=out.parent, allow_pickle=True, require_gt=not gt_optional,
        )  # fmt: skip
    else:
        if dataroot is None:
            raise click.UsageError("--dataroot is required (or --from-infos-pickle)")
        scenes = None
        if scenes_file is not None:
            scenes = [ln.strip() for ln in scenes_file.read_text().splitlines() if ln.strip()]
        elif split != "all":
            try:
                scenes = official_split(split)
            except ValueError as e:
                raise click.UsageError(f"--split: {e}") from None
        index = build_index(
            dataroot,
            version,
            gt_layout=gt_layout,
            occ_root=occ_root,
            scenes=scenes,
            split=split,
            sweeps=sweeps,
            require_gt=not gt_optional,
        )
    save_index(out, index)
    console.print(f"wrote {len(index.samples)} samples to {out}")


_config = click.option(
    "--config",
    "config",
    default="tiny-synth",
    show_default=True,
    help=f"A preset ({', '.join(PRESET_NAMES)}) or a .toml/.json config file; `coocc config "
    "show NAME` prints it resolved.",
)
_overrides = click.option(
    "--set", "overrides", multiple=True, metavar="KEY=VALUE", help="Config override (repeat)."
)
_device = click.option(
    "--device",
    type=click.Choice(["auto", "cpu", "cuda"]),
    default="auto",
    show_default=True,
    help="Where the model runs: auto is CUDA when there is a GPU, else the CPU.",
)
_data = click.option(
    "--data",
    type=click.Path(path_type=Path),
    required=True,
    help="Dataset root (nuScenes index_*.json or SemanticKITTI sequences/).",
)


_ckpt_config = click.option(
    "--config",
    "config",
    default=None,
    help="Config to build the model with (default: the one saved in the checkpoint).",
)


@main.command()
@_config
@_overrides
@_data
@click.option(
    "--out",
    type=click.Path(file_okay=False, path_type=Path),
    required=True,
    help="Run folder: checkpoints, metrics.jsonl, TensorBoard events, config.json.",
)
@click.option("--resume", is_flag=True, help="Continue the run in --out from last.pt.")
@click.option(
    "--train-split",
    default="train",
    show_default=True,
    help="Split the model trains on (index_SPLIT.json).",
)
@click.option("--val-split", default="val", show_default=True, help="'' for none.")
@_device
@click.option("--no-progress", is_flag=True, help="No progress bar.")
def train(
    config: str,
    overrides: tuple[str, ...],
    data: Path,
    out: Path,
    resume: bool,
    train_split: str,
    val_split: str,
    device: str,
    no_progress: bool,
) -> None:
    """Train a model (alone, or under torchrun --nproc_per_node=N for DDP).

    Data loading: data.workers DataLoader processes; the paper presets' "auto" gives each
    GPU process the cores its share of the machine leaves beside it (at most 8) and a CPU
    run none (--set data.workers=N to choose)."""
    from coocc.config import load_config
    from coocc.data.build import data_grid_overrides
    from coocc.distributed import resolve_device, teardown
    from coocc.labels import class_names
    from coocc.training.trainer import Trainer

    resolve_device(device)  # a device error before anything is read (each rank sets its own)
    check_writable(out, directory=True)
    cfg = load_config(config, overrides)
    if config in PRESET_NAMES and not any(_sets_grid(item) for item in overrides):
        derived = data_grid_overrides(cfg, data, train_split)
        if derived:  # a preset on another layout's data: the data's grid, said in one line
            cfg = load_config(config, [*overrides, *derived])
            console.print(f"grid from {data}: --set {' --set '.join(derived)}", soft_wrap=True)
    alone = int(os.environ.get("WORLD_SIZE", "1")) == 1  # torchrun's ranks stop together
    previous = signal.signal(signal.SIGTERM, _terminated) if alone else None
    try:
        trainer = Trainer(
            cfg, data, out, resume=resume, device=device, train_split=train_split,
            val_split=val_split or None, progress=not no_progress,
        )  # fmt: skip
        scores = trainer.fit()
        if trainer.info.is_main and scores is not None:
            console.print(_scores_table(scores, class_names(cfg.grid.dataset), f"{out} (val)"))
    except TerminatedError:
        raise SystemExit(128 + signal.SIGTERM) from None  # saved; the trainer said how to resume
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
        teardown()


def _sets_grid(item: str) -> bool:
    """Whether a ``--set key=value`` chooses the grid (then it is not taken from the data)."""
    key = item.split("=", 1)[0].strip()
    return key.startswith("grid.") or key == "lidar.voxel_size"


class TerminatedError(KeyboardInterrupt):
    """SIGTERM (a job scheduler, ``kill``), handled as Ctrl-C is: the trainer saves its
    checkpoint and says how to resume."""


def _terminated(signum: int, frame: object) -> None:
    raise TerminatedError


@main.command()
@click.option(
    "--ckpt",
    type=click.Path(path_type=Path),
    required=True,
    help="Checkpoint to diagnose (last.pt or best.pt of a run).",
)
@_ckpt_config
@_data
@click.option("--split", default="val", show_default=True, help="Split to diagnose.")
@click.option(
    "--samples",
    type=click.IntRange(1),
    default=4,
    show_default=True,
    help="How many samples, from the first.",
)
@click.option(
    "--depth-topk", "topks", multiple=True, type=click.IntRange(0),
    help="Measure with the camera splatting each ray's k likeliest depth bins (repeat; 0: "
    "the whole distribution; default: the model's own setting).",
)  # fmt: skip
@click.option(
    "--json",
    "json_out",
    type=click.Path(dir_okay=False, path_type=Path),
    help="Also write the statistics here as JSON.",
)
@_device
def diagnose(
    ckpt: Path,
    config: str | None,
    data: Path,
    split: str,
    samples: int,
    topks: tuple[int, ...],
    json_out: Path | None,
    device: str,
) -> None:
    """What a model does with its inputs (coocc.experiments.diagnose): predictions where
    the LiDAR returns and where it does not; for a fused model the camera volume's
    occupancy, GSFusion's neighbour counts, the share of LiDAR voxels whose radius binds
    and the distance to their k-th camera neighbour."""
    import json

    from coocc.data.build import open_dataset
    from coocc.distributed import resolve_device
    from coocc.experiments.diagnose import DISTANCE_EDGES, model_statistics
    from coocc.predict import load_model

    if json_out is not None:
        check_writable(json_out, directory=False)
    dev = resolve_device(device)
    cfg, model = load_model(ckpt, config=config, device=dev)
    if topks and model.camera is None:
        raise click.UsageError("--depth-topk: the model has no camera branch")
    ds = open_dataset(data, split, cfg, train=False)
    settings = topks or (cfg.camera.depth_topk,)
    rows: list[dict[str, Any]] = []
    for k in settings:
        if model.camera is not None:
            model.camera.view.depth_topk = k
        rows.append({"depth_topk": k} | model_statistics(model, ds, cfg, dev, samples))
    bins = [f"≤ {e:g}" for e in DISTANCE_EDGES] + ["farther"]
    table = Table(title=f"{ckpt} on {split} ({min(samples, len(ds))} samples)")
    for column in ("depth top-k", "camera non-empty", "LiDAR non-empty", "radius binds",
                   "k-th neighbour distance (voxels): " + " / ".join(bins)):  # fmt: skip
        table.add_column(column)
    for row in rows:
        f = row.get("fusion", {})
        if "radius_binds" not in f:
            table.add_row(str(row["depth_topk"]), "—", "—", "—", "not a GSFusion model")
            continue
        table.add_row(
            str(row["depth_topk"]), f"{f['camera_nonempty']:.3f}", f"{f['lidar_nonempty']:.3f}",
            f"{f['radius_binds']:.3f}", " / ".join(f"{v:.2f}" for v in f["neighbour_distance"]),
        )  # fmt: skip
    console.print(table)
    if json_out is not None:
        write_text_atomic(json_out, json.dumps(rows, indent=2, allow_nan=False))
        console.print(f"wrote {json_out}")


@main.command("eval")
@click.option(
    "--ckpt",
    type=click.Path(path_type=Path),
    required=True,
    help="Checkpoint to score (last.pt or best.pt of a run).",
)
@_ckpt_config
@_data
@click.option("--split", default="val", show_default=True, help="Split to score.")
@click.option(
    "--json",
    "json_out",
    type=click.Path(dir_okay=False, path_type=Path),
    help="Also write every score here as JSON (the typed Scores).",
)
@miscalib_options("the calibration the model is given")
@click.option(
    "--seed", type=click.IntRange(0, 2**31), default=0, show_default=True,
    help="Seed of the noise.",
)  # fmt: skip
@click.option(
    "--baseline-split",
    default=None,
    help="Also score the trivial baseline fitted on this split's GT.",
)
@click.option(
    "--ablate",
    "ablations",
    multiple=True,
    type=click.Choice(["images", "cameras", "lidar"]),
    help="Also score with one input taken away at test time (repeat): images: zeroed (the "
    "mean image); cameras: each camera given another camera's image, calibration kept; "
    "lidar: no points.",
)
@click.option(
    "--ray-iou",
    is_flag=True,
    help="Also score RayIoU at 1, 2, 4 m (SparseOcc; nuScenes-layout data): rays from the "
    "LiDAR positions of each scene's frames, through the GT without visibility masks.",
)
@_device
def eval_cmd(
    ckpt: Path,
    config: str | None,
    data: Path,
    split: str,
    json_out: Path | None,
    miscalib_rot: float,
    miscalib_trans: float,
    seed: int,
    baseline_split: str | None,
    ablations: tuple[str, ...],
    ray_iou: bool,
    device: str,
) -> None:
    """Score a checkpoint on a split: per-class IoU, mIoU, geometry IoU, range boxes
    (Occ3D: inside mask_camera, the challenge's metric), and RayIoU with --ray-iou."""
    import json

    from coocc.data.build import open_dataset
    from coocc.distributed import resolve_device
    from coocc.evaluation import (
        Condition,
        PerturbationError,
        ablated,
        miscalibrated,
        score_baseline,
        score_model,
    )
    from coocc.labels import class_names
    from coocc.predict import load_model

    if json_out is not None:
        check_writable(json_out, directory=False)  # before the evaluation, not after

    dev = resolve_device(device)
    cfg, model = load_model(ckpt, config=config, device=dev)
    base = miscalibrated(miscalib_rot, miscalib_trans)
    # the same calibration noise in every ablated scoring, so its Δ is the ablation's alone
    conditions = {
        name: Condition(name, (*base.perturbations, *ablated(name, seed).perturbations))
        for name in dict.fromkeys(ablations)  # each once, in the order given
    }
    try:  # before any scoring
        base.check(cfg)
    except PerturbationError as e:
        raise click.ClickException(f"--miscalib-rot / --miscalib-trans: {e.reason}") from None
    for name, condition in conditions.items():
        try:
            condition.check(cfg)
        except PerturbationError as e:
            raise click.ClickException(f"--ablate {name}: {e.reason}") from None
    ds = open_dataset(data, split, cfg, train=False)
    if ray_iou and cfg.grid.dataset == "kitti":
        raise click.UsageError("--ray-iou: needs nuScenes-layout data (the scenes' poses)")
    names = class_names(cfg.grid.dataset)
    scorings = 1 + len(conditions)
    bar = Progress(
        *Progress.get_default_columns(),
        console=console,
        transient=True,
        disable=not console.is_terminal,  # an error then stays the one line it is
    )
    task = bar.add_task("scoring", total=scorings * len(ds))

    def advance() -> None:
        bar.advance(task)

    with bar:
        scores = score_model(model, ds, cfg, dev, base, seed=seed, ray_iou=ray_iou,
                             on_sample=advance)  # fmt: skip
        ablated_scores = {}
        for name, condition in conditions.items():
            bar.update(task, description=f"scoring, {name} ablated")
            try:
                ablated_scores[name] = score_model(model, ds, cfg, dev, condition, seed=seed,
                                                   on_sample=advance)  # fmt: skip
            except PerturbationError as e:  # e.g. a one-camera index under 'cameras'
                raise click.ClickException(f"--ablate {name}: {e.reason}") from None
    results: dict[str, object] = {"model": scores.to_json()}
    console.print(_scores_table(scores, names, f"{ckpt} on {split} ({len(ds)} samples)"))
    if scores.rays is not None:
        r, at = scores.rays, scores.rays.at
        console.print(
            f"mIoU {100 * scores.miou:.1f}   RayIoU {100 * r.ray_iou:.1f} ("
            + ", ".join(f"@{tau:g} m {100 * v:.1f}" for tau, v in at.items())
            + f"; depth error {r.depth_error:.2f} m over {r.rays} rays)"
        )
    if conditions:
        for name in conditions:
            console.print(_ablation_line(name, ablated_scores[name], scores))
        results["ablate"] = {name: s.to_json() for name, s in ablated_scores.items()}
    if baseline_split:
        baseline = score_baseline(data, baseline_split, split, cfg)
        results["baseline"] = baseline.to_json()
        console.print(_scores_table(baseline, names, "trivial baseline"))
        console.print(
            f"model: mIoU {100 * scores.miou:.1f} / IoU {100 * scores.geometry_iou:.1f}   "
            f"trivial baseline: mIoU {100 * baseline.miou:.1f} / "
            f"IoU {100 * baseline.geometry_iou:.1f}"
        )
    results["miscalibration"] = {"rot_deg": miscalib_rot, "trans_cm": miscalib_trans}
    if json_out is not None:
        try:
            text = json.dumps(results, indent=2, allow_nan=False)
        except ValueError:
            raise click.ClickException(
                f"{json_out}: not written: the evaluation gave a non-finite score"
            ) from None
        write_text_atomic(json_out, text)
        console.print(f"wrote {json_out}")


@main.command()
@click.argument("table", type=click.Choice(TABLE_NAMES))
@_config
@_data
@click.option(
    "--out",
    type=click.Path(file_okay=False, path_type=Path),
    required=True,
    help="Where results.json, table.md and the plots go.",
)
@click.option(
    "--runs",
    type=click.Path(file_okay=False, path_type=Path),
    default=None,
    help="The run store (default: OUT/runs); tables sharing one share their models.",
)
@click.option(
    "--seeds",
    type=click.IntRange(1),
    default=3,
    show_default=True,
    help="Seeds per row (0..N-1): each seed sets the initialisation and the sample order.",
)
@click.option("--budget-steps", type=click.IntRange(1), default=None, help="Steps per run.")
@click.option(
    "--budget-minutes", type=click.FloatRange(0, min_open=True), default=None,
    help="Training minutes per run.",
)  # fmt: skip
@_overrides
@click.option(
    "--data-miscalib",
    type=click.Path(path_type=Path),
    default=None,
    help="Training data whose written calibration is perturbed (robustness' second arm).",
)
@click.option(
    "--row", "rows", multiple=True, metavar="LABEL",
    help="Run only this row of the table (repeat); OUT then holds only these rows.",
)  # fmt: skip
@click.option(
    "--report-only", is_flag=True,
    help="Write the report from the runs the store holds; train and score nothing.",
)  # fmt: skip
@click.option(
    "--plan", is_flag=True,
    help="Print what a run would do now (each row × seed: done, to score, to resume, to "
    "train) and the training time it needs at the store's measured rate; train nothing.",
)  # fmt: skip
@click.option(
    "--reuse", multiple=True, metavar="RESULTS",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    help="A committed results.json (repeat): its finished runs with this table's key and "
    "evaluation set fill the store's absent folders instead of being trained again.",
)  # fmt: skip
@click.option(
    "--target-mde",
    type=click.FloatRange(0, min_open=True),
    default=None,
    metavar="MIOU",
    help="Add seeds to the rows of the table's headline comparisons until the smallest "
    "paired mIoU difference each could detect (80 % power, 5 %) is at most MIOU points.",
)
@click.option(
    "--max-seeds",
    type=click.IntRange(2),
    default=20,
    show_default=True,
    help="With --target-mde: the most seeds a headline row gets.",
)
@click.option("--train-split", default="train", show_default=True, help="Split the rows train on.")
@click.option(
    "--val-split",
    default="val",
    show_default=True,
    help="Split the rows are scored on (the tables report it; tune on another).",
)
@_device
def experiment(
    table: str,
    config: str,
    data: Path,
    out: Path,
    runs: Path | None,
    seeds: int,
    budget_steps: int | None,
    budget_minutes: float | None,
    overrides: tuple[str, ...],
    data_miscalib: Path | None,
    rows: tuple[str, ...],
    report_only: bool,
    plan: bool,
    reuse: tuple[Path, ...],
    target_mde: float | None,
    max_seeds: int,
    train_split: str,
    val_split: str,
    device: str,
) -> None:
    """Run one of the paper's tables: every row × seed trained and scored (finished runs
    are kept, so an interrupted experiment resumes), then OUT/results.json, OUT/table.md
    and plots."""
    import shlex

    from coocc.config import load_config
    from coocc.distributed import resolve_device

    if budget_steps is not None and budget_minutes is not None:
        raise click.UsageError("--budget-steps / --budget-minutes: give one budget, not both")
    for flag, given in (("--report-only", report_only), ("--plan", plan)):
        if given and table == "efficiency":
            raise click.UsageError(f"{flag}: efficiency keeps no runs; it measures anew")
    if plan and report_only:
        raise click.UsageError("--plan / --report-only: give one, not both")
    if reuse and (report_only or plan or table == "efficiency"):
        raise click.UsageError("--reuse: it fills a run store for training; give it to a run")
    resolve_device(device)
    check_writable(out, directory=True)
    load_config(config, overrides)  # a bad base config or --set fails before any run
    argv = ["coocc", "experiment", table, "--config", config, "--data", str(data),
            "--out", str(out)]  # fmt: skip
    argv += [] if runs is None else ["--runs", str(runs)]
    argv += ["--seeds", str(seeds)]
    argv += [] if budget_steps is None else ["--budget-steps", str(budget_steps)]
    argv += [] if budget_minutes is None else ["--budget-minutes", repr(budget_minutes)]
    argv += [] if data_miscalib is None else ["--data-miscalib", str(data_miscalib)]
    for item in overrides:
        argv += ["--set", item]
    for label in rows:
        argv += ["--row", label]
    for path in reuse:
        argv += ["--reuse", str(path)]
    if target_mde is not None:
        argv += ["--target-mde", repr(target_mde), "--max-seeds", str(max_seeds)]
    for flag, value, default in (
        ("--train-split", train_split, "train"), ("--val-split", val_split, "val"),
        ("--device", device, "auto"),
    ):  # fmt: skip
        argv += [flag, value] if value != default else []
    command = shlex.join(argv)
    if table == "efficiency":
        from coocc.experiments.efficiency import (
            efficiency_markdown,
            run_efficiency,
            trained_accuracy,
        )
        from coocc.experiments.runner import Experiment
        from coocc.experiments.tables import EFFICIENCY_PRESETS

        sources: list[tuple[str, tuple[str, ...]]] = [(p, ()) for p in EFFICIENCY_PRESETS]
        measured = run_efficiency([*sources, (config, overrides)], data, val_split, device, console)
        store = Experiment(
            base=config, data=data, out=out, runs=runs or out / "runs", seeds=seeds,
            budget_steps=budget_steps, budget_minutes=budget_minutes, sets=overrides,
            val_split=val_split,
        )  # fmt: skip
        accuracy = {
            src: trained_accuracy(store, src, sets) for src, sets in [*sources, (config, overrides)]
        }
        for row in measured:  # one row per source and precision
            row["accuracy"] = accuracy[row["config"]].as_json()
        out.mkdir(parents=True, exist_ok=True)
        payload = {"table": "efficiency", "command": command, "rows": measured}
        write_text_atomic(out / "results.json", json.dumps(payload, indent=2))
        write_text_atomic(out / "table.md", efficiency_markdown(measured, command))
        console.print(f"wrote {out / 'table.md'}")
        return
    from coocc.experiments.report import Report
    from coocc.experiments.results_file import load_results
    from coocc.experiments.runner import Experiment, TableRunner
    from coocc.experiments.tables import TABLES

    x = Experiment(
        base=config, data=data, out=out, runs=runs or out / "runs", seeds=seeds,
        budget_steps=budget_steps, budget_minutes=budget_minutes, sets=overrides,
        data_miscalib=data_miscalib, train_split=train_split, val_split=val_split,
        device=device, target_mde=target_mde, max_seeds=max(max_seeds, seeds),
    )  # fmt: skip
    try:
        chosen = TABLES[table].only(rows) if rows else TABLES[table]
    except ValueError as e:
        raise click.UsageError(f"--row: {e}") from None
    for path in reuse:  # every file checked whole before anything enters the store
        try:
            load_results(path)
        except ValueError as e:
            raise click.ClickException(f"--reuse: {one_line(str(e))}") from None
    runner = TableRunner(x, chosen, console, reuse)
    if plan:
        _print_plan(runner.plan(), table)
        return
    records, baseline = runner.collect() if report_only else runner.run()
    written = Report(x, chosen, records, baseline, command).write(out)
    if chosen.submission is not None and not report_only:
        from coocc.experiments.submission import write_submission

        submitted = write_submission(x, records, chosen.submission, resolve_device(device))
        written += [] if submitted is None else [submitted, out / "submission.json"]
    failed = [r for r in records if r.error]
    console.print(f"wrote {', '.join(str(p) for p in written)}")
    if failed and not report_only:
        raise click.ClickException(
            f"{len(failed)} of {len(records)} run(s) failed (listed in {out / 'table.md'}); "
            "run the command again to retry them"
        )


def _print_plan(plan: Plan, table: str) -> None:
    view = Table(title=f"{table}: what a run would do now")
    for name in ("row", "seed", "run", "state", "to score"):
        view.add_column(name)
    for r in plan.runs:
        state = r.state if r.state != "error" else f"error: {r.detail}"
        view.add_row(r.row, str(r.seed), r.run or "—", state, str(r.scorings) if r.scorings else "")
    console.print(view)
    for line in plan.summary():
        console.print(line, soft_wrap=True)


@main.command()
@click.option(
    "--ckpt", type=click.Path(path_type=Path), required=True, help="Checkpoint to predict with."
)
@_ckpt_config
@_data
@click.option("--split", default="val", show_default=True, help="Split to predict.")
@click.option(
    "--out",
    type=click.Path(file_okay=False, path_type=Path),
    required=True,
    help="Folder for the prediction files.",
)
@click.option(
    "--format",
    "out_format",
    type=click.Choice(["npy", "occ3d", "semantickitti"]),
    default="npy",
    show_default=True,
    help="npy: OUT/surroundocc/*.npy and OUT/dense/*.npy; occ3d: OUT/<token>.npz, Occ3D "
    "labels under the keys arr_0 and pred (what the challenge devkit and SparseOcc's "
    "scripts read); semantickitti: the SemanticKITTI SSC benchmark's submission layout, "
    "OUT/sequences/NN/predictions/NNNNNN.label.",
)
@_device
def predict(
    ckpt: Path,
    config: str | None,
    data: Path,
    split: str,
    out: Path,
    out_format: str,
    device: str,
) -> None:
    """Write predictions: OUT/surroundocc/*.npy ([x, y, z, label]) and OUT/dense/*.npy;
    with --format occ3d OUT/<token>.npz; with --format semantickitti
    OUT/sequences/NN/predictions/*.label (e.g. --split test)."""
    from coocc.data.build import open_dataset
    from coocc.data.datasets import SemanticKittiSSC
    from coocc.distributed import resolve_device
    from coocc.predict import (
        load_model,
        predictions,
        sample_name,
        write_occ3d_prediction,
        write_prediction,
        write_semantickitti_prediction,
    )

    dev = resolve_device(device)
    check_writable(out, directory=True)
    cfg, model = load_model(ckpt, config=config, device=dev)
    ds = open_dataset(data, split, cfg, train=False, require_gt=False)  # no GT needed
    if out_format == "semantickitti" and not isinstance(ds, SemanticKittiSSC):
        raise click.ClickException(
            f"--format semantickitti: {data} is a nuScenes-layout dataset, and the "
            "SemanticKITTI submission layout holds SemanticKITTI frames only (use --format npy)"
        )
    if out_format == "occ3d" and cfg.grid.dataset != "occ3d":
        raise click.ClickException(
            f"--format occ3d: the model predicts a {cfg.grid.dataset} grid "
            f"{cfg.grid.occ_shape}, not Occ3D-nuScenes' (use --format npy)"
        )
    with Progress(console=console, transient=True) as progress:
        task = progress.add_task("predicting", total=len(ds))
        for sample, _, result in predictions(model, ds, dev):
            labels = result["labels"].numpy()
            if out_format == "semantickitti":
                write_semantickitti_prediction(out, sample["meta"], labels)
            elif out_format == "occ3d":
                write_occ3d_prediction(out, sample_name(sample["meta"]), labels)
            else:
                write_prediction(out, sample_name(sample["meta"]), labels)
            progress.advance(task)
    console.print(f"wrote {len(ds)} predictions under {out}")


@main.group(cls=_Group)
def convert() -> None:
    """Other implementations' weights as coocc checkpoints."""


@convert.command("authors")
@click.argument("checkpoint", type=click.Path(dir_okay=False, path_type=Path))
@click.option(
    "--config",
    default="openocc-r101",
    show_default=True,
    help="The preset (or a config file derived from it) that mirrors the checkpoint's "
    "config; coocc_multi_r101_openoccupancy.py is openocc-r101.",
)
@click.option(
    "--out",
    type=click.Path(dir_okay=False, path_type=Path),
    required=True,
    help="The coocc checkpoint to write.",
)
def convert_authors(checkpoint: Path, config: str, out: Path) -> None:
    """The Co-Occ authors' released weights (an mmcv checkpoint) → a coocc checkpoint that
    `coocc eval` and `coocc predict` read; refused, with the first key or shape that does
    not fit, unless every key converts."""
    from coocc.authors_checkpoint import convert_file

    check_writable(out, directory=False)
    used = convert_file(checkpoint, config, out)
    console.print(f"converted {used} tensors of {checkpoint} into {out}")


@main.group(cls=_Group)
def config() -> None:
    """The configuration: presets and what they resolve to."""


@config.command("show")
@click.argument("source", metavar="PRESET_OR_FILE")
@_overrides
def config_show(source: str, overrides: tuple[str, ...]) -> None:
    """Print the configuration a preset or file resolves to, with --set overrides applied
    and every derived value filled in, as JSON (what a run saves as config.json)."""
    from coocc.config import dump_config, load_config

    click.echo(dump_config(load_config(source, overrides)))


@config.command("list")
def config_list() -> None:
    """The presets, one per line, with what each is for."""
    from coocc.config import OWN_PRESETS, PRESET_SOURCES, load_config

    for name in PRESET_NAMES:
        cfg = load_config(name)
        grid = f"{cfg.grid.dataset} {cfg.grid.occ_voxel_size:g} m"
        source = OWN_PRESETS.get(name) or f"after {PRESET_SOURCES[name]}"
        click.echo(f"{name:24} {cfg.branch:6} {grid:16} {source}")


@main.group(cls=_Group)
def viz() -> None:
    """Pictures of samples and predictions."""


@viz.command("sample")
@_data
@click.option(
    "--split",
    default="train",
    show_default=True,
    help="nuScenes layout: the split whose index_SPLIT.json is drawn.",
)
@click.option("--sequence", default="00", show_default=True, help="SemanticKITTI sequence.")
@click.option(
    "--out",
    type=click.Path(file_okay=False, path_type=Path),
    required=True,
    help="Folder for one NAME.png per sample.",
)
@click.option(
    "--count",
    type=click.IntRange(1),
    default=4,
    show_default=True,
    help="How many samples, from the first.",
)
def viz_sample(data: Path, split: str, sequence: str, out: Path, count: int) -> None:
    """One PNG per sample: cameras with projected LiDAR depth, BEV and 3D view of the GT."""
    from coocc.data.datasets import NuScenesOccupancy, SemanticKittiSSC
    from coocc.data.formats import semantickitti as kitti
    from coocc.labels import KITTI_PALETTE
    from coocc.labels import palette as palette_of
    from coocc.predict import output_path
    from coocc.viz import sample_figure

    if data.is_file():
        raise click.UsageError(
            f"--data: {data} is a file; give the dataset root (the folder of "
            "index_SPLIT.json, or a SemanticKITTI root) and the split with --split"
        )
    ds: NuScenesOccupancy | SemanticKittiSSC
    if (data / "sequences").is_dir():
        ds = SemanticKittiSSC(data, [sequence], require_gt=False)  # test sequences: "no GT"
        vs, rng, palette = kitti.VOXEL_SIZE, kitti.PC_RANGE, KITTI_PALETTE
    else:
        index = data / f"index_{split}.json"
        if not index.is_file():
            found = sorted(p.name for p in data.glob("index_*.json")) if data.is_dir() else []
            raise click.UsageError(
                f"--data / --split: no {index}"
                + (f"; the splits there: {', '.join(found)}" if found else "")
            )
        nusc = NuScenesOccupancy(index, sweeps=1, require_gt=False)  # no GT: drawn as "no GT"
        ds = nusc
        layout = nusc.layout
        dataset = "occ3d" if nusc.ego_frame else "nuscenes"
        vs, rng, palette = layout.voxel_size, layout.pc_range, palette_of(dataset)
    for i in range(min(count, len(ds))):
        sample = ds[i]  # read before anything is written: a bad file leaves no folder
        name = sample["meta"].get("token") or sample["meta"].get("frame")
        out.mkdir(parents=True, exist_ok=True)
        path = output_path(out, str(name), ".png")
        sample_figure(sample, vs, rng, palette).save(path)
        console.print(f"wrote {path}")


@viz.command("prediction")
@click.option(
    "--ckpt",
    type=click.Path(path_type=Path),
    required=True,
    help="Checkpoint to draw the predictions of.",
)
@_ckpt_config
@_data
@click.option("--split", default="val", show_default=True, help="Split to draw.")
@click.option(
    "--out",
    type=click.Path(file_okay=False, path_type=Path),
    required=True,
    help="Folder for one NAME.png per sample.",
)
@click.option(
    "--count",
    type=click.IntRange(1),
    default=4,
    show_default=True,
    help="How many samples, from the first.",
)
@_device
def viz_prediction(
    ckpt: Path, config: str | None, data: Path, split: str, out: Path, count: int, device: str
) -> None:
    """One PNG per sample that shows where the prediction is wrong: GT, prediction (masked
    as the metric masks it) and errors from above with a class legend, every camera with
    the prediction as it sees it, GT and prediction in 3D, and per camera the input, the
    LiDAR depth and the rendering head's colour and depth with a depth colour bar."""
    from coocc.data.build import open_dataset
    from coocc.distributed import resolve_device
    from coocc.frame_pictures import prediction_picture
    from coocc.labels import class_names
    from coocc.labels import palette as palette_of
    from coocc.predict import load_model, output_path, predictions, sample_name
    from coocc.scene_frames import VoxelGrid, frame_of

    dev = resolve_device(device)
    check_writable(out, directory=True)
    cfg, model = load_model(ckpt, config=config, device=dev)
    ds = open_dataset(data, split, cfg, train=False, require_gt=False)  # no GT: "no GT" panels
    grid = VoxelGrid.of(cfg.grid)
    names, palette = class_names(cfg.grid.dataset), palette_of(cfg.grid.dataset)
    out.mkdir(parents=True, exist_ok=True)
    chosen = list(range(min(count, len(ds))))
    for sample, _, result in predictions(model, ds, dev, with_render=True, indices=chosen):
        colour = result.get("render_colour")
        depth = result.get("render_depth")
        frame = frame_of(sample, grid, names, palette, result["labels"].numpy())
        fig = prediction_picture(
            frame, sample["depth"].numpy(), None if colour is None else colour.numpy(),
            None if depth is None else depth.numpy(),
        )  # fmt: skip
        path = output_path(out, sample_name(sample["meta"]), ".png")
        fig.save(path)
        console.print(f"wrote {path}")


def _advancing(items: Iterator[SceneFrame], bar: Progress, task: Any) -> Iterator[SceneFrame]:
    for item in items:
        yield item
        bar.advance(task)


def _viewer_frames(
    data: Path, split: str, ckpt: Path | None, config: str | None, pred: Path | None,
    samples: int, scene: str | None, device: str,
) -> tuple[Iterator[SceneFrame], int]:  # fmt: skip
    """The frames ``viz rerun`` / ``video`` / ``export`` show and how many there are
    (:func:`coocc.scene_frames.open_frames`), their mistakes as usage errors."""
    from coocc.distributed import resolve_device
    from coocc.scene_frames import SceneError, open_frames

    if ckpt is not None and pred is not None:
        raise click.UsageError("--ckpt / --pred: give one source of predictions, not both")
    try:
        return open_frames(data, split, ckpt=ckpt, config=config, predictions_dir=pred,
                           count=samples, scene=scene, device=resolve_device(device))  # fmt: skip
    except SceneError as e:
        raise click.UsageError(f"--scene: {e}") from None


_viewer_source = [
    click.option("--ckpt", type=click.Path(exists=True, dir_okay=False, path_type=Path),
                 default=None, help="Predict with this checkpoint (its rendered depth too)."),
    click.option("--pred", type=click.Path(exists=True, file_okay=False, path_type=Path),
                 default=None, help="Show the predictions `coocc predict` wrote in this folder "
                 "(any of its --format layouts) instead of running a model."),
    click.option("--config", "config", default=None, help="Config that reads the data "
                 "(image size, grid): default the checkpoint's, else tiny-synth on the "
                 "data's grid."),
    _data,
    click.option("--split", default="val", show_default=True, help="Split to show."),
    click.option("--samples", type=click.IntRange(1), default=40, show_default=True,
                 help="How many frames (the first of the split or of --scene)."),
    click.option("--scene", default=None, help="Only this scene's frames (a nuScenes scene "
                 "name, a SemanticKITTI sequence)."),
]  # fmt: skip


def _with_viewer_source(f: Callable[..., None]) -> Callable[..., None]:
    for option in reversed(_viewer_source):
        f = option(f)
    return f


@viz.command("rerun")
@_with_viewer_source
@click.option(
    "--out",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="The recording to write (FILE.rrd; open it with `rerun FILE.rrd`).",
)
@click.option(
    "--serve",
    is_flag=True,
    help="Show the recording in the web viewer (http://localhost:PORT) until Ctrl-C, "
    "instead of writing --out.",
)
@click.option(
    "--port",
    type=click.IntRange(1, 65535),
    default=9090,
    show_default=True,
    help="With --serve: the web viewer's port.",
)
@click.option(
    "--layers",
    default="",
    metavar="LIST",
    help="Optional layers, comma-separated: gate (GSFusion's ω at the LiDAR voxels), depth "
    "(the rendering head's depth per camera); both need --ckpt.",
)
@_device
def viz_rerun(
    ckpt: Path | None, pred: Path | None, config: str | None, data: Path, split: str,
    samples: int, scene: str | None, out: Path | None, serve: bool, port: int, layers: str,
    device: str,
) -> None:  # fmt: skip
    """A Rerun recording of a scene: LiDAR, cameras (pose, pinhole, image, the predicted
    occupancy as the camera sees it), GT and predicted voxels, their errors, per-frame
    IoU / mIoU, on the timeline `frame`."""
    try:
        from coocc.scene_recording import LAYERS, ViewerPortError, serve_recording, write_recording
    except ImportError as e:
        raise click.ClickException(
            f"viz rerun needs rerun-sdk ({e.name} is missing): pip install 'coocc[viz]'"
        ) from None
    chosen = tuple(x for x in layers.split(",") if x)
    unknown = [x for x in chosen if x not in LAYERS]
    if unknown:
        raise click.UsageError(
            f"--layers: unknown layer {unknown[0]!r}; choose {', '.join(LAYERS)}"
        )
    if (out is not None) == serve:
        raise click.UsageError("--out / --serve: give one, a file to write or the web viewer")
    if chosen and ckpt is None:
        raise click.UsageError(
            f"--layers {','.join(chosen)}: the layers come from a model; give --ckpt"
        )
    if out is not None:
        check_writable(out, directory=False)
    frames, count = _viewer_frames(data, split, ckpt, config, pred, samples, scene, device)
    with Progress(console=console, transient=True) as bar:
        task = bar.add_task("frames", total=count)
        shown = _advancing(frames, bar, task)
        if serve:

            def wait(address: str) -> None:
                console.print(f"the web viewer: {address} (Ctrl-C stops it)", soft_wrap=True)
                while True:
                    time.sleep(3600)

            try:
                serve_recording(shown, layers=chosen, web_port=port, ready=wait)
            except ViewerPortError as e:
                raise click.ClickException(f"--port: {e}") from None
            return
        assert out is not None
        summary = write_recording(shown, out, layers=chosen)
    console.print(
        f"wrote {out}: {summary.frames} frame(s), {summary.bytes / 1e6:.1f} MB "
        f"({summary.bytes / max(summary.frames, 1) / 1e6:.2f} MB per frame)",
        soft_wrap=True,
    )


@viz.command("video")
@_with_viewer_source
@click.option(
    "--out",
    type=click.Path(dir_okay=False, path_type=Path),
    required=True,
    help="The video: FILE.mp4 (H.264) or FILE.gif.",
)
@click.option(
    "--fps",
    type=click.FloatRange(0, 60, min_open=True),
    default=2.0,
    show_default=True,
    help="Frames per second.",
)
@_device
def viz_video(
    ckpt: Path | None, pred: Path | None, config: str | None, data: Path, split: str,
    samples: int, scene: str | None, out: Path, fps: float, device: str,
) -> None:  # fmt: skip
    """A video of a scene: per frame the GT, the prediction and its errors from above with
    the class legend, and the cameras with the prediction as each sees it."""
    from coocc.scene_video import FORMATS, write_video

    if out.suffix.lower() not in FORMATS:
        raise click.UsageError(f"--out: {out.name}: choose a {' or '.join(FORMATS)} file")
    check_writable(out, directory=False)
    frames, count = _viewer_frames(data, split, ckpt, config, pred, samples, scene, device)
    with Progress(console=console, transient=True) as bar:
        task = bar.add_task("frames", total=count)
        summary = write_video(_advancing(frames, bar, task), out, fps)
    console.print(
        f"wrote {out}: {summary.frames} frame(s) of {summary.width}×{summary.height}, "
        f"{summary.bytes / 1e6:.1f} MB",
        soft_wrap=True,
    )


@viz.command("export")
@_with_viewer_source
@click.option(
    "--format",
    "out_format",
    type=click.Choice(["ply"]),
    default="ply",
    show_default=True,
    help="ply: binary PLY (MeshLab, CloudCompare, Blender).",
)
@click.option(
    "--mode",
    type=click.Choice(["cubes", "points"]),
    default="cubes",
    show_default=True,
    help="One cube per voxel, or one point at its centre.",
)
@click.option(
    "--out",
    type=click.Path(file_okay=False, path_type=Path),
    required=True,
    help="Folder for NAME_gt.ply, NAME_prediction.ply and NAME_errors.ply.",
)
@_device
def viz_export(
    ckpt: Path | None, pred: Path | None, config: str | None, data: Path, split: str,
    samples: int, scene: str | None, out_format: str, mode: str, out: Path, device: str,
) -> None:  # fmt: skip
    """Class-coloured voxels per frame, in the paper's palette: the GT, the prediction and
    its errors (false positives red, false negatives blue, wrong class orange)."""
    import numpy as np

    from coocc.ply_export import write_voxels_ply
    from coocc.predict import output_path
    from coocc.scene_frames import ERROR_COLOURS

    check_writable(out, directory=True)
    frames, count = _viewer_frames(data, split, ckpt, config, pred, samples, scene, device)
    written = 0
    with Progress(console=console, transient=True) as bar:
        task = bar.add_task("frames", total=count)
        for frame in _advancing(frames, bar, task):
            parts: list[tuple[str, np.ndarray, np.ndarray]] = []
            for what, labels in (("gt", frame.gt), ("prediction", frame.prediction)):
                if labels is not None:
                    occupied = (labels != 0) & (labels != 255)
                    parts.append(
                        (what, frame.grid.centres(occupied), frame.palette[labels[occupied]])
                    )
            errors = frame.errors
            if errors is not None:
                masks = [(getattr(errors, kind), colour) for kind, colour in ERROR_COLOURS.items()]
                centres = np.concatenate([frame.grid.centres(m) for m, _ in masks])
                colours = np.concatenate(
                    [np.tile(np.array(c, np.uint8), (int(m.sum()), 1)) for m, c in masks]
                )
                parts.append(("errors", centres, colours))
            for what, centres, colours in parts:
                path = output_path(out, f"{frame.name}_{what}", ".ply")
                write_voxels_ply(path, centres, colours, frame.grid.voxel_size, mode)  # type: ignore[arg-type]
                written += 1
    console.print(f"wrote {written} PLY file(s) of {count} frame(s) to {out}", soft_wrap=True)


def _signed(points: float) -> str:
    """``+1.2`` / ``−1.2`` (a minus sign, not a hyphen), one decimal."""
    shown = round(points, 1)
    return f"{'−' if shown < 0 else '+'}{abs(shown):.1f}"


def _ablation_line(ablate: str, ablated: Scores, reference: Scores) -> str:
    """``ablate images: mIoU 12.3 (Δ −4.5) geometry IoU 30.1 (Δ −2.0)``: the ablated
    scores beside the unablated ``reference``, in percent."""
    miou, iou = 100 * ablated.miou, 100 * ablated.geometry_iou
    d_miou, d_iou = miou - 100 * reference.miou, iou - 100 * reference.geometry_iou
    return (
        f"ablate {ablate}: mIoU {miou:.1f} (Δ {_signed(d_miou)}) "
        f"geometry IoU {iou:.1f} (Δ {_signed(d_iou)})"
    )


def _scores_table(scores: Scores, names: Sequence[str], title: str) -> Table:
    """The per-class IoU table in the dataset's class order, then the summary rows."""
    table = Table(title=title)
    table.add_column("class")
    table.add_column("IoU %", justify="right")
    for name in names:
        v = scores.per_class.get(name)
        table.add_row(name, "—" if v is None else f"{100 * v:.1f}")
    table.add_section()
    table.add_row("geometry IoU", f"{100 * scores.geometry_iou:.1f}")
    table.add_row("mIoU", f"{100 * scores.miou:.1f}")
    for key, box in scores.boxes.items():
        table.add_row(f"mIoU / IoU @ {key}", f"{100 * box.miou:.1f} / {100 * box.geometry_iou:.1f}")
    if scores.rays is not None:
        table.add_row("RayIoU", f"{100 * scores.rays.ray_iou:.1f}")
        for tau, v in scores.rays.at.items():
            table.add_row(f"RayIoU @ {tau:g} m", f"{100 * v:.1f}")
    return table


if __name__ == "__main__":
    main()
