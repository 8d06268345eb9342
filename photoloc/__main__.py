"""`python -m photoloc`: the same as the `photoloc` command."""

import sys

from photoloc.cli import main

sys.exit(main())
