"""The project's expected error types, in one place at the bottom of the package.

Each is a ``ValueError`` subclass for a problem with the *inputs* (files, configs, checkpoints),
reported as a one-line message by the command-line entry points, as opposed to a bug:

* :class:`DataError`: a dataset file that is missing or does not have the expected content.
* :class:`ConfigError`: a config file, key or value that does not fit the typed config
  (defined in :mod:`sibcl_fg.config`, the other bottom-floor module, re-exported here).

Error types still defined higher up (not importable from here without an upward import):
``CheckpointError`` (:mod:`sibcl_fg.checkpoint`), ``OutputError`` (:mod:`sibcl_fg.outputs`),
``VGGWeightsError`` (:mod:`sibcl_fg.models.vgg`) and ``SatelliteCoverageError``, a
:class:`DataError` (:mod:`sibcl_fg.data.satmap`).

This module imports nothing from the package but :mod:`sibcl_fg.config`; every layer may
import it (see ``docs/ARCHITECTURE.md``).
"""

from __future__ import annotations

from sibcl_fg.config import ConfigError


class DataError(ValueError):
    """A dataset file that is missing or does not have the expected content."""


__all__ = ["ConfigError", "DataError"]
