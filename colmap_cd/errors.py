"""Errors that mean "the user's input is wrong": the CLI prints them on one line, exit 2."""

from __future__ import annotations

from pathlib import Path


class InputError(Exception):
    """Bad input: a missing file, a malformed line, an invalid id, name or flag value.

    ``path``, ``line`` and ``flag`` say where, and are formatted once, before the message:
    ``PATH:LINE: message`` or ``--flag message``."""

    def __init__(self, message: str, *, path: str | Path | None = None, line: int | None = None,
                 flag: str | None = None):
        self.message, self.path, self.line, self.flag = message, path, line, flag
        super().__init__(self.formatted())

    def formatted(self) -> str:
        where = "" if self.path is None else f"{self.path}:" + ("" if self.line is None else f"{self.line}:")
        what = self.message if self.flag is None else f"{self.flag} {self.message}"
        return f"{where} {what}" if where else what


class MissingStageError(InputError):
    """A stage runs before the stage whose results it needs (exit 2, like bad input)."""


class StorageError(Exception):
    """The workspace cannot take more writes (a full disk or quota, a read-only filesystem, no
    permission): what was committed stays; the CLI says so on one line, exit 1."""

    def __init__(self, message: str, *, path: str | Path | None = None):
        self.message, self.path = message, path
        super().__init__(f"{path}: {message}" if path is not None else message)


class WorkerDiedError(Exception):
    """A worker process ended in the middle of the work (killed, most often by the kernel's
    out-of-memory killer, or aborted): one of the local pool, or dask's workers for one unit as
    many times as its scheduler allows. What was committed stays; the CLI says so on one line,
    exit 3."""


class DegenerateError(Exception):
    """Data computed on the way that a step cannot use (a sub-model whose cameras all sit at one
    point): the step drops that item and counts it; never the user's input."""
