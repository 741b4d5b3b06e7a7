"""Visualisations: orientation of the BEV, the depth ramp, and `coocc viz sample`."""

import numpy as np
from click.testing import CliRunner
from PIL import Image

from coocc.cli import main
from coocc.labels import NUSCENES_PALETTE
from coocc.synth.presets import preset
from coocc.synth.sample import make_sample
from coocc.synth.writers import write_nuscenes
from coocc.viz import bev, depth_colours, voxel_view


def test_bev_puts_forward_up_and_left_left():
    occ = np.zeros((10, 10, 4), np.uint8)
    occ[9, 5, 0] = 4  # far ahead (+x), car
    occ[5, 9, 2] = 16  # to the left (+y), vegetation, above the free cells
    occ[2, 2, 1] = 255  # ignore is not drawn
    img = bev(occ)
    assert tuple(img[0, 4]) == tuple(NUSCENES_PALETTE[4])  # top row
    assert tuple(img[4, 0]) == tuple(NUSCENES_PALETTE[16])  # left column
    assert tuple(img[7, 7]) == (30, 30, 30)


def test_depth_ramp_is_monotone_from_red_to_blue():
    c = depth_colours(np.array([0.0, 30.0, 60.0, 100.0]))
    assert c[0, 0] > c[0, 2] and c[2, 2] > c[2, 0] and (c[2] == c[3]).all()


def test_voxel_view_draws_solid_voxels():
    occ = np.zeros((40, 40, 8), np.uint8)
    occ[:, :, 0] = 11
    img = voxel_view(occ, 0.5, [-10, -10, -2, 10, 10, 2], size=(60, 80))
    assert img.shape == (60, 80, 3)
    road = NUSCENES_PALETTE[11].astype(int)
    assert (np.abs(img.astype(int) - road).sum(-1) < 200).mean() > 0.2


def test_cli_viz_sample(tmp_path):
    write_nuscenes(tmp_path / "d", [make_sample(30, preset("nusc-tiny", sweeps=1))])
    res = CliRunner().invoke(
        main,
        [
            "viz",
            "sample",
            "--data",
            str(tmp_path / "d"),
            "--split",
            "train",
            "--out",
            str(tmp_path / "png"),
        ],
    )
    assert res.exit_code == 0, res.output
    img = np.asarray(Image.open(tmp_path / "png" / "synth00000030.png"))
    assert img.shape == (660, 960, 3) and img.std() > 20
