"""The errors of tri_node's bag I/O: one kind per layer, as rosbags has them."""

from __future__ import annotations

__all__ = ["BagError", "ReaderError", "WriterError"]


class BagError(Exception):
    """A bag cannot be read or written: missing, truncated, corrupt, or lacking a topic."""


class ReaderError(BagError):
    """A bag cannot be read: missing, not a bag, truncated, corrupt, or lacking a topic."""


class WriterError(BagError):
    """A bag cannot be written: it exists, its directory is missing, or a message is rejected."""
