"""The package's exceptions. Every user-facing error names the file or setting and the problem."""

from __future__ import annotations


class PhotolocError(Exception):
    """Base class of all errors photoloc raises on purpose."""


class DataError(PhotolocError, ValueError):
    """Bad input data: a missing or corrupt file, a non-rigid or NaN pose, an empty split, a size mismatch.

    The message starts with the offending path where there is one.
    """

    def __init__(self, message: str, path: object | None = None):
        self.path = path
        super().__init__(f"{path}: {message}" if path is not None else message)


class ConfigError(PhotolocError, ValueError):
    """A bad setting, preset, override or checkpoint."""


class Interrupted(PhotolocError):
    """A training run stopped by SIGINT/SIGTERM after writing its checkpoint. `exit_code` is 128 + the signal
    number (130 for SIGINT, 143 for SIGTERM), what the CLI exits with."""

    def __init__(self, message: str, signum: int):
        self.signum = signum
        self.exit_code = 128 + signum
        super().__init__(message)
