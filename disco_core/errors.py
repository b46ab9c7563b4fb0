"""One error hierarchy for the whole product (DESIGN.md, "Errors").

Every message says what was wrong, where (file, view, frame) and what to do.
"""
from __future__ import annotations


class DiscoError(Exception):
    """Root of all errors raised on bad input or failed processing."""

    def __init__(self, what: str, where: str | None = None, fix: str | None = None):
        self.what, self.where, self.fix = what, where, fix
        msg = what
        if where:
            msg = f"{where}: {msg}"
        if fix:
            msg = f"{msg} — {fix}"
        super().__init__(msg)


class InputError(DiscoError):
    """A file or argument given by the user is malformed."""


class SchemaError(InputError):
    """A manifest, scene or bundle has an unknown version or missing/invalid fields."""


class MeshError(InputError):
    """A mesh is degenerate, non-manifold or otherwise unusable."""


class FrameError(InputError):
    """An image frame is missing, truncated, of wrong size or holds NaN/Inf."""


class ProcessingError(DiscoError):
    """A processing step could not produce a valid result."""
