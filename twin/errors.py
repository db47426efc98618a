"""Errors that the CLI reports as one line on stderr with a non-zero exit."""


class InputError(Exception):
    """Bad user input: a missing path, unreadable media, malformed calibration, ..."""
