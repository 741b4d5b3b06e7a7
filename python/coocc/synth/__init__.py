"""Synthetic multi-sensor driving scenes: a procedural label volume (:mod:`.scene`) and
the sensors that see it by ray casting (:mod:`.sensors`)."""
