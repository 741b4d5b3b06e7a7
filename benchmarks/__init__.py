"""Benchmarks: coocc side by side with its peers, in one process, as ratios."""
