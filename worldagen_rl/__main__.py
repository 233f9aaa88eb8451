"""``python -m worldagen_rl VERB ...`` is ``worldagen VERB ...``."""

import sys

from worldagen_rl.cli import main

sys.exit(main())
