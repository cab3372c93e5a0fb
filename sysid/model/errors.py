"""The errors sysid raises on purpose. ``SysidError`` is the root: a refusal or bad input whose
one-line message says what is wrong and where. Anything else escaping sysid is a bug."""

from __future__ import annotations


class SysidError(ValueError):
    """Root of sysid's own errors (bad input, or data that cannot give what was asked)."""


class SessionError(SysidError):
    """Bad session input (file, sidecar or stream). The message is one line and names the
    file, the line or column, and what is wrong."""


class PlanError(SysidError):
    """A plan file that cannot be used; the message names the file and the step."""


class CalibrationError(SysidError):
    """The data cannot give the asked-for calibration; the message says why."""


class CalibrationFormatError(SysidError):
    """A calibration document that cannot be read; the message names the file and key."""


class ConfigError(SysidError):
    """A setting that cannot be used (an option, a simulator setting); the message names it
    and the accepted range."""
