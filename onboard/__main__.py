"""``python -m onboard``."""

import sys

from onboard.cli.daemon import main

sys.exit(main())
