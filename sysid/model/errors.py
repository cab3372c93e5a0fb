"""The errors sysid raises on purpose. ``SysidError`` is the root: a refusal or bad input whose
one-line message says what is wrong and where. It is not a ``ValueError``: the CLI and the
runner catch ``SysidError`` only, so anything else escaping sysid (a ``ValueError`` from numpy,
a ``LinAlgError``) is a bug and surfaces as a traceback."""

from __future__ import annotations


class SysidError(Exception):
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


class ConfigError(SysidError, ValueError):
    """A setting that cannot be used (an option, a simulator setting); the message names it
    and the accepted range. Also a ``ValueError``, as any bad argument value in Python."""


class InputError(SysidError):
    """An input file other than a session (a rerun log, a results table, a sensor log) that is
    missing or cannot be read; the message names the file."""


class OutputError(SysidError):
    """An output path that cannot be written (its folder is missing, it is a folder, no
    permission); checked before the work starts; the message names the path."""


class Interrupted(KeyboardInterrupt):
    """Ctrl-C, after the interrupted work kept what it could: ``kept`` says what, in one line
    (e.g. "the 40 finished trials of 200 in m.parquet"). Not a ``SysidError``: the CLI ends it
    with "interrupted" and status 130, like any KeyboardInterrupt."""

    def __init__(self, kept: str) -> None:
        super().__init__(kept)
        self.kept = kept
