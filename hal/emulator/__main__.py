"""``python -m hal.emulator``."""

import sys

from hal.emulator.cli import main

sys.exit(main())
