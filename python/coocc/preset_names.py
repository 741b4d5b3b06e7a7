"""The presets' names in a module the command's ``--help`` can import without the config
machinery (:mod:`coocc.config` checks that they are its presets, in its order)."""

PRESET_NAMES = (
    "tiny-synth", "occ3d-tiny", "kitti-tiny", "nusc-sim", "nusc-sim-paper",
    "nusc-r50-256x704", "nusc-r50-896x1600", "nusc-r101-896x1600", "nusc-r101-896x1600-cam",
    "nusc-lidar", "openocc-r101", "openocc-mconet", "occ3d-r50-256x704", "kitti-r50",
    "kitti-r50-authors",
)  # fmt: skip
