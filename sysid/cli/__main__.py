"""``python -m sysid.cli``: the same as the ``sysid`` command."""

import sys

from sysid.cli.main import main

sys.exit(main())
