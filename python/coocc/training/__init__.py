"""Training: the loop, checkpoints, the resumable sampler, and distributed helpers."""
