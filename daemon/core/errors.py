"""The one error tree of mocapd (DESIGN.md, "Conventions").

Every error mocapd raises on purpose is a :class:`MocapError`, raised ``from`` its cause, with a message that names
the file, device or key it is about, so that a person can act on it without a traceback.
"""


class MocapError(Exception):
    """Base of every error mocapd raises on purpose."""


class ConfigError(MocapError):
    """A configuration, marker-set or subject file is invalid: the message names the file, the key path and what
    was expected."""


class TrialError(MocapError):
    """A trial file (TRC, C3D) cannot be read or written: the message names the file and the problem."""


class SessionError(MocapError):
    """A recorded session cannot be written or read (a missing manifest, a corrupt or truncated file): the message
    names the file and the problem."""


class CalibrationError(MocapError):
    """A camera or subject calibration cannot be computed or loaded from the data given, and the message says why."""


class DeviceError(MocapError):
    """A camera or trigger board failed."""


class DeviceTimeout(DeviceError):
    """A device did not answer within its timeout."""


class DeviceLost(DeviceError):
    """A device vanished (unplugged, powered off, network gone)."""


class ProtocolError(MocapError):
    """A message on the wire (ZeroMQ, serial) is malformed."""
