"""``python -m railfbg``: the ``railfbg`` command."""

from __future__ import annotations

import sys

from railfbg.cli import main

if __name__ == "__main__":
    sys.exit(main())
