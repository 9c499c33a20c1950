"""Errors that mean "the user's input is wrong": the CLI prints them on one line, exit 2."""


class InputError(Exception):
    """Bad input: a missing file, a malformed line, an invalid id or name."""


class MissingStageError(InputError):
    """A stage runs before the stage whose results it needs (exit 2, like bad input)."""


class DegenerateError(Exception):
    """Data computed on the way that a step cannot use (a sub-model whose cameras all sit at one
    point): the step drops that item and counts it; never the user's input."""
