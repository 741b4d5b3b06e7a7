"""coocc.peak_memory: the resident memory a piece of work adds."""

import json
import subprocess
import sys

# In a fresh process: one that ran other tests holds freed memory resident, which a new
# allocation reuses without the resident size growing.
SCRIPT = """
import json
import numpy as np
from coocc.peak_memory import peak_mb, reset_peak
before = reset_peak()
block = np.ones(64 * 1024 * 1024 // 8)  # 64 MB, touched
added = peak_mb() - before
del block
below = 0
for _ in range(50):  # freeing and allocating around the reset: never a negative peak
    mark = reset_peak()
    below += peak_mb() < mark
print(json.dumps({"added": added, "below": below}))
"""


def test_an_allocation_shows_in_the_peak_and_the_peak_never_lies_below_the_mark():
    out = subprocess.run([sys.executable, "-c", SCRIPT], check=True, capture_output=True, text=True)
    result = json.loads(out.stdout)
    assert result["added"] >= 60 and result["below"] == 0
