"""``python -m retinatorch evaluate ...`` (see :mod:`retinatorch.evaluate`)."""

import sys

from .evaluate import main

sys.exit(main())
