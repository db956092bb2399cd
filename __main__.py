"""``python -m pbvr``: the command line (see addon/cli/main.py)."""
import sys

from .addon.cli.main import main

if __name__ == "__main__":  # not when a spawned process (a Dask worker) imports this module again
    sys.exit(main())
