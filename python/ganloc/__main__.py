"""``python -m ganloc``."""

import sys

from ganloc.cli import main

sys.exit(main())
