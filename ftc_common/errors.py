"""The project's error hierarchy.

The numerical core raises; adapters decide whether to drop, count, degrade or alarm.
Each class subclasses the builtin a caller would naturally catch.
"""


class FtcError(Exception):
    """Base of every error this project raises on purpose."""


class ConfigError(FtcError, ValueError):
    """Configuration that is malformed, mis-shaped, non-finite or out of range.

    The message names the file, the key and what was expected, on one line.
    """


class SynthesisError(FtcError, RuntimeError):
    """An LMI that is infeasible, or a solution that fails its certificate."""


class LinkError(FtcError, ValueError):
    """A MAVLink frame or sample that is rejected at the boundary."""


class SigningError(LinkError):
    """A signing key or signing state that cannot be used (missing, malformed, switched off)."""
