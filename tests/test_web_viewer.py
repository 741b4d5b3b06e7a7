"""The web viewer (`coocc viz rerun --serve`) renders a recording in a browser: headless
Chromium (software rendering) screenshots it, and the 3D view shows the data. Skipped
where no Chromium is installed (a system package, e.g. Debian's ``chromium``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from coocc.labels import NUSCENES_CLASSES, NUSCENES_PALETTE
from coocc.scene_frames import SceneFrame, VoxelGrid
from tests.browser import CHROMIUM, free_port, screenshot


@pytest.mark.slow
@pytest.mark.skipif(CHROMIUM is None, reason="no Chromium to render the web viewer")
def test_the_web_viewer_draws_the_recording(tmp_path: Path) -> None:
    pytest.importorskip("rerun")
    pytest.importorskip("websocket")
    from PIL import Image

    from coocc.scene_recording import serve_recording

    gt = np.zeros((40, 40, 8), np.uint8)
    gt[:, :, 0] = 11  # a road, in driveable_surface's magenta
    gt[18:22, 18:22, 1:4] = 4  # a car
    frame = SceneFrame("f", VoxelGrid(0.5, (-10.0, -10.0, -2.0, 10.0, 10.0, 2.0)),
                       NUSCENES_CLASSES, NUSCENES_PALETTE, np.zeros((0, 5), np.float32), (),
                       gt, gt)  # fmt: skip
    shot = tmp_path / "viewer.png"
    serve_recording([frame], web_port=free_port(), ready=lambda url: screenshot(url, shot))
    pixels = np.asarray(Image.open(shot).convert("RGB")).astype(np.int32)
    assert pixels.std() > 10, "the screenshot is blank"
    r, g, b = pixels[..., 0], pixels[..., 1], pixels[..., 2]
    assert int(((r > 150) & (b > 150) & (g < 100)).sum()) > 100, "no road in the 3D view"
