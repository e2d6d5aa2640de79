"""`python -m salat_service.cli`: the `salat` command without the console script."""

import sys

from . import main

sys.exit(main())
