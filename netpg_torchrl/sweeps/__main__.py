"""``python -m netpg_torchrl.sweeps``: see :mod:`netpg_torchrl.sweeps.cli`."""

import sys

from netpg_torchrl.sweeps.cli import main

sys.exit(main())
