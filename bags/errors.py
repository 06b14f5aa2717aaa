"""The bag decoder's error, importable without the decoder (and its ``rosbags`` dependency):
what the trainer catches whatever its data source."""

from __future__ import annotations


class BagError(RuntimeError):
    """A bag that cannot be decoded; the message names it and says why."""
