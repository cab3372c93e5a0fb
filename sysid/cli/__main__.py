"""``python -m sysid.cli``: the same as the ``sysid`` command."""

import sys

from sysid.cli.app import main

sys.exit(main())
