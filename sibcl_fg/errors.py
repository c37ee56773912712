"""The project's expected error types, in one place at the bottom of the package.

Each is a ``ValueError`` subclass for a problem with the *inputs* (files, configs, checkpoints,
output folders), reported as a one-line message by the command-line entry points (exit 2), as
opposed to a bug. ``SatelliteCoverageError`` (:mod:`sibcl_fg.data.satmap`) is a
:class:`DataError` that carries the coverage it found.

This module imports nothing from the package; every floor may import it
(see ``docs/ARCHITECTURE.md``).
"""

from __future__ import annotations


class DataError(ValueError):
    """A dataset file that is missing or does not have the expected content."""


class ConfigError(ValueError):
    """A config file, key or value that does not fit the typed config."""


class CheckpointError(ValueError):
    """A checkpoint that is missing, unreadable, or does not fit the model config."""


class OutputError(ValueError):
    """An output folder that cannot be written as asked (it holds another run, ...)."""


class VGGWeightsError(ValueError):
    """Pretrained VGG weights that are missing or do not fit the encoder."""


EXPECTED_ERRORS = (DataError, ConfigError, CheckpointError, OutputError, VGGWeightsError)
"""The errors a command reports in one line without a traceback."""

__all__ = [
    "EXPECTED_ERRORS",
    "CheckpointError",
    "ConfigError",
    "DataError",
    "OutputError",
    "VGGWeightsError",
]
