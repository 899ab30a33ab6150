"""`python -m persp_jax ...`: the `persp-jax` command line."""

import sys

from .cli import main

sys.exit(main())
