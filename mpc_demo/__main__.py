"""Run the MPC demo: ``python -m mpc_demo --help``."""

from __future__ import annotations

import sys

from ._cli import main

if __name__ == "__main__":
    sys.exit(main())
