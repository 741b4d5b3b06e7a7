"""The LiDAR sparsity diagnostic against the sensor's detection threshold P_min: the share
of camera-visible object voxels with no return of any sweep within one voxel, on the
first four scenes of the test bed's train split (seeds 1000–1003), the audit's definition.

    .venv/bin/python docs/results/testbed/lidar_threshold.py
"""

import dataclasses

import numpy as np

from coocc.synth.presets import generate, preset
from coocc.synth.sim_scene import OBJECTS


def unseen_share(cfg, seeds):
    lo, vs = np.array(cfg.target.pc_range[:3]), cfg.target.voxel_size
    visible = unseen = 0
    for seed in seeds:
        s = generate(seed, cfg)
        hit = np.zeros(s.occupancy.shape, bool)
        for sweep in s.sweeps:
            idx = np.floor((sweep.points[:, :3] - lo) / vs).astype(int)
            idx = idx[np.all((idx >= 0) & (idx < hit.shape), axis=1)]
            hit[tuple(idx.T)] = True
        near = hit.copy()
        for axis in range(3):
            for step in (-1, 1):
                near |= np.roll(hit, step, axis=axis)
        objects = np.isin(s.occupancy, OBJECTS) & s.mask_camera
        visible += int(objects.sum())
        unseen += int((objects & ~near).sum())
    return unseen / visible


base = preset("nusc-sim")
print("| P_min | a 10 % Lambertian target at normal incidence returns out to | share |")
print("|---|---|---|")
for p_min in (0.001, 0.004, 0.02, 0.1):
    cfg = dataclasses.replace(base, lidar=dataclasses.replace(base.lidar, min_power=p_min))
    reach = base.lidar.reference_range * np.sqrt(0.1 / p_min)
    print(f"| {p_min:g} | {reach:.0f} m | {unseen_share(cfg, range(1000, 1004)):.3f} |")
