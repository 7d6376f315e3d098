"""The project's error types that every layer may raise (this module imports nothing of the project).

`ConfigError` lives here, not in `config.py`, so that the command line can name it without importing the
config's dataclasses — which import the model modules (`tpsdrive --help` stays fast).
"""

from __future__ import annotations


class ConfigError(ValueError):
    """A bad config file, key or value (the message is one line)."""


class DatasetError(ValueError):
    """A dataset file is missing or malformed; the message is one line naming the file and what was expected."""


__all__ = ["ConfigError", "DatasetError"]
