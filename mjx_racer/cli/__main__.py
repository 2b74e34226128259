"""`python -m mjx_racer.cli`: the `mjx-racer` command."""

import sys

from mjx_racer.cli import main

sys.exit(main())
