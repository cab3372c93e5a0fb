"""The ``sysid`` command line: one module per command in ``sysid.cli``, each with
``add_parser(sub)`` and ``run(args)``. Command modules import the heavy libraries inside
``run`` (or lazily at the top of a module ``run`` needs), so that ``sysid --help`` starts fast.
Bad input and refusals (``SysidError``) end in a one-line message and exit status 2; Ctrl-C in
"interrupted", what was kept, and status 130; anything else is a bug and ends in its traceback,
status 1. A reader that closes the pipe early (``sysid ... | head``) ends the command quietly,
with status 141 as a shell reports a process ended by SIGPIPE."""

from __future__ import annotations

import argparse
import os
import sys
from importlib import import_module
from typing import Any

EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130
EXIT_BROKEN_PIPE = 141  # 128 + SIGPIPE
#: Each command's module, in the order ``sysid --help`` lists them.
COMMANDS = {"simulate": "simulate", "plan": "plan", "label": "label", "calibrate": "calibrate",
            "compare": "compare", "montecarlo": "montecarlo", "review": "review",
            "calibrate-log": "logs", "noise": "noise", "export": "export", "import": "import_",
            "report": "report", "demo": "demo"}


class _HelpFormatter(argparse.HelpFormatter):
    """Shows each option's default, unless its help already speaks of it or there is none."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        # identity, not ==: a default of 0 is shown (0 == False)
        if "default" in text or action.default is None or action.default is False \
                or action.default == argparse.SUPPRESS or not action.option_strings:
            return text
        return f"{text} (default: %(default)s)"


class _Parser(argparse.ArgumentParser):
    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", _HelpFormatter)
        super().__init__(*args, **kwargs)


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser of every command, or with ``command`` of that one alone: running a command
    needs no other command's module (imports and parser: 40 ms of a run)."""
    from sysid import __version__

    parser = _Parser(prog="sysid", description="Norm-observation calibration "
                                     "of strapdown IMUs on a three-axis turntable.")
    parser.add_argument("--version", action="version", version=f"sysid {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name in COMMANDS if command is None else (command,):
        import_module(f"sysid.cli.{COMMANDS[name]}").add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    try:
        status = _dispatch(argv)
        sys.stdout.flush()  # here, so that a closed pipe is caught, not reported at exit
    except BrokenPipeError:
        # the rest of the output goes nowhere, and the interpreter's own flush at exit
        # finds nothing to complain of
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
        return EXIT_BROKEN_PIPE
    return status


def _dispatch(argv: list[str] | None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    # a command named first is parsed by its parser alone; anything else (options before it,
    # no command, a misspelt one) by the whole
    parser = build_parser(argv[0] if argv and argv[0] in COMMANDS else None)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return EXIT_BAD_INPUT
    from sysid.model.errors import Interrupted, SysidError

    try:
        module, func = args.entry.split(":")
        return int(getattr(import_module(module), func)(args))
    except SysidError as exc:
        msg = " ".join(str(exc).split()) or type(exc).__name__
        print(f"{_fresh_line()}sysid {args.command}: error: {msg}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt as exc:
        # outputs are written whole at the end (io.atomic); a command that keeps part of its
        # work on Ctrl-C raises Interrupted saying what
        kept = f"kept {exc.kept}" if isinstance(exc, Interrupted) else "no output written"
        print(f"{_fresh_line()}sysid {args.command}: interrupted; {kept}", file=sys.stderr)
        return EXIT_INTERRUPTED


def _fresh_line() -> str:
    """A line break when standard error is a terminal, where a progress line may be open."""
    return "\n" if sys.stderr.isatty() else ""
