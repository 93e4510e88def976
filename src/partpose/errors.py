"""Error types raised for bad user input. Messages name the offending file/field."""


class PartposeError(Exception):
    """Base class for all partpose errors that are meant to be shown to a user."""


class InputError(PartposeError, ValueError):
    """Bad user input: corrupt file, wrong units, NaN intrinsics, malformed CSV, empty mask, ..."""


class FormatError(InputError):
    """A file does not follow the expected format; the message names path (and line)."""

    def __init__(self, path, message, line=None):
        self.path = str(path)
        self.line = line
        where = f"{path}:{line}" if line is not None else f"{path}"
        super().__init__(f"{where}: {message}")
