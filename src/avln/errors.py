"""The errors a user's input raises: avln prints them as one line and exits with status 2 (``avln.cli``).

Kept apart so that every layer (mechanisms, models, loaders, commands) can raise them without importing the
navigation-graph module for an exception.
"""

from __future__ import annotations


class DataError(ValueError):
    """Bad or missing input data; the message names the file and the item.

    Everything a user typed or pointed at (a file, a directory, a name, a value) that is wrong raises this,
    and ``avln`` prints it as a one-line error (exit status 2); any other exception is a bug and keeps its
    traceback. A ``ValueError``, so callers that catch bad values keep working.
    """


class MissingDataError(DataError, FileNotFoundError):
    """An input file or directory that does not exist (also a ``FileNotFoundError``, for callers that
    catch that)."""
