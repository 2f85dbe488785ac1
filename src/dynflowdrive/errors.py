"""What the command line shows as a one-line error (exit 2) and what it shows as a bug (a traceback).

A :class:`UserError` is about the user's input or the state of their files: a config field, a data folder,
a checkpoint, an output path. Its message names that input and what was expected. Every other exception
is a fault of the package and keeps its traceback. This module imports nothing of the package, so every
layer may raise these.
"""

from __future__ import annotations


class UserError(ValueError):
    """Bad input or misuse: one line naming the file, folder or field and what was expected."""


class MissingInputError(UserError, FileNotFoundError):
    """A file or folder the user named (or a default path) does not exist."""


class MissingDependencyError(UserError, ImportError):
    """A setting needs an optional dependency that is not installed (its message names the extra)."""


class OutputError(UserError):
    """An output path holds something this package did not make, another process is writing it, or it cannot
    be written; nothing at the path was changed."""


class Interrupted(KeyboardInterrupt):
    """Ctrl-C, with what the user can do next (``str(error)``); the CLI prints it on one line, exit 130."""


class DatasetError(UserError):
    """A dataset folder is missing, of another format, incomplete or corrupted."""


class CheckpointError(UserError):
    """A checkpoint file is truncated, corrupted, pickled, or does not fit its config."""
