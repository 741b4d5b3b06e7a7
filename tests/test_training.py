"""`coocc train / eval / predict / viz` end to end on a tiny synthetic dataset: exact resume
after kill -9, Ctrl-C, non-finite losses, config and data errors, DDP on gloo."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from coocc.cli import main
from coocc.data.formats import occupancy as occ
from coocc.synth.presets import preset
from coocc.synth.sample import make_sample
from coocc.synth.writers import write_nuscenes
from coocc.training import checkpoint as ckpt
from coocc.training.run_dir import read_jsonl

# A model small enough for a step in a few seconds on two cores.
FAST = [
    "lidar.sweeps=1",
    "camera.image_size=[48,80]",
    "camera.channels=8",
    "lidar.channels=8",
    "decoder.channels=8",
    "camera.fpn_channels=16",
    "render.n_samples=8",
    "optim.batch_size=1",
    "optim.epochs=2",
    "optim.milestones=[1]",
]


def sets(*items: str) -> list[str]:
    out = []
    for item in [*FAST, *items]:
        out += ["--set", item]
    return out


def write_tiny_nuscenes(root: Path) -> Path:
    """Three training samples and one held-out sample, one sweep each, at ``root``."""
    cfg = preset("nusc-tiny", sweeps=1)
    write_nuscenes(root, [make_sample(s, cfg) for s in (1, 2, 3)], split="train")
    write_nuscenes(root, [make_sample(90, cfg)], split="val")
    return root


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_tiny_nuscenes(tmp_path_factory.mktemp("synth"))


def coocc(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run(
        [sys.executable, "-m", "coocc.cli", *args], capture_output=True, text=True, env=_env()
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"coocc {' '.join(args)} failed:\n{proc.stdout}\n{proc.stderr}")
    return proc


def _env() -> dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}


def losses(run: Path) -> dict[int, float]:
    return {r["step"]: r["loss"] for r in read_jsonl(run / "metrics.jsonl") if "loss" in r}


def test_cli_train_eval_predict_viz(data: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    coocc("train", "--data", str(data), "--out", str(run), "--no-progress",
          *sets("train.max_steps=2"))  # fmt: skip
    for name in ("config.json", "last.pt", "metrics.jsonl", "class_counts.json"):
        assert (run / name).is_file(), name
    assert list((run / "tb").glob("events.out.tfevents.*"))
    assert sorted(losses(run)) == [1, 2]
    state = ckpt.load(run / "last.pt")
    assert state["progress"]["step"] == 2

    report = tmp_path / "eval.json"
    out = coocc("eval", "--ckpt", str(run / "last.pt"), "--data", str(data), "--json",
                str(report), "--baseline-split", "train")  # fmt: skip
    assert "mIoU" in out.stdout and "driveable_surface" in out.stdout
    res = json.loads(report.read_text())
    for key in ("all", "25m", "50m", "100m"):
        assert 0.0 <= res["model"][key]["geometry_iou"] <= 1.0
    assert set(res["model"]["all"]["per_class"]) >= {"car", "vegetation"}
    assert res["baseline"]["all"]["voxels"] == 200 * 200 * 16

    pred = tmp_path / "pred"
    coocc("predict", "--ckpt", str(run / "last.pt"), "--data", str(data), "--out", str(pred))
    dense = np.load(pred / "dense" / "synth00000090.npy")
    assert dense.shape == (200, 200, 16) and dense.dtype == np.uint8
    sparse = occ.read_sparse(pred / "surroundocc" / "synth00000090.npy", occ.SURROUNDOCC)
    np.testing.assert_array_equal(sparse, dense)  # the model never predicts 255

    pics = tmp_path / "viz"
    coocc("viz", "prediction", "--ckpt", str(run / "last.pt"), "--data", str(data), "--out",
          str(pics), "--count", "1")  # fmt: skip
    assert (pics / "synth00000090.png").stat().st_size > 10_000


@pytest.mark.slow  # resume is also exercised in make test (test_checkpoint_integrity)
def test_resume_after_kill9_reproduces_losses(data: Path, tmp_path: Path) -> None:
    args = ["--data", str(data), "--no-progress", "--val-split", "",
            *sets("train.max_steps=5", "train.checkpoint_every=1", "optim.batch_size=2",
                  "optim.epochs=3")]  # fmt: skip
    ref = tmp_path / "ref"
    coocc("train", "--out", str(ref), *args)
    expected = losses(ref)
    assert sorted(expected) == [1, 2, 3, 4, 5]  # 3 samples, batch 2: epochs of 2 steps

    run = tmp_path / "killed"
    proc = subprocess.Popen(
        [sys.executable, "-m", "coocc.cli", "train", "--out", str(run), *args],
        env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and proc.poll() is None:
        log = run / "metrics.jsonl"
        if log.is_file() and len(losses(run)) >= 3:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    killed = ckpt.load(run / "last.pt")["progress"]
    assert 1 <= killed["step"] < 5, killed
    coocc("train", "--out", str(run), "--resume", *args)
    assert losses(run) == expected  # exactly, every step
    # The time spent before the kill counts: what a checkpoint records adds up over resumes.
    assert ckpt.load(run / "last.pt")["progress"]["seconds"] > killed["seconds"] > 0


@pytest.mark.parametrize("stop", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_ctrl_c_and_sigterm_save_a_checkpoint(data: Path, tmp_path: Path, stop: int) -> None:
    run = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "coocc.cli", "train", "--out", str(run), "--data", str(data),
         "--no-progress", *sets("train.max_steps=50")],
        env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        # A child of a background job inherits SIGINT as ignored; a user's Ctrl-C is not.
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )  # fmt: skip
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and not ((run / "metrics.jsonl").is_file() and losses(run)):
        time.sleep(0.05)
    proc.send_signal(stop)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == (128 + signal.SIGTERM if stop == signal.SIGTERM else 1), err
    assert "continue with --resume" in err
    step = ckpt.load(run / "last.pt")["progress"]["step"]
    assert step >= 1 and step == max(losses(run))


def test_non_finite_loss_stops_and_keeps_last_good_checkpoint(data: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    # An absurd learning rate: the first step is finite, then the weights overflow.
    proc = coocc("train", "--out", str(run), "--data", str(data), "--no-progress",
                 *sets("optim.lr=1e30", "optim.grad_clip=1e30", "train.max_steps=6",
                       "train.checkpoint_every=1"), check=False)  # fmt: skip
    assert proc.returncode == 1, proc.stderr
    assert "non-finite" in proc.stderr and "last good checkpoint" in proc.stderr
    state = ckpt.load(run / "last.pt")
    step = state["progress"]["step"]
    assert 1 <= step < 6
    assert all(torch.isfinite(v).all() for v in state["model"].values() if v.is_floating_point())


def test_config_and_data_errors(data: Path, tmp_path: Path) -> None:
    runner = CliRunner()
    r = runner.invoke(main, ["train", "--data", str(data), "--out", str(tmp_path / "a"),
                             "--set", "optim.lrr=1"])  # fmt: skip
    assert r.exit_code == 1 and "optim" in r.output and "'lr'" in r.output, r.output
    r = runner.invoke(main, ["train", "--data", str(tmp_path / "missing"), "--out",
                             str(tmp_path / "b")])  # fmt: skip
    assert r.exit_code == 1 and "missing" in r.output and "directory not found" in r.output
    empty = tmp_path / "empty"
    empty.mkdir()
    r = runner.invoke(main, ["train", "--data", str(empty), "--out", str(tmp_path / "c")])
    assert r.exit_code == 1 and "index_train.json" in r.output, r.output
    r = runner.invoke(main, ["eval", "--ckpt", str(tmp_path / "none.pt"), "--data", str(data)])
    assert r.exit_code == 1 and "checkpoint not found" in r.output


def test_checkpoint_of_another_config_gives_a_shape_message(data: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    coocc("train", "--data", str(data), "--out", str(run), "--no-progress", "--val-split", "",
          *sets("train.max_steps=1"))  # fmt: skip
    proc = coocc("eval", "--ckpt", str(run / "last.pt"), "--data", str(data), "--config",
                 "nusc-r50-256x704", check=False)  # fmt: skip
    assert proc.returncode == 1
    assert "does not fit this model" in proc.stderr and "shape mismatch" in proc.stderr
    # Resuming with a changed config is refused, naming the key.
    proc = coocc("train", "--data", str(data), "--out", str(run), "--resume", "--no-progress",
                 *sets("train.max_steps=1", "fusion.k=3"), check=False)  # fmt: skip
    assert proc.returncode == 1 and "fusion.k" in proc.stderr
    # A corrupt checkpoint names the file.
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ckpt.CheckpointError, match=r"bad\.pt"):
        ckpt.load(bad)


DDP_SCRIPT = """
import sys, torch
from coocc.config import load_config
from coocc.training.trainer import Trainer
cfg = load_config("tiny-synth", sys.argv[3:])
t = Trainer(cfg, sys.argv[1], sys.argv[2], val_split=None, progress=False)
init = {k: v.clone() for k, v in t.model.state_dict().items()}
t.fit()
torch.save(init, f"{sys.argv[2]}/init{t.info.rank}.pt")
torch.save(t.model.state_dict(), f"{sys.argv[2]}/rank{t.info.rank}.pt")
"""


@pytest.mark.slow  # the reductions and the global batch plan are tested in make test
def test_ddp_two_gloo_ranks_match_one_process(data: Path, tmp_path: Path) -> None:
    script = tmp_path / "ddp_train.py"
    script.write_text(DDP_SCRIPT)
    overrides = [*FAST, "optim.batch_size=2", "train.max_steps=2", "optim.lr=1e-4",
                 "loss.class_weights=none"]  # fmt: skip
    two = tmp_path / "two"
    subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2",
         "--master_port=29533", str(script), str(data), str(two), *overrides],
        check=True, env=_env(), capture_output=True,
    )  # fmt: skip
    one = tmp_path / "one"
    subprocess.run([sys.executable, str(script), str(data), str(one), *overrides], check=True,
                   env=_env(), capture_output=True)  # fmt: skip
    r0, r1, single, init = (
        torch.load(p, weights_only=True)
        for p in (two / "rank0.pt", two / "rank1.pt", one / "rank0.pt", one / "init0.pt")
    )
    keys = [k for k, v in r0.items() if v.is_floating_point() and "running_" not in k]
    assert len(keys) > 50 and set(r0) == set(single)
    for k in keys:
        torch.testing.assert_close(r0[k], r1[k], rtol=0, atol=0, msg=k)  # identical across ranks
    # Same global batch, the same update up to the per-rank BatchNorm statistics
    # (SyncBatchNorm needs CUDA) and the per-rank Lovasz / top-k terms. Adam's first steps
    # are ≈ lr·sign(g), so coordinates with tiny gradients flip with that noise: the
    # updates agree as a whole (an unsynchronised or wrong-sign update scores ≤ 0).
    d2 = torch.cat([(r0[k] - init[k]).flatten() for k in keys])
    d1 = torch.cat([(single[k] - init[k]).flatten() for k in keys])
    cosine = float(torch.dot(d1, d2) / (d1.norm() * d2.norm()))
    assert d1.norm() > 0 and cosine > 0.3, cosine
    # Rank 0 alone logs: the reduced losses are close to the single process's.
    l2, l1 = losses(two), losses(one)
    assert sorted(l2) == sorted(l1) == [1, 2]
    assert abs(l2[1] - l1[1]) < 0.05 * l1[1], (l1, l2)
    print(f"DDP 2×gloo vs 1 process: update cosine {cosine:.3f}, losses {l2} vs {l1}")


def test_time_limit_stops_after_the_step_that_crosses_it(data: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    coocc("train", "--data", str(data), "--out", str(run), "--no-progress", "--val-split", "",
          *sets("train.time_limit_s=0.001", "optim.epochs=5"))  # fmt: skip
    assert sorted(losses(run)) == [1]
    assert ckpt.load(run / "last.pt")["progress"]["step"] == 1
