"""Where the nusc-sim test bed (docs/design.md §10) keeps its files beyond the nuScenes
layout, relative to the index's folder: the key frame's panoptic point labels, the object
boxes, the per-pixel classes of every camera image (the oracle camera) and the Occ3D-style
visibility masks beside each GT file."""

from __future__ import annotations


def panoptic_path(token: str) -> str:
    """nuScenes-panoptic's file of a key frame's point labels."""
    return f"panoptic/{token}_panoptic.npz"


def boxes_path(token: str) -> str:
    """The key frame's object boxes with their LiDAR and camera counts."""
    return f"annotations/{token}_boxes.npz"


def semantic_path(image_path: str) -> str:
    """The per-pixel class image (uint8 PNG, 0 sky) beside ``samples/CAM/x.png``."""
    return "semantic/" + image_path.removeprefix("samples/")


def masks_path(occ_path: str) -> str:
    """The Occ3D-style masks file (``mask_lidar``, ``mask_camera``) beside a GT file."""
    return occ_path.removesuffix(".npy") + "_masks.npz"
