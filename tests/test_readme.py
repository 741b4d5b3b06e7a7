"""The README's demo numbers name the generator version they were measured on: a change
of the synthetic generator (``GENERATOR_VERSION``) flags them until they are measured
again with ``make demo``."""

from __future__ import annotations

import re
from pathlib import Path

from coocc.synth.sample import GENERATOR_VERSION

README = Path(__file__).parent.parent / "README.md"


def test_the_demo_table_was_measured_on_this_generator():
    text = README.read_text()
    found = re.findall(r"synthetic generator version (\d+)", text)
    assert found, "the README's demo table must name the generator version it measured"
    assert {int(v) for v in found} == {GENERATOR_VERSION}, (
        f"the README's demo numbers were measured on generator version {found}, the code "
        f"is at {GENERATOR_VERSION}: run `make demo` and update them"
    )
