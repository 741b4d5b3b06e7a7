"""Output stays where the user put it: sample tokens name output files, so an index whose
token is a path (``../../escape``, an absolute path) or repeats is refused on load with one
line, and every writer checks that its file resolves inside ``--out``."""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner, Result

from coocc.cli import main
from coocc.config import dump_config, load_config
from coocc.data.errors import DataFormatError
from coocc.data.formats.nuscenes_index import is_safe_name, load_index
from coocc.models.coocc import CoOcc
from coocc.predict import output_path, write_prediction
from coocc.synth.presets import preset
from coocc.synth.sample import make_sample
from coocc.synth.writers import write_nuscenes
from coocc.training import checkpoint as ckpt
from tests.test_training import FAST

TOKEN = "synth00000040"


def write_dataset(root: Path) -> Path:
    """A one-sample nuScenes-layout dataset (``index_train.json``, sample ``TOKEN``)."""
    write_nuscenes(root, [make_sample(40, preset("nusc-tiny", sweeps=1))], split="train")
    return root


def write_checkpoint(path: Path) -> Path:
    """An untrained checkpoint of the small test model (the CLI tests' FAST config)."""
    cfg = load_config("tiny-synth", FAST)
    ckpt.save_atomic({"model": CoOcc(cfg).state_dict(), "config": dump_config(cfg)}, path)
    return path


@pytest.fixture(scope="module")
def nusc(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("nusc"))


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_checkpoint(tmp_path_factory.mktemp("ckpt") / "last.pt")


def write_variant(root: Path, split: str, edit: Callable[[dict[str, Any]], None]) -> Path:
    """``root/index_{split}.json``: ``index_train.json`` changed by ``edit`` (beside the
    sample files, whose paths are relative to the index)."""
    doc = json.loads((root / "index_train.json").read_text())
    edit(doc)
    path = root / f"index_{split}.json"
    path.write_text(json.dumps(doc))
    return path


def root_and_split(index: Path) -> list[str]:
    """The ``--data ROOT --split SPLIT`` arguments that name ``ROOT/index_SPLIT.json``."""
    return ["--data", str(index.parent), "--split", index.stem.removeprefix("index_")]


def one_line_error(res: Result) -> str:
    """The message of a command that failed the way coocc's errors should: exit 1, one
    ``Error:`` line, no traceback."""
    assert res.exit_code == 1, res.output
    assert isinstance(res.exception, SystemExit), res.exception  # handled, not raised
    assert "Traceback" not in res.output
    lines = res.output.splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: "), res.output
    return lines[0]


def tree(folder: Path) -> set[Path]:
    return set(folder.rglob("*"))


def _set_token(token: object) -> Callable[[dict[str, Any]], None]:
    def edit(doc: dict[str, Any]) -> None:
        doc["samples"][0]["token"] = token

    return edit


def _duplicate(doc: dict[str, Any]) -> None:
    doc["samples"] = [doc["samples"][0], doc["samples"][0]]


@pytest.mark.parametrize("command", ["predict", "viz-sample", "viz-prediction"])
@pytest.mark.parametrize("case", ["escape", "absolute", "duplicate"])
def test_bad_tokens_are_one_line_errors_and_write_nothing(
    nusc: Path, checkpoint: Path, tmp_path: Path, case: str, command: str
) -> None:
    out = tmp_path / "a" / "b" / "out"
    if case == "escape":
        token, edit = "../../escape", _set_token("../../escape")
        want = r"index_escape\.json: samples\[0\]\.token: '\.\./\.\./escape' is not a safe file"
    elif case == "absolute":
        token = str(tmp_path / "abs")  # absolute: joined to --out, it would replace it
        edit = _set_token(token)
        want = r"index_absolute\.json: samples\[0\]\.token: '/.*/abs' is not a safe file name"
    else:
        token, edit = TOKEN, _duplicate
        want = (
            r"index_duplicate\.json: samples\[1\]\.token: duplicate token "
            rf"'{TOKEN}', also samples\[0\]\.token"
        )
    index = write_variant(nusc, case, edit)
    model_args = [
        "--ckpt",
        str(checkpoint),
        "--data",
        str(nusc),
        "--split",
        case,
        "--device",
        "cpu",
    ]
    args = {
        "predict": ["predict", *model_args],
        "viz-sample": ["viz", "sample", *root_and_split(index), "--count", "2"],
        "viz-prediction": ["viz", "prediction", *model_args],
    }[command]
    around = tmp_path.parent  # this test's folder and its neighbours
    before, data_before = tree(around), tree(nusc)
    res = CliRunner().invoke(main, [*args, "--out", str(out)])
    line = one_line_error(res)
    assert re.search(want, line), line
    assert tree(around) == before and tree(nusc) == data_before  # nothing written anywhere
    assert not out.exists()
    for suffix in (".npy", ".png"):  # where the token would have put a file
        assert not (out / "dense" / f"{token}{suffix}").exists()
        assert not (out / f"{token}{suffix}").exists()


@pytest.mark.parametrize(
    "token, ok",
    [
        ("synth00000010", True),
        ("ca9a282c9e77460f8360f564131a8af5", True),  # a real nuScenes token
        ("00_000123", True),
        ("a.b-c_d", True),
        ("../x", False),
        ("/tmp/abs", False),
        ("a/b", False),
        ("a\\b", False),
        (".hidden", False),
        ("-rf", False),
        ("a..b", False),
        ("..", False),
        ("", False),
        ("x" * 129, False),
        ("nul\0", False),
        ("tab\t", False),
    ],
)
def test_safe_name_rule(token: str, ok: bool) -> None:
    assert is_safe_name(token) is ok


def test_index_tokens_are_checked_on_load(nusc: Path) -> None:
    assert [s.token for s in load_index(nusc / "index_train.json").samples] == [TOKEN]
    index = write_variant(nusc, "number", _set_token(7))
    with pytest.raises(DataFormatError, match=r"samples\[0\]\.token: expected a string"):
        load_index(index)
    index = write_variant(nusc, "long", _set_token("x" * 129))
    with pytest.raises(DataFormatError, match=r"samples\[0\]\.token: .*at most 128"):
        load_index(index)


def test_writers_refuse_paths_outside_out(tmp_path: Path) -> None:
    out = tmp_path / "out"
    labels = np.zeros((200, 200, 16), np.uint8)
    assert output_path(out, TOKEN, ".npy", "dense") == out / "dense" / f"{TOKEN}.npy"
    assert output_path(out, TOKEN, ".png") == out / f"{TOKEN}.png"
    # The second line of defence, for names that did not come through load_index.
    for name in ("../../escape", str(tmp_path / "abs"), "a/b", ""):
        with pytest.raises(DataFormatError, match="is not a safe file name"):
            write_prediction(out, name, labels)
    # A symbolic link inside --out that leads elsewhere is refused too.
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    out.mkdir()
    (out / "dense").symlink_to(elsewhere, target_is_directory=True)
    with pytest.raises(DataFormatError, match=r"resolves to .*elsewhere.*, outside .*out"):
        write_prediction(out, TOKEN, labels)
    assert not any(elsewhere.iterdir()) and not (out / "surroundocc").exists()
    write_prediction(tmp_path / "fine", TOKEN, labels)
    assert (tmp_path / "fine" / "dense" / f"{TOKEN}.npy").is_file()
