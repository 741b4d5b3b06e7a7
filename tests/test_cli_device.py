"""`--device`: one resolution for every command; asking for CUDA where there is none is a
one-line error, never a traceback nor a silent fall-back to the CPU."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from coocc.cli import main
from coocc.distributed import DeviceError, resolve_device

NO_CUDA = "argument 'device': cuda requested but CUDA is not available"


def test_resolve_device_cpu_and_unknown() -> None:
    assert resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(DeviceError, match=r"argument 'device'.*'tpu'"):
        resolve_device("tpu")
    assert issubclass(DeviceError, ValueError)


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_auto_is_the_cpu_without_cuda() -> None:
    assert resolve_device("auto") == torch.device("cpu")


@pytest.mark.gpu
def test_auto_is_cuda_with_cuda() -> None:
    assert resolve_device("auto").type == "cuda"


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_resolve_device_cuda_without_cuda_raises() -> None:
    with pytest.raises(DeviceError) as e:
        resolve_device("cuda")
    assert str(e.value) == NO_CUDA


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
@pytest.mark.parametrize(
    "command",
    [
        ["train", "--out", "{tmp}/run"],
        ["eval", "--ckpt", "{tmp}/last.pt"],
        ["predict", "--ckpt", "{tmp}/last.pt", "--out", "{tmp}/pred"],
        ["viz", "prediction", "--ckpt", "{tmp}/last.pt", "--out", "{tmp}/png"],
    ],
    ids=["train", "eval", "predict", "viz-prediction"],
)
def test_cuda_without_cuda_is_a_one_line_error(command: list[str], tmp_path: Path) -> None:
    # Nothing else is needed: the device is resolved before any file is read.
    args = [a.format(tmp=tmp_path) for a in command]
    res = CliRunner().invoke(main, [*args, "--data", str(tmp_path / "data"), "--device", "cuda"])
    assert res.exit_code == 1, res.output
    assert isinstance(res.exception, SystemExit)  # handled by click, not an exception
    assert res.output.splitlines() == [f"Error: {NO_CUDA}"]
    assert "Traceback" not in res.output
    assert not any(tmp_path.iterdir())  # no run folder, predictions or pictures
