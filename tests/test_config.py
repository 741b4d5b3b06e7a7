"""The typed configuration: presets, derived values, overrides, and errors."""

import json
from pathlib import Path

import pytest

from coocc.config import (
    OWN_PRESETS,
    PRESET_SOURCES,
    PRESETS,
    ConfigError,
    dump_config,
    load_config,
    parse_override,
)


def test_presets_validate_and_derive_the_papers_grids():
    assert set(PRESETS) == {
        "tiny-synth",
        "occ3d-tiny",
        "kitti-tiny",
        "nusc-sim",
        "nusc-r50-256x704",
        "nusc-r50-896x1600",
        "nusc-r101-896x1600",
        "nusc-r101-896x1600-cam",
        "nusc-lidar",
        "openocc-r101",
        "occ3d-r50-256x704",
        "kitti-r50",
        "kitti-r50-authors",
        "openocc-mconet",
        "nusc-sim-paper",
    }
    c = load_config("nusc-r101-896x1600")
    assert c.grid.occ_shape == (200, 200, 16)
    assert c.fused_shape == (100, 100, 8) and c.fused_voxel_size == 1.0
    assert c.camera.num_depth_bins == 112 and c.render_range == (2.0, 58.0)
    assert c.lidar_sparse_shape == (800, 800, 64) and c.lidar_stride == 8
    assert (c.fusion.kind, c.fusion.k, c.camera.channels) == ("gsfusion", 2, 128)
    assert (c.optim.lr, c.optim.weight_decay, c.optim.milestones) == (1e-4, 0.01, (20, 23))
    o = load_config("openocc-r101")
    assert o.grid.occ_shape == (512, 512, 40) and o.decoder.cascade_ratio == 4
    assert o.fused_shape == (128, 128, 10)
    q = load_config("occ3d-r50-256x704")
    assert q.grid.occ_shape == (200, 200, 16) and q.grid.num_classes == 17
    assert q.fused_shape == (100, 100, 8) and q.lidar_sparse_shape == (800, 800, 64)
    k = load_config("kitti-r50")
    assert k.grid.occ_shape == (256, 256, 32) and k.grid.num_classes == 19
    assert (k.optim.epochs, k.optim.milestones) == (30, (20, 25))


def test_paper_presets_carry_the_authors_recipe_and_cite_it():
    for name in set(PRESETS) - set(OWN_PRESETS) - {"openocc-mconet"}:
        c = load_config(name)
        assert name in PRESET_SOURCES
        assert c.decoder.kind == "openoccupancy" and c.decoder.fine_topk == 15_000
        # Occ3D has no published class counts: its weights come from the training split.
        weights = "inverse_log_frequency" if c.grid.dataset == "occ3d" else "official"
        assert (c.loss.class_weights, c.loss.normalise) == (weights, True)
        assert c.optim.global_batch == 8 and c.camera.pretrained in ("imagenet",)
        assert (
            c.lidar.encoder == ("second" if name == "nusc-lidar" else "sparse")
            or not c.lidar.enabled
        )
    assert load_config("nusc-r101-896x1600-cam").branch == "camera"
    lidar = load_config("nusc-lidar")
    assert lidar.branch == "lidar" and not lidar.decoder.refine
    assert load_config("tiny-synth").decoder.kind == "light"
    assert load_config("tiny-synth").lidar.encoder == "pooled"


def test_overrides_are_typed_and_nested():
    c = load_config(
        "tiny-synth",
        [
            "fusion.k=3",
            "fusion.activation=sigmoid",
            "camera.enabled=false",
            "optim.milestones=[5, 8]",
        ],
    )
    assert c.fusion.k == 3 and c.fusion.activation == "sigmoid"
    assert c.branch == "lidar" and c.optim.milestones == (5, 8)
    assert parse_override("a.b=1.5") == (["a", "b"], 1.5)
    assert parse_override("name=hello") == (["name"], "hello")


def test_unknown_keys_list_the_valid_ones():
    with pytest.raises(
        ConfigError,
        match=r"unknown key\(s\) \['kk'\] in FusionConfig; valid keys: "
        r"\['activation', 'k', 'kind', 'radius', 'reduce', 'shared_gate', 'two_way'\]",
    ):
        load_config("tiny-synth", ["fusion.kk=3"])
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['fuson'\] in CoOccConfig"):
        load_config("tiny-synth", ["fuson.k=3"])


@pytest.mark.parametrize(("override", "key"), [
    ("decoder.cascade_ratio=3", "decoder.cascade_ratio"),
    ("lidar.voxel_size=0.3", "lidar.voxel_size"),
    ("camera.depth_bins=[2, 58, 0.75]", "camera.depth_bins"),
    ("fusion.kind=attention", "fusion.kind"),
    ("optim.milestones=[100]", "optim.milestones"),
])  # fmt: skip
def test_inconsistent_values_name_the_key(override, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load_config("nusc-r50-256x704", [override])


def test_both_branches_off_is_an_error():
    with pytest.raises(ConfigError, match="at least one branch"):
        load_config("tiny-synth", ["camera.enabled=false", "lidar.enabled=false"])


def test_files_start_from_a_preset_and_round_trip(tmp_path):
    toml = tmp_path / "run.toml"
    toml.write_text('preset = "nusc-r50-256x704"\n[fusion]\nkind = "weighted"\n')
    c = load_config(toml)
    assert c.fusion.kind == "weighted" and c.camera.backbone == "resnet50"
    dumped = tmp_path / "cfg.json"
    dumped.write_text(dump_config(c))
    assert load_config(dumped) == c
    bad = tmp_path / "bad.toml"
    bad.write_text('preset = "nusc-r9"\n')
    with pytest.raises(ConfigError, match="preset: unknown"):
        load_config(bad)
    with pytest.raises(ConfigError, match="not a preset"):
        load_config("nope")
    assert json.loads(dump_config(c))["name"] == "nusc-r50-256x704"


def test_a_config_key_is_checked_when_it_is_written() -> None:
    from coocc.config import ConfigKey, config_keys

    key = ConfigKey("camera.depth_topk")
    cfg = load_config("nusc-sim")
    assert key.of(cfg) == cfg.camera.depth_topk == 4
    dumped = json.loads(dump_config(cfg))
    assert key.of_dict(dumped) == 4
    key.remove_from(dumped)
    assert "depth_topk" not in dumped["camera"] and "channels" in dumped["camera"]
    keys = config_keys("train.seed", "grid.pc_range")
    assert [str(k) for k in keys] == ["train.seed", "grid.pc_range"]
    for bad, message in (
        ("camera.depth_topc", r"camera has no key 'depth_topc'; its keys: \["),
        ("kamera.x", r"the config has no key 'kamera'"),
        ("camera", r"names a section, not a value"),
        ("name.x", r"'name' is a value, not a section"),
    ):
        with pytest.raises(ConfigError, match=message):
            ConfigKey(bad)


def test_every_row_of_every_table_resolves_against_tiny_synth() -> None:
    from coocc.experiments.runner import Experiment
    from coocc.experiments.tables import TABLES, Row

    x = Experiment(base="tiny-synth", data=Path("data"), out=Path("out"), runs=Path("runs"),
                   data_miscalib=Path("data-miscalib"))  # fmt: skip
    for table in TABLES.values():
        for row in table.rows:
            cfg = x.config(row, 0)
            assert cfg.train.seed == 0, (table.name, row.label)
    with pytest.raises(ConfigError, match="fusion has no key 'kk'"):
        Row("typo", ("fusion.kk=3",))
