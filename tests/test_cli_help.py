"""What a new user finds from the command itself: every option explained, the presets
listed, and a preset's resolved configuration printed."""

from __future__ import annotations

import json

import click
from click.testing import CliRunner

from coocc.cli import main
from coocc.config import PRESETS, dump_config, load_config


def _options(cmd: click.Command, path: tuple[str, ...] = ()):
    for p in cmd.params:
        if isinstance(p, click.Option):
            yield path, p
    if isinstance(cmd, click.Group):
        for name, sub in cmd.commands.items():
            yield from _options(sub, (*path, name))


def test_every_option_of_every_command_has_help_text() -> None:
    missing = [f"{' '.join(path)} {p.opts[0]}" for path, p in _options(main)
               if not (p.help or "").strip()]  # fmt: skip
    assert not missing, missing


def test_train_help_lists_every_preset() -> None:
    text = CliRunner().invoke(main, ["train", "--help"], terminal_width=400).output
    for name in PRESETS:
        assert name in text, name
    assert "data.workers" in text


def test_config_show_prints_the_resolved_config_with_overrides() -> None:
    res = CliRunner().invoke(main, ["config", "show", "nusc-sim", "--set", "fusion.k=3"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.output) == json.loads(
        dump_config(load_config("nusc-sim", ["fusion.k=3"]))
    )
    bad = CliRunner().invoke(main, ["config", "show", "nusc-sim", "--set", "fusion.kk=3"])
    assert bad.exit_code == 1 and "unknown key(s) ['kk']" in bad.output
    assert "Traceback" not in bad.output


def test_config_list_names_every_preset_and_its_source() -> None:
    res = CliRunner().invoke(main, ["config", "list"])
    assert res.exit_code == 0, res.output
    lines = res.output.splitlines()
    assert [line.split()[0] for line in lines] == list(PRESETS)
    assert all(len(line.split()) > 4 for line in lines)


def test_a_split_written_without_a_seed_never_repeats_another_split_s_scenes(tmp_path) -> None:
    from coocc.cli import SEEDS_PER_SPLIT, default_synth_seed

    starts = [default_synth_seed(s) for s in ("train", "val", "test", "calib", "night")]
    assert starts[:3] == [0, 1_000_000, 2_000_000]
    assert len({s // SEEDS_PER_SPLIT for s in starts}) == len(starts)  # disjoint ranges
    for split in ("train", "val"):
        res = CliRunner().invoke(main, ["synth", "--out", str(tmp_path), "--samples", "1",
                                        "--split", split])  # fmt: skip
        assert res.exit_code == 0, res.output
    tokens = [
        json.loads((tmp_path / f"index_{s}.json").read_text())["samples"][0]["token"]
        for s in ("train", "val")
    ]
    assert tokens[0] != tokens[1]
