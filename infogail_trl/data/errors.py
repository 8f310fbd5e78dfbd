"""Errors raised when a demonstration file cannot be read as the format promises.

Every error names the file and what is wrong. All of them are :class:`DemoFormatError`, a
:class:`ValueError`, so ``except DemoFormatError`` catches any bad-input case.

Example:
    >>> from infogail_trl.data import DemoFormatError, DemoIntegrityWarning, DemoTruncatedError
    >>> issubclass(DemoTruncatedError, DemoFormatError) and issubclass(DemoFormatError, ValueError)
    True
    >>> issubclass(DemoIntegrityWarning, UserWarning)
    True
"""

from __future__ import annotations

import os

__all__ = [
    "DemoCorruptError",
    "DemoFormatError",
    "DemoIntegrityWarning",
    "DemoSchemaError",
    "DemoTruncatedError",
    "DemoTruncatedWarning",
    "DemoVersionError",
    "NotADemoFileError",
]


class DemoFormatError(ValueError):
    """A demonstration file is not what the format (``docs/demo_format.md``) promises.

    Args:
        path: the file.
        problem: what is wrong, in words.
    """

    def __init__(self, path: str | os.PathLike[str], problem: str) -> None:
        self.path = os.fspath(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")

    def __reduce__(self):  # keep the two-argument constructor picklable (multiprocessing)
        return (type(self), (self.path, self.problem))


class NotADemoFileError(DemoFormatError):
    """Not an MCAP file (bad magic, empty), or an MCAP file without the infogail metadata."""


class DemoTruncatedError(DemoFormatError):
    """The file ends early (its writer died or the copy was cut): no MCAP footer."""


class DemoCorruptError(DemoFormatError):
    """Damaged content: a CRC mismatch, a malformed record, a missing or misplaced step."""


class DemoSchemaError(DemoFormatError):
    """A key, dtype or shape that disagrees with the file's declarations (or is not in it)."""


class DemoVersionError(DemoFormatError):
    """The file's ``format_version`` is missing, malformed, or newer than this reader."""


class DemoIntegrityWarning(UserWarning):
    """Data that a file cannot vouch for: it loaded, but the file offers no check that it is right
    (a chunk without CRC in a file without data-section CRC), or episodes may be missing (gaps in
    the episode indices of a file that another program wrote)."""


class DemoTruncatedWarning(UserWarning):
    """A truncated file was read: its complete episodes were kept, the rest was lost."""
