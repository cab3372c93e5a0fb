"""The ``sysid`` command line: argparse and printing over the public API."""

from sysid.cli.app import main

__all__ = ["main"]
