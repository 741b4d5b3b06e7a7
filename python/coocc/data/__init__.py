"""Datasets: readers and writers of the field's formats (docs/design.md §4), label tables."""

from coocc.data.errors import DataFormatError

__all__ = ["DataFormatError"]
