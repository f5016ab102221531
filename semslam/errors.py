"""User-facing errors.

Every error a user can cause by bad input (a missing file, a wrong config key, an absurd
matrix) is a ``SemslamError`` whose message is one line naming the culprit. Entry points
catch it and print ``<prog>: error: <message>`` with a non-zero exit, never a traceback.
"""


class SemslamError(Exception):
    """Base of all errors caused by bad input or settings; the message is one line."""


class DatasetError(SemslamError):
    """A dataset cannot be found, read or is inconsistent."""


class ConfigError(SemslamError):
    """A configuration file or override is invalid."""
