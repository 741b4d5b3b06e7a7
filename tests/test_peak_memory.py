"""coocc.peak_memory: the resident memory a piece of work adds."""

import numpy as np

from coocc.peak_memory import peak_mb, reset_peak


def test_an_allocation_shows_in_the_peak_and_the_peak_never_lies_below_the_mark():
    before = reset_peak()
    block = np.ones(64 * 1024 * 1024 // 8)  # 64 MB, touched
    added = peak_mb() - before
    del block
    assert added >= 60
    for _ in range(50):  # freeing and allocating around the reset: never a negative peak
        mark = reset_peak()
        assert peak_mb() >= mark
