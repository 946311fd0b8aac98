"""Exceptions for failures a user can act on.

Every user-facing failure is a :class:`ClnerfError`; the CLI prints its message
(no traceback unless ``--debug``) and exits with :attr:`exit_code`.
"""


class ClnerfError(Exception):
    """A failure with a message meant for the user."""

    exit_code = 1


class UsageError(ClnerfError):
    """Bad command-line arguments or out-of-range option values."""

    exit_code = 2


class DataError(ClnerfError):
    """A dataset, image or checkpoint file that cannot be used as given."""

    exit_code = 2


class DeviceError(ClnerfError):
    """No usable OpenCL platform or device, or a device lacking a feature."""


class BuildError(ClnerfError):
    """An OpenCL program failed to build; the message carries the build log."""


class NumericalError(ClnerfError):
    """Training produced non-finite values; the message names the stage."""
