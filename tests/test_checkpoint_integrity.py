"""Checkpoint digests, orphaned temp files, a cut-short metrics.jsonl and the config keys
--resume may change (docs/design.md §1, Training)."""

from __future__ import annotations

import json
import shutil
import struct
import zipfile
from pathlib import Path

import pytest
import torch
from torch import nn

from coocc.atomic import temp_files, write_text_atomic
from coocc.training import checkpoint as ckpt
from coocc.training.run_dir import read_jsonl
from coocc.training.trainer import RESUMABLE_KEYS
from tests.test_training import coocc, data, losses, sets

__all__ = ["data"]  # the module-scoped synthetic dataset fixture


def small_state() -> dict[str, object]:
    model = nn.Sequential(nn.Linear(16, 16), nn.BatchNorm1d(16))
    opt = torch.optim.AdamW(model.parameters())
    model(torch.randn(4, 16)).sum().backward()
    opt.step()
    return {
        "model": model.state_dict(),
        "optimizer": opt.state_dict(),
        "rng": ckpt.rng_state(),
        "progress": {"epoch": 0, "batch": 1, "step": 1, "best": float("-inf")},
        "config": '{"name": "x"}',
    }


def member_data_offset(path: Path, name: str) -> int:
    """Where a stored (uncompressed) member's bytes start in the zip file."""
    with zipfile.ZipFile(path) as z:
        info = z.getinfo(name)
        assert info.compress_type == zipfile.ZIP_STORED
    with path.open("rb") as f:
        f.seek(info.header_offset)
        header = f.read(30)
    name_len, extra_len = struct.unpack("<HH", header[26:30])
    return info.header_offset + 30 + name_len + extra_len


def test_a_changed_byte_inside_a_tensor_is_caught(tmp_path: Path) -> None:
    path = tmp_path / "last.pt"
    state = small_state()
    ckpt.save_atomic(state, path)
    good = ckpt.load(path)
    assert "digest" not in good and set(good) == set(state)
    with zipfile.ZipFile(path) as z:
        member = next(n for n in z.namelist() if n.endswith("/data/0"))
        size = z.getinfo(member).file_size
    raw = bytearray(path.read_bytes())
    raw[member_data_offset(path, member) + size // 2] ^= 0x10
    path.write_bytes(bytes(raw))
    # torch reads it without complaint (it does not check the archive's CRC) ...
    changed = torch.load(path, weights_only=True)
    assert any(not torch.equal(changed["model"][k], v) for k, v in good["model"].items()) or any(
        not torch.equal(a, b)
        for a, b in zip(_tensors(changed["optimizer"]), _tensors(good["optimizer"]), strict=True)
    )
    # ... the digest does not.
    with pytest.raises(
        ckpt.CheckpointError, match=r"last\.pt: contents do not match their digest \(corrupted\)"
    ):
        ckpt.load(path)


def _tensors(obj: object) -> list[torch.Tensor]:
    if isinstance(obj, torch.Tensor):
        return [obj]
    if isinstance(obj, dict):
        return [t for k in sorted(obj, key=repr) for t in _tensors(obj[k])]
    if isinstance(obj, list | tuple):
        return [t for v in obj for t in _tensors(v)]
    return []


def test_a_tensor_or_value_changed_under_the_old_digest_is_caught(tmp_path: Path) -> None:
    path = tmp_path / "best.pt"
    ckpt.save_atomic(small_state(), path)
    raw = torch.load(path, weights_only=True)
    weight = raw["model"]["0.weight"]
    weight[3, 4] = weight[3, 4] + 1e-6
    torch.save(raw, path)
    with pytest.raises(ckpt.CheckpointError, match=r"best\.pt: contents do not match"):
        ckpt.load(path)

    ckpt.save_atomic(small_state(), path)
    raw = torch.load(path, weights_only=True)
    raw["progress"]["step"] = 2
    torch.save(raw, path)
    with pytest.raises(ckpt.CheckpointError, match="digest"):
        ckpt.load(path)


def test_the_digest_covers_names_dtypes_shapes_and_is_order_free() -> None:
    state = small_state()
    d = ckpt.digest(state)
    assert d.startswith("sha256:") and d == ckpt.digest({**state, "digest": "sha256:old"})
    reordered = dict(reversed(list(state.items())))
    assert ckpt.digest(reordered) == d
    model = state["model"]
    assert isinstance(model, dict)
    for changed in (
        {**model, "0.weight": model["0.weight"].reshape(8, 32)},  # same bytes, other shape
        {**model, "0.weight": model["0.weight"].view(torch.int32)},  # same bytes, other dtype
        {("0.w" if k == "0.weight" else k): v for k, v in model.items()},  # another name
    ):
        assert ckpt.digest({**state, "model": changed}) != d


def test_a_checkpoint_without_a_digest_loads_unchecked(tmp_path: Path) -> None:
    path = tmp_path / "old.pt"
    state = small_state()
    torch.save(state, path)
    assert set(ckpt.load(path)) == set(state)


def test_write_text_atomic_leaves_no_temp_and_a_readable_mode(tmp_path: Path) -> None:
    path = tmp_path / "config.json"
    write_text_atomic(path, '{"a": 1}')
    write_text_atomic(path, '{"a": 2}')
    assert json.loads(path.read_text()) == {"a": 2}
    assert temp_files(path) == [] and list(tmp_path.iterdir()) == [path]
    assert path.stat().st_mode & 0o044  # not mkstemp's 0600 (under a usual umask)


# --- resume --------------------------------------------------------------------------------

ARGS = ["--no-progress", "--val-split", ""]


@pytest.fixture(scope="module")
def trained(data: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished two-step run (one checkpoint per step); tests resume copies of it."""
    run = tmp_path_factory.mktemp("trained") / "run"
    coocc("train", "--data", str(data), "--out", str(run), *ARGS,
          *sets("train.max_steps=2", "train.checkpoint_every=1"))  # fmt: skip
    assert sorted(losses(run)) == [1, 2]
    return run


def copy_run(trained: Path, tmp_path: Path) -> Path:
    run = tmp_path / "run"
    shutil.copytree(trained, run)
    return run


def test_resume_after_a_killed_write_extends_max_steps(
    data: Path, trained: Path, tmp_path: Path
) -> None:
    run = copy_run(trained, tmp_path)
    good = {p.name: p.read_bytes() for p in (run / "last.pt", run / "class_counts.json")}
    # What a kill leaves: temp files of atomic writes, an append cut short, and a side file
    # from an older version written half-way; plus a record from after the checkpoint.
    temps = [run / ".last.pt.k3x9q1.tmp", run / ".config.json.a1b2c3.tmp"]
    for t in temps:
        t.write_bytes(b"partial")
    with (run / "metrics.jsonl").open("a") as f:
        f.write('{"step": 9, "loss": 1.0}\n{"step": 3, "epoch": 0, "lo')
    (run / "class_counts.json").write_text(good["class_counts.json"].decode()[:10])
    with pytest.raises(json.JSONDecodeError):
        json.loads((run / "metrics.jsonl").read_text().splitlines()[-1])

    proc = coocc("train", "--data", str(data), "--out", str(run), "--resume", *ARGS,
                 *sets("train.max_steps=3", "train.checkpoint_every=1"))  # fmt: skip
    assert "changed train.max_steps 2 -> 3" in proc.stderr, proc.stderr
    assert "dropped 1 incomplete or unreadable line(s)" in proc.stderr, proc.stderr
    assert not any(t.exists() for t in temps)
    text = (run / "metrics.jsonl").read_text()
    assert text.endswith("\n")
    records = [json.loads(line) for line in text.splitlines()]  # every line parses
    assert [r["step"] for r in records] == [1, 2, 3]
    assert json.loads((run / "config.json").read_text())["train"]["max_steps"] == 3
    assert ckpt.load(run / "last.pt")["progress"]["step"] == 3
    assert (run / "class_counts.json").read_bytes() == good["class_counts.json"]  # recounted


def test_resume_refuses_a_change_to_the_optimisation(
    data: Path, trained: Path, tmp_path: Path
) -> None:
    run = copy_run(trained, tmp_path)
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    proc = coocc("train", "--data", str(data), "--out", str(run), "--resume", *ARGS,
                 *sets("train.max_steps=3", "optim.lr=0.5"), check=False)  # fmt: skip
    assert proc.returncode == 1
    message = proc.stderr.strip()
    assert "\n" not in message and "['optim.lr']" in message, message
    assert f"only {', '.join(map(str, RESUMABLE_KEYS))} may change on --resume" in message
    assert {"train.max_steps", "train.eval_every"} <= {k.path for k in RESUMABLE_KEYS}
    after = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    assert after.keys() - {".lock"} == before.keys() - {".lock"}
    assert all(after[k] == v for k, v in before.items() if k != ".lock")


def test_a_run_from_before_an_option_resumes_with_its_default(
    data: Path, trained: Path, tmp_path: Path
) -> None:
    run = copy_run(trained, tmp_path)
    doc = json.loads((run / "config.json").read_text())
    del doc["data"]["train_mask"]  # as written before the option existed
    (run / "config.json").write_text(json.dumps(doc))
    coocc("train", "--data", str(data), "--out", str(run), "--resume", *ARGS,
          *sets("train.max_steps=3"))  # fmt: skip
    assert [r["step"] for r in read_jsonl(run / "metrics.jsonl")][-1] == 3
    proc = coocc("train", "--data", str(data), "--out", str(run), "--resume", *ARGS,
                 *sets("train.max_steps=4", "data.train_mask=lidar"), check=False)  # fmt: skip
    assert proc.returncode == 1 and "['data.train_mask']" in proc.stderr


def test_resume_without_config_json_uses_the_checkpoints(
    data: Path, trained: Path, tmp_path: Path
) -> None:
    run = copy_run(trained, tmp_path)
    saved = (run / "config.json").read_text()
    (run / "config.json").unlink()
    proc = coocc("train", "--data", str(data), "--out", str(run), "--resume", *ARGS,
                 *sets("train.max_steps=2", "train.checkpoint_every=1"))  # fmt: skip
    assert "missing or unreadable; using last.pt's" in proc.stderr, proc.stderr
    assert (run / "config.json").read_text() == saved
    assert [r["step"] for r in read_jsonl(run / "metrics.jsonl")] == [1, 2]


def test_a_malicious_checkpoint_is_refused_without_torchs_hint(tmp_path: Path) -> None:
    class Payload:
        def __reduce__(self) -> tuple[object, tuple[str]]:
            return (print, ("payload ran",))

    path = tmp_path / "evil.pt"
    torch.save({"model": {}, "x": Payload()}, path)
    with pytest.raises(ckpt.CheckpointError) as e:
        ckpt.load(path)
    assert str(path) in str(e.value) and "refused" in str(e.value)
    assert "weights_only" not in str(e.value)


def test_non_finite_first_step_says_no_checkpoint_exists(data: Path, tmp_path: Path) -> None:
    from coocc.config import load_config
    from coocc.training.trainer import Trainer, TrainingStoppedError
    from tests.test_training import FAST

    run = tmp_path / "run"
    trainer = Trainer(
        load_config("tiny-synth", [*FAST, "train.max_steps=2"]), data, run,
        val_split=None, progress=False,
    )  # fmt: skip

    def nan_loss(outputs, batch):
        return {"loss": outputs.logits.sum() * float("nan")}

    trainer.model.loss = nan_loss  # type: ignore[method-assign]
    with pytest.raises(TrainingStoppedError, match="no checkpoint was written before it"):
        trainer.fit()
    assert not (run / "last.pt").exists()
