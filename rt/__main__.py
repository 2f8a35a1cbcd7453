"""``python -m rt``: the same as the ``rt`` command."""
import sys

from .cli import main

sys.exit(main())
