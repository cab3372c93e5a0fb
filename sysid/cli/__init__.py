"""The ``sysid`` command line: argparse and printing over the public API."""

from sysid.cli.main import main

__all__ = ["main"]
