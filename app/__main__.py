"""`python -m app` is the `mohe` command."""

import sys

from app.cli import main

sys.exit(main())
