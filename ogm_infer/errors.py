"""The one error hierarchy of ogm-infer: an embedding caller catches :class:`OGMError`.

Every error the package raises on purpose derives from one of the four kinds below, so a planner
process can tell bad input (its own fault, the stream is unchanged) from a bad model file (a
deployment fault) from a configuration that contradicts the model (train/serve skew). Each also
derives from the builtin a caller would expect (``ValueError``, ``ImportError``).
"""

from __future__ import annotations


class OGMError(Exception):
    """Base of every error ogm-infer raises on purpose."""


class InputError(OGMError, ValueError):
    """Input from the caller that cannot be used: a scan, pose, grid, argument or value."""


class ConfigError(InputError):
    """A configuration (a dataclass or the dictionary it is read from) that is not valid."""


class FormatError(OGMError, ValueError):
    """A file or directory (export, checkpoint, dataset, drive) that is missing, malformed or
    inconsistent; the message names it."""


class ConfigMismatch(OGMError, ValueError):
    """A caller's configuration that contradicts the model's metadata (train/serve skew)."""


class BackendUnavailable(OGMError, ImportError):
    """An inference backend whose libraries are not installed, or that cannot run what was asked
    (a precision, a device) on this machine."""


class StreamError(OGMError):
    """A push a stream refused; the stream is exactly as it was before the push."""


class InvalidScan(StreamError, InputError):
    """Points that are not a finite, non-empty ``(N, 4)`` float32 array."""


class InvalidGrid(StreamError, InputError):
    """A ready-made grid whose type or shape does not fit the model's grid spec."""


class InvalidPose(StreamError, InputError):
    """A pose that is not a finite ``Pose2D`` (or ``(x, y, yaw)``)."""


class InvalidTimestamp(StreamError, InputError):
    """A timestamp that is not a finite number of seconds."""


class NonMonotonicTimestamp(StreamError, InputError):
    """A timestamp not after the stream's last one."""


class PoseJump(StreamError, InputError):
    """A pose too far from the last one for the time between them."""
