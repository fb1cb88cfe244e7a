"""`python -m sbw_can`: the `sbw-can` command."""

import sys

from sbw_can.cli import main

sys.exit(main())
