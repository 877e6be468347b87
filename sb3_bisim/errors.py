"""The package's named errors: bad input (a file, a folder, an argument) raises one of these, never a traceback.

Each message says the file, the key or field, what was expected and what was found. The CLI prints them on one
line; library users can catch :class:`SB3BisimError` (or the built-in base each one also has).
"""

from __future__ import annotations


class SB3BisimError(Exception):
    """Base of the package's named errors."""


class DatasetError(SB3BisimError, ValueError):
    """A dataset file, folder or array that is not what was expected."""


class UnsafeFileError(SB3BisimError, ValueError):
    """A file that would run code (pickle) when loaded, refused; the message says how to opt in."""


class ModelFileError(SB3BisimError, ValueError):
    """A model, encoder or checkpoint file that is not readable or not ours."""


class OutputExistsError(SB3BisimError, FileExistsError):
    """An output that must not be overwritten already exists."""


class TrainingDivergedError(SB3BisimError, FloatingPointError):
    """A loss or a weight became NaN or infinite during training: the run stops, naming the step."""


__all__ = ["DatasetError", "ModelFileError", "OutputExistsError", "SB3BisimError", "TrainingDivergedError",
           "UnsafeFileError"]
