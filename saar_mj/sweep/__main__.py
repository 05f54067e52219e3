"""``python -m saar_mj.sweep SPEC ...``, the same as ``saar-mj sweep``."""

import sys

from .command import main

sys.exit(main())
