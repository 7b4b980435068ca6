"""Domain errors. Each names what was wrong (file, line, field) so the CLI and services can say it."""

from __future__ import annotations


class VPRError(Exception):
    """Base class: a clear message plus where the bad input was."""

    def __init__(self, message: str, *, source: str | None = None, line: int | None = None, field: str | None = None):
        self.message = message
        self.source = source
        self.line = line
        self.field = field
        super().__init__(self.describe())

    def describe(self) -> str:
        where = []
        if self.source:
            where.append(str(self.source) + (f":{self.line}" if self.line is not None else ""))
        if self.field:
            where.append(f"field '{self.field}'")
        return ": ".join([*where, self.message])


class InputError(VPRError):
    """Bad user input: unreadable image, missing column, out-of-range value."""


class ModelMismatchError(VPRError):
    """Descriptors or galleries from different model ids were about to be mixed."""


class CorruptFileError(VPRError):
    """A stored file (index, descriptors, manifest) could not be read back."""


class NotFoundError(VPRError):
    """A named city, version, item or model does not exist."""
