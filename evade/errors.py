"""Errors a user can act on.

Every error raised on purpose by evade derives from :class:`EvadeError`. Its message is one line
that names the file, channel, byte offset, row or key that is wrong and what was expected; the CLI
prints it without a traceback (unless ``--debug``) and exits with :attr:`EvadeError.exit_code`.
"""

from __future__ import annotations


class EvadeError(Exception):
    """A runtime error caused by the input (exit code 1)."""

    exit_code = 1


class ConfigError(EvadeError):
    """A usage or configuration error: bad option, profile key, gates file (exit code 2)."""

    exit_code = 2


class ProfileError(ConfigError):
    """A profile that does not validate: unknown key, wrong type, missing signal."""


class FormatError(EvadeError):
    """Bytes that cannot be decoded as the format they claim to be (names file and offset)."""


class DataError(EvadeError):
    """Decoded data that cannot serve the requested stage (e.g. no IMU table for navigation)."""


class GateFailure(EvadeError):
    """Quality gates failed (exit code 3)."""

    exit_code = 3


class BatchPartialFailure(EvadeError):
    """Some drives of a batch could not be replayed (exit code 4)."""

    exit_code = 4


class CovarianceError(EvadeError):
    """A filter's covariance failed the debug check (debug.check_covariance): not finite, not
    symmetric or not positive definite; names the stage, the time and the property."""
