"""Errors that mean "the user's input is wrong": the CLI prints them on one line, exit 2."""


class InputError(Exception):
    """Bad input: a missing file, a malformed line, an invalid id or name."""
