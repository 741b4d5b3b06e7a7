"""Readers and writers of the on-disk formats, each checked against its spec."""
