"""``python -m simvehicle`` = ``skybid sim``."""

import sys

from simvehicle.cli import main

sys.exit(main())
