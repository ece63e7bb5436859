import sys

from prefail_jax.labeling.cli import main

sys.exit(main())
