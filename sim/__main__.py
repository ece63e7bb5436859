import sys

from prefail_jax.sim.cli import main

sys.exit(main())
