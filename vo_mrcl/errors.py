"""The one exception hierarchy of vo_mrcl.

Every error a user can cause derives from :class:`VoMrclError`. Messages are one line and name
the file, topic or field at fault and what to do about it; the CLI prints them and exits 2.
Anything else that escapes is a bug (exit 1).
"""

from __future__ import annotations


class VoMrclError(Exception):
    """Base of every user-facing error."""


class ScenarioError(VoMrclError):
    """A scenario TOML file is missing a key, has a wrong type or an inconsistent value."""


class LogError(VoMrclError):
    """An MCAP log cannot be read, or a message in it breaks the log-format contract."""


class LogWriteError(VoMrclError):
    """An output could not be written (disk full, permission, output exists)."""


class FrontEndError(VoMrclError):
    """An image cannot be processed (wrong size or encoding for the scenario's camera)."""


class ConversionError(VoMrclError):
    """A bag, a dataset folder or a converter option cannot be turned into a vo_mrcl log."""


class EstimationError(VoMrclError):
    """The estimator cannot produce a result for the given data (e.g. nothing observable)."""
