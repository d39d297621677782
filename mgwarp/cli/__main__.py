"""``python -m mgwarp.cli`` (and ``torchrun ... -m mgwarp.cli train --distributed``): the ``mgwarp`` command."""

import sys

from mgwarp.cli import main

sys.exit(main())
